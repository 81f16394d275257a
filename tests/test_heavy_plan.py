"""The heavy-elastica planner (planning/heavy_plan.py) against oracles it shares no code with: the
gravity-free closed form as its w -> 0 limit (first order in the weight), the heavy arc shot from the
tip with the solved tray force (planning.heavy.integrate: another integrator), and the discrete rod
(drivers/sim/strip.py, an energy minimiser with friction) driven through the planned gripper poses."""
from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from planning import elastica as el
from planning import heavy as hv
from planning import heavy_plan as hp
from planning.job import job_from_dict
from planning.plan import Plan
from planning.planner import Planner, PlanningError

LF = 0.18
EI = 6.5e-5          # raw steak (config/dlo/steak.yaml)
W = 3.708            # its rho A g, N/m: load ratio ~333

STEAK_JOB = {"dlo": {"profile": "steak", "EI": EI}, "plane": {"x": -0.08}, "surface": {"mu_dlo_tray": 0.6},
             "start": {"x": -0.16, "y": 0.06, "z": 0.3, "yaw": 0.35}, "target": {"x": 0.0, "direction": "right"},
             "clearance": 0.01}


@pytest.mark.parametrize("stage,a", [(2, 1.3), (2, 0.6), (2, 0.0), (3, 0.05), (3, 0.12)])
def test_weightless_node_is_the_closed_form_limit(stage, a):
    arc = hp.solve_arc(stage, a, EI=EI, w=0.0, L_f=LF)
    k, Lt = hp.weightless_limit(stage, a, LF)
    s = arc.s - arc.s[0]
    sh = el.shape(k, Lt / 4, Lt, s, 0.0, 0.0, a if stage == 2 else 0.0)
    assert np.max(np.hypot(arc.x - sh.x, arc.y - sh.y)) < 5e-5 * LF          # trapezoid, 100 intervals
    assert arc.R[1] == pytest.approx(float(el.tip_force(EI, k, Lt / 4, Lt, a if stage == 2 else 0.0)[1]), rel=1e-3)


def test_heavy_node_converges_to_the_gravity_free_one_as_the_load_ratio_goes_to_zero():
    """The shape's distance from the w = 0 node falls in proportion to the weight (first order)."""
    base = hp.solve_arc(2, 0.7, EI=EI, w=0.0, L_f=LF)
    d = []
    for lr in (1.0, 0.1, 0.01):
        arc = hp.solve_arc(2, 0.7, EI=EI, w=lr * EI / LF ** 3, L_f=LF)
        d.append(float(np.max(np.hypot(arc.x - base.x, arc.y - base.y))))
    assert d[0] > 1e-4 * LF
    assert d[0] / d[1] == pytest.approx(10.0, rel=0.05)
    assert d[1] / d[2] == pytest.approx(10.0, rel=0.05)


@pytest.mark.parametrize("stage,a", [(2, 0.4), (3, 0.06)])
def test_collocation_agrees_with_shooting_from_the_tip(stage, a):
    """At a load ratio of 30 (where shooting is still well conditioned) the RK4 arc shot from the
    contact with the collocation's tray force reaches the same clamp."""
    w = 30 * EI / LF ** 3
    arc = hp.solve_arc(stage, a, EI=EI, w=w, L_f=LF)
    s_a = 0.0 if stage == 2 else a
    shot = hv.integrate(0.0, 0.0, a if stage == 2 else 0.0, 0.0, arc.R, EI=EI, w=w, s_a=s_a, L_f=LF, n=400)
    assert math.hypot(shot.x[-1] - arc.x[-1], shot.y[-1] - arc.y[-1]) < 2e-4 * LF
    assert abs(shot.phi[-1] - arc.phi[-1]) < 2e-3


@pytest.fixture(scope="module")
def steak_plan():
    return Planner(job_from_dict(STEAK_JOB)).plan()


def test_the_planner_plans_a_meat_soft_strip_on_the_heavy_model(steak_plan):
    p = steak_plan
    g = p.meta["gravity"]
    assert g["model"] == "heavy" and g["load_ratio"] > 300
    assert g["gravity_free_max_load_ratio"] == hv.GRAVITY_FREE_MAX_LOAD_RATIO
    st = [n.stage for n in p.nodes]
    assert st == sorted(st) and set(st) == {1, 2, 3}
    assert all(n.q is not None for n in p.nodes)
    assert p.meta["end"]["goal_reached"] and p.meta["end"]["laid_length_m"] > 0.7 * LF
    h = g["heavy"]
    assert len(h["nodes"]) == st.count(2) + st.count(3)
    for nd, n in zip(h["nodes"], p.nodes[st.count(1):]):
        assert nd["R"][1] >= 0.0 and abs(nd["R"][0]) < 1e-12 and nd["min_bend_radius_m"] > 0.006
        assert float(np.min(n.shape[:, 1])) > -1e-5
    # the plan JSON round-trips with the gravity-free keys; a second plan is the same (no clock)
    q = Plan.from_json(p.to_json())
    assert [n.gripper for n in q.nodes] == [n.gripper for n in p.nodes]
    again = Planner(job_from_dict(STEAK_JOB)).plan()
    assert [n.gripper for n in again.nodes] == [n.gripper for n in p.nodes]


def test_the_rod_driven_through_the_heavy_plan_lands_on_its_shapes(steak_plan):
    """The oracle: the discrete rod (gravity on, friction, 24 segments) through the planned gripper
    poses stays within a millimetre of every planned stage II and III shape and does not slide."""
    from cell.curl import expected_bow
    from planning import continuation as K
    job = job_from_dict(STEAK_JOB)
    r = K.follow_case(job, steak_plan, K.Case("straight", 0.0 * expected_bow(job.direction)), stage3=True,
                      n_segments=24, substeps=2)
    assert len(r.errors) == sum(1 for n in steak_plan.nodes if n.stage >= 2)
    assert max(r.errors) < 1.0e-3
    assert r.slide < 0.5e-3 and r.wrong_bow < 0


def test_a_force_bound_the_heavy_strip_cannot_keep_is_one_line():
    doc = {**STEAK_JOB, "dlo": {**STEAK_JOB["dlo"], "max_contact_force": 0.05}}
    with pytest.raises(PlanningError) as e:
        Planner(job_from_dict(doc)).plan()
    msg = str(e.value)
    assert "\n" not in msg and "heavy elastica" in msg and "contact force" in msg


def test_a_left_job_is_the_mirror_image():
    right = Planner(job_from_dict(STEAK_JOB))
    doc = {**STEAK_JOB, "target": {"x": 0.0, "direction": "left"}, "start": {"x": 0.16, "y": 0.06, "z": 0.3},
           "plane": {"x": 0.08}}
    setup_r = right.setup
    setup_l = dataclasses.replace(setup_r, job=job_from_dict(doc))
    arc = hp.solve_arc(2, 0.5, EI=EI, w=W, L_f=LF)
    a, b = hp.node_shape(arc, setup_r), hp.node_shape(arc, setup_l)
    assert np.allclose(b[:, 0] - setup_l.x_tip, -(a[:, 0] - setup_r.x_tip))
    assert np.allclose(b[:, 2], math.pi - a[:, 2])


def _rod_through(plan, job, upto: int, n_segments: int = 24):
    """The discrete rod driven through the plan's stage II/III gripper poses up to node ``upto``."""
    from drivers.sim.engine import make_strip
    from drivers.sim.model_error import ModelError
    strip = make_strip("rod", job.dlo, job.surface, ModelError(), n_segments)
    touch = [n for n in plan.nodes if n.stage == 1][-1]
    g0 = np.asarray(touch.gripper, dtype=float)
    strip.reset(g0 + np.array([0.0, 0.01, 0.0]))
    strip.update(g0)
    prev = g0
    for n in plan.nodes[plan.nodes.index(touch) + 1:upto + 1]:
        g = np.asarray(n.gripper, dtype=float)
        for f in (0.5, 1.0):
            strip.update(prev + f * (g - prev))
        prev = g
    return strip.shape()[:, :2]


@pytest.mark.parametrize("stage", [2, 3])
def test_heavy_refinement_lands_on_the_rod_from_another_planned_node(steak_plan, stage):
    """Perception's heavy path (vision/heavy_refine.py): the rod's true centreline (stage II mid-roll,
    stage III mid-lay), fitted from a planned node 6 nodes off, lands on the rod within 0.5 mm and
    beats a gravity-free result; the estimate's parameters are the fitted node's."""
    from vision import characterize as ch
    from vision import heavy_refine as hr
    job = job_from_dict(STEAK_JOB)
    idx = [i for i, n in enumerate(steak_plan.nodes) if n.stage == stage]
    i = idx[len(idx) // 2]
    rod = _rod_through(steak_plan, job, i)
    seen = rod[::-1][::-1]                                   # tip first, the rod's 25 nodes
    node = steak_plan.nodes[i - 6 if stage == 2 else i + 6]
    if node.stage != stage:
        node = steak_plan.nodes[idx[0] + 2]
    ctx = ch.Context(L_f=job.dlo.free_length, surface_h=0.0, direction="right", thickness=job.dlo.thickness)
    gf = ch.Result(stage=stage, x=np.zeros(7), shape=np.asarray(node.shape), rms=0.01, resnet_x=None,
                   resnet_shape=None, start="plan")
    node = dataclasses.replace(node, gripper=list(steak_plan.nodes[i].gripper))   # the robot is at node i
    out = hr.refine(seen, node, ctx, job, gf)
    assert isinstance(out, hr.HeavyResult) and out.rms < 0.5e-3
    s = np.linspace(0, 1, len(rod))
    sh = np.asarray(out.shape)
    d = np.hypot(np.interp(s, np.linspace(0, 1, len(sh)), sh[:, 0]) - rod[:, 0],
                 np.interp(s, np.linspace(0, 1, len(sh)), sh[:, 1]) - rod[:, 1])
    assert float(np.mean(d)) < 0.5e-3
    p = out.params(ctx.L_f)
    planned_i = steak_plan.nodes[i]
    if stage == 2:
        assert p["base"][2] == pytest.approx(planned_i.base[2], abs=0.05)
    else:
        assert p["l"] == pytest.approx(planned_i.l, abs=3e-3)
    # a gravity-free fit that explains the strip better is kept
    good = dataclasses.replace(gf, rms=1e-6)
    assert hr.refine(seen, node, ctx, job, good) is good


def test_plan_nodes_carry_the_heavy_tip_angle(steak_plan):
    """base[2] is phi(0) (the re-planner's stage II coordinate, ObservedState.from_node)."""
    s2 = [n for n in steak_plan.nodes if n.stage == 2]
    a = [n.base[2] for n in s2]
    assert a[0] > 1.3 and a[-1] == pytest.approx(0.0, abs=1e-9) and all(x >= y for x, y in zip(a, a[1:]))
    assert all(n.shape[0][2] == n.base[2] for n in s2)


def test_a_re_plan_from_a_heavy_node_continues_the_path(steak_plan):
    """The runtime re-plans from the planned node nearest the arm (ObservedState.from_node with the
    arm's joints): the heavy re-plan starts next to it, on the same path, and still ends in the band."""
    from planning.plan import ObservedState
    pl = Planner(job_from_dict(STEAK_JOB))
    pl.plan()
    for i in (len(steak_plan.nodes) // 2, len(steak_plan.nodes) - 25):
        n = steak_plan.nodes[i]
        r = pl.replan(dataclasses.replace(ObservedState.from_node(n), q=tuple(n.q)))
        assert r.meta["from_stage"] == n.stage and r.meta["end"]["goal_reached"]
        assert np.hypot(*(np.subtract(r.nodes[0].gripper[:2], n.gripper[:2]))) < 3e-3
        assert r.nodes[-1].gripper == steak_plan.nodes[-1].gripper or abs(r.nodes[-1].l - steak_plan.nodes[-1].l) < 2e-3


def test_a_heavy_plan_for_the_turned_tool_keeps_its_shapes_and_turns_the_wrist(steak_plan):
    """A curl that opposes the planned bow turns the wrist by pi at LOAD (cell/curl.py: the cell's
    planners from then on get the turned geometry, curl.turned_factory): the heavy plan made for
    it has the same shapes in the plane (the bow the curl, now seen mirrored, agrees with) and TCP
    poses whose tool normal is reversed, every node reachable."""
    from cell.curl import turned_factory
    base = Planner(job_from_dict(STEAK_JOB))
    geo = dataclasses.replace(base.geometry, tool_turned=True)
    turned = turned_factory(lambda j: Planner(j, base.geometry, base.kin, settings=base.settings), geo)(
        job_from_dict(STEAK_JOB)).plan()
    assert turned.meta["gravity"]["model"] == "heavy"
    a = [n for n in steak_plan.nodes if n.stage >= 2]
    b = [n for n in turned.nodes if n.stage >= 2]
    assert len(a) == len(b) and all(n.q is not None for n in b)
    for na, nb in zip(a, b):
        assert np.allclose(np.asarray(na.shape), np.asarray(nb.shape), atol=1e-12)
        assert np.allclose(np.asarray(na.tcp)[:3], np.asarray(nb.tcp)[:3], atol=1e-9)   # the same TCP point
    # every tool frame turned by pi about its own z (the tool axis): x and y reversed, z kept
    from scipy.spatial.transform import Rotation
    for na, nb in zip(a[::10], b[::10]):
        Ra = Rotation.from_rotvec(np.asarray(na.tcp)[3:]).as_matrix()
        Rb = Rotation.from_rotvec(np.asarray(nb.tcp)[3:]).as_matrix()
        assert np.allclose(Rb, Ra @ np.diag([-1.0, -1.0, 1.0]), atol=1e-9)


def test_past_the_families_fold_the_plan_says_where_the_continuation_stopped():
    # load ratio ~5400: the vertical-clamp stage II family has no equilibrium (a fold in the weight
    # at ~3200-3600; tests at 333 and the campaign's 3221 plan): one line naming the load ratios
    doc = {**STEAK_JOB, "dlo": {**STEAK_JOB["dlo"], "EI": 4e-6}}
    with pytest.raises(PlanningError) as e:
        Planner(job_from_dict(doc)).plan()
    msg = str(e.value)
    assert "\n" not in msg and "heavy elastica" in msg and "fold" in msg
    stopped, of = (float(v) for v in re.search(r"load ratio (\d+) of (\d+)", msg).groups())
    assert 1000 < stopped < 3700 and of == pytest.approx(hv.load_ratio(job_from_dict(doc).dlo), abs=1)
