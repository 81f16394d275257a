"""The cell's plan streamer: monotone node-to-node tracking within limits, stops that overtake."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.tracking import JointPath, PlanStreamer, SplineTrack
from planning.motion import JointStreamer

V = np.full(6, 1.5)
A = np.full(6, 4.0)


def _js(q0):
    js = JointStreamer(dof=6, dt=0.002, v_max=V, a_max=A)
    js.reset(q0)
    return js


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_spline_track_hits_every_node_within_limits(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 12))
    Q = np.cumsum(rng.uniform(-0.05, 0.05, (n, 6)), axis=0)
    times = rng.uniform(0.01, 0.2, n - 1)
    tr = SplineTrack(_js(Q[0]), Q, times)
    qs, dqs = [], []
    while not tr.finished:
        q, dq, ddq, _ = tr.step()
        qs.append(q)
        dqs.append(dq)
        assert np.all(np.abs(dq) <= V * 1.02) and np.all(np.abs(ddq) <= A * 1.1)
    qs = np.array(qs)
    assert np.allclose(qs[-1], Q[-1]) and np.allclose(dqs[-1], 0.0)
    for node_q in Q[1:-1]:   # the curve passes through every node (time-sampled within one step)
        assert np.min(np.max(np.abs(qs - node_q), axis=1)) < 2 * 0.002 * V.max()
    # finite differences of the streamed positions stay within the gate's acceleration check
    acc = np.diff(qs, n=2, axis=0) / 0.002 ** 2
    assert np.all(np.abs(acc) <= 2 * A)


def test_stop_overtakes_pending_segments_and_reaches_rest():
    q0 = np.zeros(6)
    ps = PlanStreamer(_js(q0))
    a = JointPath(np.linspace(0, 0.3, 10)[:, None] * np.ones(6), np.arange(10), np.full(9, 0.1))
    b = JointPath(0.3 + np.linspace(0, 0.3, 10)[:, None] * np.ones(6), np.arange(10, 20), np.full(9, 0.1))
    ps.load([a, b])
    for _ in range(100):
        ps.step()
    assert ps.segments_left == 1 and 0 < ps.node_index() < 10
    ps.stop()
    last = None
    for _ in range(2000):
        q, dq, _, _ = ps.step()
        last = q
        if ps.idle():
            break
    assert ps.idle() and ps.segments_left == 0
    assert np.max(np.abs(ps.js.dq)) < 1e-9 and np.all(last < 0.3)   # stopped inside segment a


def test_next_segment_waits_for_the_arm_to_settle():
    settled = {"ok": False}
    ps = PlanStreamer(_js(np.zeros(6)), settled=lambda: settled["ok"])
    a = JointPath(np.array([np.zeros(6), np.full(6, 0.01)]), np.array([0, 1]), np.array([0.05]))
    b = JointPath(np.array([np.full(6, 0.01), np.full(6, 0.02)]), np.array([1, 2]), np.array([0.05]))
    ps.load([a, b])
    for _ in range(200):
        ps.step()
    assert ps.segments_left == 1 and ps.node_index() == 1
    settled["ok"] = True
    for _ in range(200):
        ps.step()
    assert ps.segments_left == 0 and ps.finished() and ps.node_index() == 2


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_knotted_track_keeps_node_timing_and_limits_with_uneven_dense_points(seed):
    """Dense waypoints (uneven counts per node segment) only shape the path: the speed profile stays
    on the node times, so uneven spacing never produces acceleration spikes."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 8))
    nodes = np.cumsum(rng.uniform(-0.05, 0.05, (n, 6)), axis=0)
    Q, U = [nodes[0]], [0.0]
    for i in range(1, n):
        m = int(rng.integers(1, 9))
        for j in range(1, m + 1):
            Q.append(nodes[i - 1] + (nodes[i] - nodes[i - 1]) * j / m)
            U.append(i - 1 + j / m)
    times = rng.uniform(0.05, 0.2, n - 1)
    tr = SplineTrack(_js(nodes[0]), np.array(Q), times, knots=np.array(U))
    qs = []
    while not tr.finished:
        q, dq, ddq, _ = tr.step()
        qs.append(q)
        assert np.all(np.abs(dq) <= V * 1.02) and np.all(np.abs(ddq) <= A * 1.1)
    qs = np.array(qs)
    assert np.allclose(qs[-1], nodes[-1])
    acc = np.diff(qs, n=2, axis=0) / 0.002 ** 2
    assert np.all(np.abs(acc) <= 2 * A)
    # the straight node-to-node polyline is followed (all dense points are on it)
    for node_q in nodes[1:-1]:
        assert np.min(np.max(np.abs(qs - node_q), axis=1)) < 2 * 0.002 * V.max()


def test_dense_plan_path_moves_the_gripper_straight_between_stage_ii_nodes():
    """Independent check of the densified stage II/III path: FK of every dense waypoint puts the
    gripper on the straight line between the two planned gripper poses (x, y and tilt in the
    placement plane), to well under the ~20 um that rolled the tip with joint-space chords, and
    the tilt turns monotonically. (Interpolating the planner's (psi, k, L~) instead swung the
    tilt past both nodes near the straight strip, and the pressed strip buckled the wrong way.)"""
    import math
    from pathlib import Path

    from cell.tracking import dense_path
    from planning import frames
    from planning.job import load_job
    from planning.planner import Planner
    root = Path(__file__).resolve().parents[1]
    job = load_job(root / "config" / "jobs" / "default.yaml")
    planner = Planner(job)
    plan = planner.plan()
    setup, kin = planner.setup, planner.kin
    nodes = [n for n in plan.nodes if n.stage == 2][:12]
    path = dense_path(nodes, setup, kin)
    assert path is not None and path.knots is not None and len(path.Q) > 2 * len(nodes)
    assert np.all(np.diff(path.knots) > 0) and path.knots[0] == 0 and path.knots[-1] == len(nodes) - 1
    pTb = np.linalg.inv(frames.base_T_plane(setup.geometry, job.plane))
    worst_p = worst_phi = 0.0
    for q, u in zip(path.Q, path.knots):
        i = min(math.floor(u), len(nodes) - 2)
        w = u - i
        ga, gb = np.asarray(nodes[i].gripper), np.asarray(nodes[i + 1].gripper)
        g_line = (1 - w) * ga + w * gb
        T = pTb @ kin.fk(q)
        tangent = -T[:3, 2]
        g = T[:3, 3] - setup.geometry.gripper.tcp_depth * tangent
        phi = math.atan2(tangent[1], tangent[0])
        worst_p = max(worst_p, float(np.hypot(g[0] - g_line[0], g[1] - g_line[1])))
        worst_phi = max(worst_phi, abs(phi - g_line[2]))
        lo, hi = sorted((ga[2], gb[2]))
        assert lo - 1e-6 <= phi <= hi + 1e-6, (u, phi, ga[2], gb[2])
    assert worst_p < 2e-6 and worst_phi < 1e-5
