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
