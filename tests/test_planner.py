"""The planner end to end: all bundled jobs plan, every node passes, stages chain, re-plans, errors."""
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from planning import constraints as C
from planning.job import load_job
from planning.plan import ObservedState, Plan
from planning.planner import Planner, PlanningError

JOBS = sorted(Path("config/jobs").glob("*.yaml"))


@pytest.fixture(scope="module")
def plans():
    out = {}
    for p in JOBS:
        pl = Planner(load_job(p))
        out[p.stem] = (pl, pl.plan())
    return out


@pytest.mark.parametrize("name", [p.stem for p in JOBS])
def test_bundled_job_plans_and_every_node_passes(plans, name):
    planner, plan = plans[name]
    job = planner.job
    stages = [n.stage for n in plan.nodes]
    assert stages == sorted(stages) and set(stages) == {1, 2, 3}     # I -> II -> III in order
    for n in plan.nodes:
        assert planner.check_node(n) is None
        assert n.q is not None and planner.kin.within_limits(n.q)
    # every node's q reaches its TCP pose
    from planning.frames import pose_to_matrix
    for n in plan.nodes[:: max(1, len(plan.nodes) // 15)]:
        assert np.allclose(planner.kin.fk(n.q), pose_to_matrix(n.tcp), atol=1e-4)
    # continuity: no joint jump, small gripper steps, increasing time
    q = np.array([n.q for n in plan.nodes])
    assert np.max(np.abs(np.diff(q, axis=0))) <= planner.settings.tol.joint_jump + 1e-9
    g = np.array([n.gripper for n in plan.nodes])
    assert np.max(np.hypot(*np.diff(g[:, :2], axis=0).T)) < 0.02
    t = np.array([n.t for n in plan.nodes])
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    # stage I ends with the tip on the target; stage II ends flat; stage III ends at the clearance
    s1, s2, s3 = plan.stage_nodes(1), plan.stage_nodes(2), plan.stage_nodes(3)
    assert abs(s1[-1].base[0] - job.target.x) < 1e-9 and abs(s1[-1].base[1] - job.surface.height) < 1e-9
    flat = 0.0 if job.direction == "right" else math.pi
    assert abs(math.remainder(s2[-1].base[2] - flat, 2 * math.pi)) < 1e-9
    fh = C.finger_height(s3[-1].gripper, planner.geometry.gripper, job.dlo.thickness, job.surface.height)[0]
    band = job.clearance + planner.settings.goal_tol * job.dlo.length
    end = plan.meta["end"]
    assert fh >= job.clearance - 1e-9 and abs(end["finger_height_m"] - fh) < 1e-12
    if end["goal_reached"]:
        assert fh <= band + 1e-9 and plan.meta["goal"].startswith("fingers in the goal band")
    else:   # the band is out of reach (e.g. the bend radius): the end says so, and where it is
        assert fh > band and plan.meta["goal"].startswith("relaxed") and f"{fh * 1e3:.1f} mm" in plan.meta["goal"]
        assert end["blocked_by"]
    # the free arc never bends tighter than the minimum radius
    r_min = planner.settings.tol.bend_radius_factor * job.dlo.thickness
    assert all(C.max_curvature(n.k, n.s0, n.Ltilde, planner.setup.L_f - n.l) * r_min <= 1 + 1e-9
               for n in s2 + s3)
    # the stage I -> II boundary the cell checks tip contact at
    b = plan.meta["stage_boundaries"]
    assert b["touch"] == b["stage1_end"] == len(s1) - 1 and b["stage2_start"] == len(s1)
    assert b["stage3_start"] == len(s1) + len(s2)
    assert plan.nodes[b["touch"]].stage == 1 and plan.nodes[b["stage2_start"]].stage == 2
    assert s3[-1].l > 0.3 * job.dlo.free_length
    # the tip never moves during II/III (non-slip)
    for n in s2 + s3:
        assert abs(n.base[0] - job.target.x) < 1e-9 and abs(n.base[1] - job.surface.height) < 1e-9
    # semi-spatial stage I: yaw from the start's to the plane's
    assert abs(s1[0].frame[3] - job.start.yaw) < 1e-9 and abs(s1[-1].frame[3] - job.plane.yaw) < 1e-9


def test_bend_radius_is_checked_on_every_node(plans):
    """A planner that asks for a larger minimum radius rejects the tightest node of the plan with
    a bend-radius reason (the last stage III nodes bend the strip the most)."""
    planner, plan = plans["default"]
    job = planner.job
    worst = max((n for n in plan.nodes if n.stage > 1),
                key=lambda n: C.max_curvature(n.k, n.s0, n.Ltilde, planner.setup.L_f - n.l))
    kap = C.max_curvature(worst.k, worst.s0, worst.Ltilde, planner.setup.L_f - worst.l)
    strict = Planner(job, settings=dataclasses.replace(
        planner.settings, tol=C.Tolerances(bend_radius_factor=1.05 / (kap * job.dlo.thickness))))
    r = strict.check_node(worst)
    assert r is not None and r.startswith("bend radius") and "mm" in r


def test_plan_json_round_trip(plans, tmp_path):
    _, plan = plans["default"]
    path = tmp_path / "plan.json"
    plan.save(path)
    back = Plan.load(path)
    assert len(back.nodes) == len(plan.nodes) and back.direction == plan.direction
    assert np.allclose(back.nodes[-1].shape, plan.nodes[-1].shape)
    assert back.job.dlo == plan.job.dlo


@pytest.mark.parametrize("stage", [2, 3])
def test_replan_from_observed_state(plans, stage):
    planner, plan = plans["default"]
    n = plan.stage_nodes(stage)[len(plan.stage_nodes(stage)) // 2]
    obs = ObservedState.from_node(n)
    obs.k += 0.011
    obs.Ltilde *= 1.02
    re = planner.replan(obs)
    assert re.nodes[0].stage == stage and re.nodes[-1].stage == 3
    assert all(planner.check_node(m) is None for m in re.nodes)
    assert re.meta["replan"] and re.meta["from_stage"] == stage


def test_replan_reuses_the_known_path_and_respects_new_blocks(plans):
    """Re-plans splice onto the path found before (kept on the planner): the same observed state
    gives the same plan; a node blocked since (lazy IK) takes the suffix through it off the table."""
    planner, plan = plans["default"]
    obs = ObservedState.from_node(plan.stage_nodes(2)[len(plan.stage_nodes(2)) // 2])
    a, b = planner.replan(obs), planner.replan(obs)
    cfg = [(m.stage, m.k, m.Ltilde, m.l, m.base[2]) for m in a.nodes]
    assert cfg == [(m.stage, m.k, m.Ltilde, m.l, m.base[2]) for m in b.nodes]
    assert b.meta["search"]["expansions"]["II+III"] <= 3
    assert all(planner.check_node(m) is None for m in b.nodes)
    s23 = planner._s23_cache[1]
    path = max((v[0] for v in s23.known.values()), key=len)
    mid = path[len(path) // 2]
    s23.blocked.add(mid)
    try:
        assert s23.known_suffix(path[0]) is None and s23.known_suffix(mid) is None
        assert s23.known_suffix(path[-1]) == (path[-1],)
    finally:
        s23.blocked.discard(mid)
    assert s23.known_suffix(path[0]) == path


def test_replan_from_stage1_and_moved_tip(plans):
    planner, plan = plans["salmon_left"]
    n = plan.stage_nodes(1)[3]
    re = planner.replan(ObservedState.from_node(n))
    assert [m.stage for m in re.nodes][0] == 1 and re.nodes[-1].stage == 3
    m = plan.stage_nodes(2)[5]
    obs = ObservedState.from_node(m)
    obs.base = (m.base[0] - 0.004, m.base[1], m.base[2])      # the tip slipped 4 mm
    re = planner.replan(obs)
    assert all(abs(x.base[0] - obs.base[0]) < 1e-9 for x in re.nodes)


def test_unreachable_job_names_the_constraint():
    job = load_job("config/jobs/default.yaml")
    far = dataclasses.replace(job, plane=dataclasses.replace(job.plane, x=0.6),
                              start=dataclasses.replace(job.start, x=0.55))
    with pytest.raises(PlanningError) as e:
        Planner(far).plan()
    assert "tray footprint" in str(e.value)
    # a start pose out of the arm's reach: the error names the constraint and the pose
    high = dataclasses.replace(job, start=dataclasses.replace(job.start, z=1.5))
    with pytest.raises(PlanningError) as e:
        Planner(high).plan()
    assert e.value.reason.startswith(("reachability", "workspace")) and "stage I" in e.value.where


def test_planner_never_returns_an_invalid_node_under_fault_injection(monkeypatch):
    """Make the IK refuse a band of poses: the lazy repair must route around it or fail loudly."""
    job = load_job("config/jobs/yellow_cheese.yaml")
    planner = Planner(job)
    real = planner.kin.ik
    calls = {"n": 0}

    def flaky(T, seed=None, **kw):
        calls["n"] += 1
        if 0.10 < T[2, 3] < 0.11 and T[2, 2] > -0.9:   # tilted tool in a 1 cm height band
            return None
        return real(T, seed, **kw)

    monkeypatch.setattr(planner.kin, "ik", flaky)
    try:
        plan = planner.plan()
    except PlanningError as e:
        assert "reachability" in str(e)
        return
    from planning.frames import pose_to_matrix
    for n in plan.nodes:
        T = pose_to_matrix(n.tcp)
        assert not (0.10 < T[2, 3] < 0.11 and T[2, 2] > -0.9)


def test_replan_with_measured_joints_starts_next_to_them(plans):
    planner, plan = plans["bass_fillet"]
    n = plan.stage_nodes(3)[len(plan.stage_nodes(3)) // 3]
    obs = dataclasses.replace(ObservedState.from_node(n), q=tuple(n.q))
    re = planner.replan(obs)
    assert np.max(np.abs(np.asarray(re.nodes[0].q) - np.asarray(n.q))) <= planner.settings.tol.joint_jump
    # a measured arm state on another branch cannot be reconciled: the error says so
    far = dataclasses.replace(obs, q=tuple(np.asarray(n.q) + np.array([0, 0, 0, 0, np.pi, 0])))
    with pytest.raises(PlanningError) as e:
        planner.replan(far)
    assert "reachability" in e.value.reason


def test_table_cache_round_trips_and_keys_on_its_inputs(tmp_path, monkeypatch):
    """planning.tablecache: the second process loads what the first built (bit for bit), a
    different parameter builds anew, and DLO_CELL_CACHE=off never touches the disk."""
    from planning import tablecache
    monkeypatch.setenv("DLO_CELL_CACHE", str(tmp_path))
    calls = []

    def build():
        calls.append(1)
        return {"a": np.arange(5.0) ** 0.5, "b": np.array([1, 2, 3])}
    first = tablecache.load_or_build("t", (0.005, 1025), build)
    again = tablecache.load_or_build("t", (0.005, 1025), build)
    assert len(calls) == 1 and np.array_equal(first["a"], again["a"]) and np.array_equal(first["b"], again["b"])
    tablecache.load_or_build("t", (0.01, 1025), build)
    assert len(calls) == 2 and len(list(tmp_path.glob("t-*.npz"))) == 2
    (next(tmp_path.glob("t-*.npz"))).write_bytes(b"not a zip")          # a corrupt file is rebuilt
    tablecache.load_or_build("t", (0.005, 1025), build)
    tablecache.load_or_build("t", (0.01, 1025), build)
    assert len(calls) == 3
    monkeypatch.setenv("DLO_CELL_CACHE", "off")
    tablecache.load_or_build("t", (0.005, 1025), build)
    assert len(calls) == 4 and tablecache.cache_dir() is None


def test_cached_tables_equal_the_built_ones(tmp_path, monkeypatch):
    """The per-k table the planner loads from the cache is the one the closed form builds."""
    from planning import elastica, fasteval, stability
    tab = fasteval.table("left")
    ks, cpc = stability._table()
    assert np.array_equal(tab.ks, ks)
    w = np.linspace(0.0, fasteval.W_MAX, fasteval.N_W)
    rows = [0, 57, 150, len(ks) - 1]
    sh = elastica.shape(ks[rows][:, None], elastica.inflection_phase(1.0, "left"), 1.0, w[None, :])
    assert np.allclose(tab.x[rows], sh.x, atol=1e-12) and np.allclose(tab.phi[rows], sh.phi, atol=1e-12)
    assert np.allclose(cpc[rows], stability.conjugate_ratio(ks[rows]), atol=1e-9)


@pytest.mark.parametrize("name", [p.stem for p in JOBS])
def test_stage3_ends_low_and_far(plans, name):
    """Issue 13 item 3: the low arcs carry the fingers down to the clearance (+ 5 mm at most) with
    most of the strip laid, pressing less than the tall arcs' hundreds of newtons; the finish past
    the grid's last l level keeps every node valid (checked above) and rolls further."""
    planner, plan = plans[name]
    job, end = planner.job, plan.meta["end"]
    assert end["goal_reached"] and plan.meta["stage3_strategy"] == "low arc"
    assert job.clearance - 1e-9 <= end["finger_height_m"] <= job.clearance + 0.005
    assert end["laid_length_m"] >= 0.8 * job.dlo.free_length
    assert end["max_contact_force_N"] <= job.dlo.contact_force_limit
    s3 = plan.stage_nodes(3)
    dl = planner.settings.dl * job.dlo.length
    assert s3[-1].l > max(n.l for n in s3 if abs(n.l / dl - round(n.l / dl)) < 1e-6) - 1e-12


@pytest.mark.parametrize("name", [p.stem for p in JOBS])
def test_stage3_end_is_the_closed_finger_ceiling(plans, name):
    """Issue 13 item 3: with the fingers closed every state is a stage III configuration (tilt and
    wrist roll included), so the plan can lay no more than the most-rolled valid one with the
    fingers in the goal band. On a dense (k, L~) grid no configuration 1.5 % of L_f past the plan's
    end is valid, and the finger clearance is among what blocks it (the pads reach across the
    strip in the plane: any lean lowers one of them, planning/release_reach.py)."""
    from planning import release_reach as RR
    planner, plan = plans[name]
    job, end, L_f = planner.job, plan.meta["end"], planner.setup.L_f
    assert abs(end["laid_fraction"] - end["laid_length_m"] / L_f) < 1e-12
    band = job.clearance + planner.settings.goal_tol * job.dlo.length
    ks, ratio = np.arange(0.45, 0.93, 0.005), np.geomspace(0.2, 3.0, 100)
    r = RR.ceiling(planner.setup, planner.settings.tol, planner.tcp_offset, band,
                   start=end["laid_length_m"] + 0.015 * L_f, ks=ks, Lt_ratio=ratio)
    assert r.laid_m == 0.0 and "finger clearance" in r.binding
    # the same grid does find valid configurations just short of the plan's end (the check can fail)
    r0 = RR.ceiling(planner.setup, planner.settings.tol, planner.tcp_offset, band,
                    start=end["laid_length_m"] - 0.005 * L_f, step=1.0, ks=ks, Lt_ratio=ratio)
    assert r0.laid_m > 0.0 and r0.finger_height_m <= band


@pytest.mark.xfail(strict=True, reason="issue 13 item 3: the closed fingers at a 10 mm clearance cap stage III "
                   "at 84-87 % (test above); the rest is laid by the release")
@pytest.mark.parametrize("name", [p.stem for p in JOBS])
def test_stage3_lays_90_percent_before_the_fingers_open(plans, name):
    planner, plan = plans[name]
    end = plan.meta["end"]
    assert end["laid_fraction"] >= 0.9 and end["finger_height_m"] <= planner.job.clearance + 0.005


def test_low_arc_off_is_the_plain_search():
    """low_arc = 0 and finish_dl = 0 plan as before: the tall arcs, ending higher with less laid.
    Both without the hand-over friction margin (the tall arcs of the cheese's 0.4 tray find no
    hand-over inside a cone 20 deg narrower): the comparison is of the searches."""
    from planning.planner import PlannerSettings
    job = load_job("config/jobs/yellow_cheese.yaml")
    tol = dataclasses.replace(C.Tolerances(), handover_friction_margin=0.0)
    plain = Planner(job, settings=PlannerSettings(low_arc=0.0, finish_dl=0.0, tol=tol)).plan()
    low = Planner(job, settings=PlannerSettings(tol=tol)).plan()
    assert "stage3_strategy" not in plain.meta
    assert plain.meta["end"]["laid_length_m"] < low.meta["end"]["laid_length_m"]
    assert plain.meta["end"]["finger_height_m"] > low.meta["end"]["finger_height_m"]
    q = [(job.dlo.free_length - p.nodes[-1].l) / p.nodes[-1].Ltilde for p in (plain, low)]
    assert q[0] > 0.4 > q[1]


def test_closed_loop_leaves_out_the_elastica_term_on_low_arcs(plans):
    """A low arc's L~ is not observable from its shape (the closed loop drops the elastica term
    below elastica_min_q of a period); a tall arc and the touch keep it."""
    from cell.closed_loop import ClosedLoop, LoopParams, Verdict, period_fraction
    _, plan = plans["default"]
    s3 = plan.stage_nodes(3)
    q_end = period_fraction(s3[-1])
    assert abs(q_end - (plan.job.dlo.free_length - s3[-1].l) / s3[-1].Ltilde) < 1e-3 and q_end < 0.4
    loop = ClosedLoop(LoopParams(weights={"shape": 1000.0, "elastica": 10.0, "tangent": 50.0}, eps=5.0, n_frames=3))
    ill = {"shape": 0.001, "elastica": 0.9, "tangent": 0.01}        # 1 + 9 + 0.5
    d = loop.update(1.0, 1.0, ill, 0.9, planned_k=s3[-1].k, planned_stage=3, planned_q=q_end)
    assert d.verdict is Verdict.OK and abs(d.error - 1.5) < 1e-9
    d = loop.update(1.1, 1.1, ill, 0.9, planned_k=0.6, planned_stage=3, planned_q=0.8)
    assert d.verdict is Verdict.HIGH and abs(d.error - 10.5) < 1e-9
    d = loop.update(1.2, 1.2, ill, 0.9, planned_k=0.6, planned_stage=1, planned_q=0.1)   # not a stage II/III arc
    assert abs(d.error - 10.5) < 1e-9
