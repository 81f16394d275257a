"""The touch picks its bow: the continuation check (planning/continuation.py) against the rod, the
curl LOAD measures (cell/curl.py), the turned tool (planning/frames.py) and the mirrored world."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _cell_util import JOBS

from cell import curl as C
from cell.config import RecoveryConfig
from cell.runtime import planned_job_for_length
from drivers.sim.model_error import ModelError
from drivers.sim.strip import SimStrip
from planning import constraints as Cn
from planning import continuation as K
from planning import frames
from planning.job import load_job
from planning.planner import Planner, PlannerSettings, PlanningError


def _settings(pj, rc):
    # the plain search's plan (low_arc 0): the check's physics and verdicts are tested on it (the
    # figures below were measured on it). The low-arc plans (the default) are tested with the touch
    # aimed for the curl, as the cell plans them (the ``aimed`` fixture)
    return PlannerSettings(touch_lift=rc.touch_lift(pj.dlo.free_length), low_arc=0.0)


def _cell_plan(job, geometry=None):
    rc = RecoveryConfig()
    pj, _ = planned_job_for_length(job, job.dlo.free_length, rc)
    return pj, Planner(pj, geometry, settings=_settings(pj, rc)).plan()


@pytest.fixture(scope="module")
def default():
    job = load_job(JOBS / "default.yaml")
    pj, plan = _cell_plan(job)
    return job, pj, plan


def test_planned_bow_is_the_curl_of_the_rolling_side(default):
    job, _, plan = default
    assert K.planned_bow(plan) == C.expected_bow(job.direction) == 1
    # the sign convention: a hanging strip of positive curl bows to the right of its chord (bow_of < 0)
    s = SimStrip(job.dlo, job.surface, ModelError(gravity_scale=0.0, rest_curvature=0.2))
    s.reset([0.0, 0.5, math.pi / 2])
    assert K.bow_of(s.shape()[:, :2]) < 0.0 and s.tip_position()[0] < 0.0


def test_the_curl_decides_the_bow_at_the_touch(default):
    job, pj, plan = default
    # the opposing curl, then (turn=True) the same strip through the turned tool: the agreeing curl
    rep = K.check(pj, plan, [K.Case("oppose", -0.1)], turn=True, true_job=job, fail_fast=True)
    oppose = rep.results[0]
    agree = oppose.after_turn
    assert agree is not None and agree.case.rest_curvature == pytest.approx(0.1)
    assert agree.branch_ok and agree.slide < 1e-4, agree.to_json()
    # the curled strip is not the straight plan's elastica: about its tip it stays off by roughly
    # what its tip hung off the gripper's vertical (8 mm here), the other bow is off by 10 cm
    assert agree.max_error < 0.015
    # the hanging tip touches down off the gripper's vertical: a positive curl swings it to -x
    assert -0.012 < agree.touch_offset < -0.005
    first2 = min(i for i, n in enumerate(plan.nodes) if n.stage == 2)
    assert not oppose.branch_ok and first2 <= oppose.wrong_bow <= first2 + 2, oppose.to_json()
    # it bows the other way before its tip slides, so the turn that mirrors it guarantees the bow
    assert oppose.slide <= K.SLIDE_TOL and oppose.turn_ok and rep.guaranteed and not rep.branch_ok


def test_a_nearly_straight_strip_takes_the_bow_its_imperfection_picks(default):
    """Below what LOAD resolves nothing at the touch overcame the strip's own imperfection
    (bench/touch_bow.py), but it decides deterministically and early: a 0.5 mm stress-free bow
    against the plan bows the other way at the second stage II node with no slide, the mirrored
    strip (the wrist turned) keeps the planned bow through stage II."""
    job, pj, plan = default
    first2 = min(i for i, n in enumerate(plan.nodes) if n.stage == 2)
    rep = K.check(pj, plan, [K.Case("straight, opposing 0.5 mm", 0.0, 0.0005)], turn=True, true_job=job,
                  fail_fast=True)
    r = rep.results[0]
    assert 0 <= r.wrong_bow - first2 <= 2 and r.slide <= K.SLIDE_TOL, r.to_json()
    assert r.after_turn.branch_ok and r.after_turn.slide < 1e-4 and rep.guaranteed, r.after_turn.to_json()
    assert "the other bow at node" in rep.summary() and rep.to_json()["guaranteed"] is True


def _result(case, wrong=-1, slide=0.0, after=None):
    return K.CaseResult(case, [0.001], slide, 30, 0.0, 0.01, wrong, 0.0, after)


def test_the_turn_guarantees_only_a_wrong_bow_seen_before_a_slide_and_kept_when_mirrored(default, monkeypatch):
    """The verdict logic on synthetic rod results (the rod's own behaviour is tested above)."""
    _, pj, plan = default
    c = K.Case("c", -0.02)
    kept = _result(K.mirrored(c))
    assert _result(c).guaranteed and not _result(c).turn_ok
    assert _result(c, 28, 0.0, kept).guaranteed
    assert not _result(c, 28, 0.004, kept).guaranteed            # it slid before the cell could see it
    assert not _result(c, 28, 0.0, _result(K.mirrored(c), 29)).guaranteed   # turned, it flips again
    assert not _result(c, 28, 0.0, None).guaranteed
    outcomes = {c.label: _result(c, 28), K.mirrored(c).label: _result(K.mirrored(c), 29)}
    monkeypatch.setattr(K, "follow_case", lambda job, plan, case, **kw: outcomes[case.label])
    with pytest.raises(PlanningError, match=r"c \(mirrored\) bows the other way"):
        K.require(pj, plan, [c], turn=True)
    rep = K.check(pj, plan, [c], turn=False)
    assert rep.results[0].after_turn is None and not rep.guaranteed


def test_a_plan_that_cannot_guarantee_its_bow_is_refused(default):
    job, pj, plan = default
    with pytest.raises(PlanningError, match="cannot guarantee its stage II bow.*other way"):
        K.require(pj, plan, [K.Case("curl -0.10", -0.1)], true_job=job)     # (fail-fast: a few nodes)
    rep = K.require(pj, plan, [K.Case("curl +0.30", 0.3)], true_job=job)
    assert rep.branch_ok and rep.seconds > 0.0
    # turned to agree, a plan meets its sign up to the bound and what LOAD cannot resolve of either sign
    assert sorted(c.rest_curvature for c in K.default_cases(agree=1)) == [-0.03, 0.0, 0.0, 0.03, 0.03, 0.3]
    # the unresolved agreeing curl is also checked with an initial bow against it
    assert [c.initial_bow for c in K.default_cases(agree=-1) if c.rest_curvature == -0.03] == [0.0, -0.001]
    assert sorted(c.rest_curvature for c in K.default_cases()) == [-0.3, 0.0, 0.0, 0.3]


def test_the_turned_tool_is_the_same_path_with_the_last_joint_turned_by_pi(default):
    _, pj, plan = default
    geo = dataclasses.replace(frames.CellGeometry(), tool_turned=True)
    g = [0.01, 0.2, 1.3]
    a, b = frames.plane_T_tcp(g, frames.CellGeometry()), frames.plane_T_tcp(g, geo)
    np.testing.assert_allclose(b[:3, :3], a[:3, :3] @ np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(b[:3, 3], a[:3, 3])
    turned = Planner(pj, geo, settings=_settings(pj, RecoveryConfig())).plan()
    assert len(turned.nodes) == len(plan.nodes)
    R = frames.pose_to_matrix(turned.nodes[-1].tcp)[:3, :3]      # the vectorised planner TCP is turned too
    np.testing.assert_allclose(R, frames.pose_to_matrix(plan.nodes[-1].tcp)[:3, :3] @ np.diag([-1.0, -1.0, 1.0]),
                               atol=1e-9)
    for n, m in zip(plan.nodes, turned.nodes):
        np.testing.assert_allclose(m.tcp[:3], n.tcp[:3], atol=1e-9)
        d = np.asarray(m.q) - np.asarray(n.q)
        np.testing.assert_allclose(d[:5], 0.0, atol=1e-6)
        assert abs(abs(d[5]) - math.pi) < 1e-6
    assert K.planned_bow(turned) == K.planned_bow(plan)       # the plan is the same; the strip is mirrored


@pytest.mark.parametrize("curl", [0.3, -0.12, 0.0])
def test_load_measures_the_curl_from_the_hanging_strip(default, curl):
    job = default[0]
    s = SimStrip(job.dlo, job.surface, ModelError(stiffness_scale=1.6, rest_curvature=curl))
    g = np.array([-0.02, 0.28, math.pi / 2 + 0.01])
    s.reset(g)
    u = np.linspace(0.0, 1.0, 101)
    sh = np.column_stack([np.interp(u, s.s / s.Lf, s.shape()[:, 0]), np.interp(u, s.s / s.Lf, s.shape()[:, 1])])
    rng = np.random.default_rng(3)
    views = [sh + rng.normal(0.0, 0.0007, sh.shape) for _ in range(3)]
    # perception knows the job's nominal stiffness, not the true one: the curl must not care much
    est = C.estimate(views, [g] * 3, job.dlo, job.surface)
    assert abs(est.curl - curl) < max(3.0 * est.sigma, 0.1 * abs(curl)), est
    assert 0.005 < est.sigma < 0.03
    dec = C.decide(est, "right")
    assert dec.action == ("keep" if curl > 0 else "mirror" if curl < 0 else "unresolved")
    if dec.action == "mirror":
        assert dec.curl_in_plane == pytest.approx(-est.curl) and C.decide(est, "left").action == "keep"
    assert C.decide(None, "right").action == "unmeasured"


def test_the_world_mirrors_the_strip_when_the_wrist_turns(default):
    from cell.world import SimWorld
    from planning.stages import Setup, nodes_from_batch, stage1
    from planning.ur5e import UR5e, flange_T_tcp_for
    job = default[0]
    geo = frames.CellGeometry()
    kin = UR5e(flange_T_tcp_for(geo.gripper))
    setup = Setup(job, geo)
    node = nodes_from_batch(setup, stage1(setup, np.array([[job.start.x, job.start.y, job.start.z, job.plane.yaw]])))[0]
    q0 = kin.ik(frames.pose_to_matrix(node.tcp), np.asarray(kin.HOME_Q))

    class Arm:
        true_q = np.asarray(q0, dtype=float)

    class Clock:
        t = 0.0

        def now(self):
            self.t += 0.02
            return self.t

    strip = SimStrip(job.dlo, job.surface, ModelError(rest_curvature=0.2))
    w = SimWorld(job, geo, Arm, kin, strip, Clock())
    w.insert()
    w.on_gripper("grasp", 0.0, 0.0)
    before = w.shape()[0, 0] - w.gripper_in_plane()[0]
    assert before < -0.01 and not w.mirrored
    Arm.true_q = Arm.true_q + np.array([0, 0, 0, 0, 0, math.pi])        # the wrist turns by pi
    w.follow()
    after = w.shape()[0, 0] - w.gripper_in_plane()[0]
    assert w.mirrored and w.mirror_turns == 1 and w.strip.model_error.rest_curvature == pytest.approx(-0.2)
    assert after == pytest.approx(-before, rel=1e-6)
    # the placement is judged on the world's own plane whatever plane the cell names
    assert w._target_x(job) == pytest.approx(job.target.x)


@pytest.fixture(scope="module")
def aimed():
    """The low-arc plan (PlannerSettings' default stage III) of the default job, aimed for an
    agreeing curl of 0.1 rad as the cell aims it (cell/runtime.py: the job moved by the hanging
    tip's offset, cell/curl.touch_shifted, and the touch for that tip, PlannerSettings.touch_offset),
    and the same job aimed the old way (the job moved, the tip pinned where the gripper aims)."""
    job = load_job(JOBS / "default.yaml")
    rc = RecoveryConfig()
    pj, _ = planned_job_for_length(job, job.dlo.free_length, rc)
    curl = 0.1
    dx, dz = C.hang_offset(job.dlo, job.surface, curl)
    moved = C.touch_shifted(pj, dx)
    base = PlannerSettings(touch_lift=rc.touch_lift(pj.dlo.free_length))
    planner = Planner(moved, settings=dataclasses.replace(base, touch_offset=(dx, dz)))
    return job, moved, planner, planner.plan(), Planner(moved, settings=base).plan(), curl, (dx, dz)


def test_the_curled_tip_hangs_off_and_up(aimed):
    job, *_, (dx, dz) = aimed
    # a positive curl swings the tip to -x and shortens the hanging strip: ~L_f a / 2 and ~L_f a^2 / 6
    a = 0.1 * job.dlo.free_length / job.dlo.length
    assert -1.3 * job.dlo.free_length * a / 2 < dx < -0.7 * job.dlo.free_length * a / 2
    assert 0.0 < dz < 1.5 * job.dlo.free_length * a * a / 6
    mx, mz = C.hang_offset(job.dlo, job.surface, -0.1)
    assert mx == pytest.approx(-dx, rel=1e-6) and mz == pytest.approx(dz, rel=1e-6)


def test_the_aimed_touch_pins_the_tip_where_the_curled_tip_lands(aimed):
    from planning import stages as S
    job, moved, planner, plan, _, _, (dx, dz) = aimed
    meta = plan.meta["touch_return"]
    assert meta["offset_m"] == [dx, dz] and meta["nodes"] >= 2
    first2 = min(i for i, n in enumerate(plan.nodes) if n.stage == 2)
    # stage II/III pin the tip on the true target (the moved job's + dx); the transport aims as for a
    # straight strip at the moved target: its last node hangs dx back from above the first stage II node
    for n in plan.nodes[first2:]:
        assert n.base[0] == pytest.approx(job.target.x, abs=0.002) and n.base[0] == pytest.approx(
            moved.target.x + dx, abs=1e-9)
    lift, press = plan.nodes[first2 - 1], plan.nodes[first2]
    assert lift.stage == 1 and lift.gripper[0] == pytest.approx(press.gripper[0], abs=1e-9)
    assert lift.gripper[1] - press.gripper[1] == pytest.approx(planner.settings.touch_lift + dz, abs=1e-9)
    # the first stage II nodes: the closed-form gripper less (dx, dz) x (1 - roll / touch_return)
    ramp = planner.settings.touch_return
    seen = 0
    for n in plan.nodes[first2:]:
        roll = math.pi / 2 - n.base[2]
        b = S.stage2(planner.setup, np.array([n.base[2]]), np.array([n.k]), np.array([n.Ltilde]), fast=False)
        f = max(0.0, 1.0 - roll / ramp)
        np.testing.assert_allclose(n.gripper[:2], b.gripper[0, :2] - f * np.array([dx, dz]), atol=1e-9)
        assert n.shape[0][0] == pytest.approx(n.base[0], abs=1e-9)      # the tip stays, the shape shears
        seen += f > 0.0
        if n.stage != 2 or f <= 0.0:
            break
    assert seen == meta["nodes"] - 1
    # every node has its IK (the moved ones too) and the plan stays deterministic
    assert all(n.q is not None for n in plan.nodes)
    again = Planner(moved, settings=planner.settings).plan()
    assert [n.gripper for n in again.nodes] == [n.gripper for n in plan.nodes]


def test_the_aimed_touch_keeps_an_agreeing_curl_stuck_on_the_low_arcs(aimed):
    """Rod (gravity on): the curl the plan was aimed for keeps its bow and its tip through stage II
    (0.15 mm, the straight strip's figure); aimed the old way the tip pinned dx off drags it (7 mm)."""
    job, moved, _, plan, old, curl, _ = aimed
    assert plan.meta["stage3_strategy"] == "low arc"
    new = K.follow_case(moved, plan, K.Case("agree", curl), true_job=job)
    assert new.branch_ok and new.slide < 0.5e-3, new.to_json()
    was = K.follow_case(moved, old, K.Case("agree", curl), true_job=job, fail_fast=True)
    assert was.slide > K.SLIDE_TOL, was.to_json()


def test_the_release_prediction_of_an_aimed_plan_uses_the_measured_curl(aimed):
    """cell/release_model.compensated_job on the aimed plan with the curl the cell measured: the
    model strip lands where the plan pins the tip (the moved target + dx) and its release shift is
    trusted and small (a straight model strip would touch dx off and be dragged: not trusted)."""
    from cell.release_model import compensated_job
    job, moved, _, plan, _, curl, (dx, _) = aimed
    shifted, comp = compensated_job(moved, plan, model_error=ModelError(rest_curvature=curl))
    assert comp.applied and abs(comp.offset) < 0.003, comp
    assert shifted.target.x == pytest.approx(moved.target.x - comp.offset)


@pytest.mark.slow
def test_dry_run_turns_the_wrist_for_an_opposing_curl_and_places(tmp_path):
    """End to end on the simulated clock: a steak curled against the default plan's bow is measured at
    LOAD, the wrist turns, the world sees the strip mirrored and the strip is placed."""
    from _cell_util import make_run, write_config

    from cell.session import read_session
    from cell.supervisor import State
    cfg = write_config(tmp_path, sim={"model_error": {"stiffness_scale": 1.6, "rest_curvature": -0.1}})
    run, parts, session = make_run(JOBS / "default.yaml", cfg, tmp_path / "run.mcap")
    res = run.run()
    session.close()
    events = {m["kind"]: m for _, m in read_session(tmp_path / "run.mcap").topic("/cell/events")}
    curl = events["curl_measured"]
    assert curl["decision"] == "mirror" and abs(curl["curl"] + 0.1) < 3 * curl["sigma"], curl
    assert events["curl_after_turn"]["curl"] > 0.0
    assert events["bow_check"]["branch_ok"] and parts.world.mirrored and parts.world.mirror_turns == 1
    assert res.state is State.DONE and res.placement["success"], (res.reason, res.placement)
    assert res.recoveries == 0


def test_the_aimed_touch_is_a_recovery_setting_off_by_default(tmp_path):
    """The runtime aims a curled strip's touch only with ``recovery.aim_touch`` (closed loop, the
    aimed first nodes read as false slips: docs/BENCHMARKS.md); a bad value is one line naming it."""
    from cell.config import ROOT, load_config
    from planning.validate import ConfigError
    p = tmp_path / "c.yaml"
    p.write_text(f"base: {ROOT / 'config' / 'mock.yaml'}\n")
    assert load_config(p, dry_run=True).recovery.aim_touch is False
    p.write_text(f"base: {ROOT / 'config' / 'mock.yaml'}\nrecovery: {{aim_touch: true}}\n")
    assert load_config(p, dry_run=True).recovery.aim_touch is True
    p.write_text(f"base: {ROOT / 'config' / 'mock.yaml'}\nrecovery: {{aim_touch: 3}}\n")
    with pytest.raises(ConfigError, match="recovery.aim_touch"):
        load_config(p, dry_run=True)


def test_the_handover_margin_is_where_the_tip_is_flat_or_barely_laid():
    """planning/constraints.friction_margin_at: the extra margin only at the stage II -> III hand-over
    (either rolling direction), nowhere else."""
    tol = Cn.Tolerances()
    base, extra, L_f = tol.friction_margin, tol.handover_friction_margin, 0.18
    assert extra > 0.0 and tol.handover_phi > 0.0 and 0.0 < tol.handover_l < 1.0
    phi = np.array([math.pi / 2, tol.handover_phi + 0.01, tol.handover_phi - 0.01, 0.0,
                    math.pi - tol.handover_phi + 0.01, math.pi, math.pi - tol.handover_phi - 0.01])
    np.testing.assert_allclose(Cn.friction_margin_at(2, phi, L_f, tol),
                               base + extra * np.array([0, 0, 1, 1, 1, 1, 0]))
    l = np.array([0.0, tol.handover_l * L_f - 1e-4, tol.handover_l * L_f + 1e-4, L_f])
    np.testing.assert_allclose(Cn.friction_margin_at(3, l, L_f, tol), base + extra * np.array([1, 1, 0, 0]))
    assert float(Cn.friction_margin_at(1, 0.0, L_f, tol)) == base
    off = dataclasses.replace(tol, handover_friction_margin=0.0)
    np.testing.assert_allclose(Cn.friction_margin_at(2, phi, L_f, off), base)


@pytest.fixture(scope="module")
def handover():
    """The default job's low-arc plans (PlannerSettings' defaults) with and without the hand-over
    margin, planned for the strip's own length as bench/cross_validate plans them, and the rod
    through each (gravity on, bowed 1 mm the plan's way, stages II and III)."""
    job = load_job(JOBS / "default.yaml")
    base = PlannerSettings(touch_lift=RecoveryConfig().touch_lift(job.dlo.free_length))
    out = {}
    for name, extra in (("with", None), ("without", 0.0)):
        s = base if extra is None else dataclasses.replace(
            base, tol=dataclasses.replace(base.tol, handover_friction_margin=extra))
        planner = Planner(job, settings=s)
        plan = planner.plan()
        case = K.Case("straight, bowed the plan's way", 0.0, -1e-3 * K.planned_bow(plan))
        out[name] = (planner, plan, K.follow_case(job, plan, case, stage3=True))
    return job, out


def test_the_low_arcs_hand_over_to_stage_iii_without_the_slide(handover):
    """Rod: the low arcs took the contact force to the friction cone in the one node where k rose at
    a flat tip (21 deg off the normal, 1 mm of slide); with the hand-over margin every node there
    keeps it and the tip holds within 0.3 mm through stages II and III."""
    job, out = handover
    planner, plan, r = out["with"]
    assert plan.meta["stage3_strategy"] == "low arc" and plan.meta["end"]["goal_reached"]
    tol = planner.settings.tol
    cone = math.atan(job.surface.mu)
    seen = 0
    for n in plan.nodes:
        if n.stage == 1:
            continue
        at = n.base[2] if n.stage == 2 else n.l
        m = float(Cn.friction_margin_at(n.stage, at, job.dlo.free_length, tol))
        off = abs(math.remainder(n.psi - job.surface.normal_angle, 2 * math.pi))
        assert off <= cone - m + 1e-9, (n.stage, at, math.degrees(off))
        seen += m > tol.friction_margin
    assert seen >= 3                                     # the hand-over has nodes, and they keep it
    assert planner.margins(plan.nodes)["friction_rad"] >= -1e-9
    assert r.branch_ok and r.slide <= 0.3e-3, r.to_json()
    _, _, was = out["without"]
    assert was.slide > 0.6e-3, was.to_json()             # the slide the margin removes


def test_the_turn_counts_the_slide_up_to_the_wrong_bow_only():
    """Without fail_fast a case runs on past the wrong bow; the cell lifts there, so the turn's
    verdict uses the slide up to that node."""
    c = K.Case("c", 0.0, 0.001)
    kept = _result(K.mirrored(c))
    late = dataclasses.replace(_result(c, 28, 0.02, kept), slide_to_wrong=0.0)
    assert late.slide_seen == 0.0 and late.turn_ok and late.guaranteed
    early = dataclasses.replace(_result(c, 28, 0.02, kept), slide_to_wrong=0.002)
    assert not early.turn_ok and not early.guaranteed
    assert _result(c, 28, 0.02, kept).slide_seen == 0.02          # not recorded: the whole slide
