"""ruckig streaming: limits, reaching, stopping, re-targeting, waypoint tracks."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.motion import (
    JointStreamer,
    WaypointTrack,
    joint_path_from_plan,
    joint_path_from_poses,
    pass_through_velocities,
    segment_times,
)
from planning.ur5e import UR5e

EPS = 1e-6
vec6 = lambda lo, hi: st.lists(st.floats(lo, hi, allow_nan=False), min_size=6, max_size=6).map(np.array)


def run(streamer, max_steps=20000, on_step=None, min_steps=0):
    """Step until done (and at least min_steps); return the sampled (q, dq, ddq) arrays."""
    Q, V, A = [streamer.q.copy()], [streamer.dq.copy()], [streamer.ddq.copy()]
    for i in range(max_steps):
        if on_step is not None:
            on_step(i, streamer)
        q, dq, ddq, done = streamer.step()
        Q.append(q.copy()); V.append(dq.copy()); A.append(ddq.copy())
        if done and i >= min_steps:
            break
    else:
        raise AssertionError("did not finish")
    return np.array(Q), np.array(V), np.array(A)


def assert_within_limits(s, Q, V, A):
    dt = s.dt
    assert np.all(np.abs(V) <= s.v_max * (1 + EPS) + EPS)
    assert np.all(np.abs(A) <= s.a_max * (1 + EPS) + EPS)
    # Acceleration is piecewise linear in ruckig: its sample differences bound the jerk.
    assert np.all(np.abs(np.diff(A, axis=0)) <= s.j_max * dt * (1 + 1e-4) + EPS)
    # Positions integrate the velocity: no sample jumps further than v_max allows.
    assert np.all(np.abs(np.diff(Q, axis=0)) <= s.v_max * dt * (1 + 1e-6) + EPS)


@settings(max_examples=30, deadline=None)
@given(vec6(-3, 3), vec6(-3, 3), vec6(0.5, 3.0), vec6(1.0, 10.0), st.floats(5.0, 100.0))
def test_reaches_target_within_limits(q0, q1, v, a, jscale):
    s = JointStreamer(v_max=v, a_max=a, j_max=a * jscale / 5.0)
    s.reset(q0)
    s.set_target(q1)
    predicted = s.predicted_duration()
    Q, V, A = run(s)
    np.testing.assert_allclose(Q[-1], q1, atol=1e-8)
    np.testing.assert_allclose(V[-1], 0, atol=1e-8)
    assert_within_limits(s, Q, V, A)
    assert (len(Q) - 1) * s.dt <= predicted + 2 * s.dt


@settings(max_examples=30, deadline=None)
@given(vec6(-2, 2), vec6(-2, 2), st.integers(1, 400))
def test_stop_comes_to_rest_in_predicted_time(q0, q1, after):
    s = JointStreamer()
    s.reset(q0)
    s.set_target(q1)
    for _ in range(after):
        s.step()
    predicted = s.request_stop()
    Q, V, A = run(s)
    np.testing.assert_allclose(V[-1], 0, atol=1e-9)
    assert (len(Q) - 1) * s.dt <= predicted + 2 * s.dt
    assert_within_limits(s, Q, V, A)


@settings(max_examples=30, deadline=None)
@given(vec6(-2, 2), vec6(-2, 2), vec6(-2, 2), st.integers(1, 300))
def test_retarget_is_continuous(q0, q1, q2, when):
    s = JointStreamer()
    s.reset(q0)
    s.set_target(q1)

    def retarget(i, st_):
        if i == when:
            st_.set_target(q2)

    Q, V, A = run(s, on_step=retarget, min_steps=when)
    assert_within_limits(s, Q, V, A)
    np.testing.assert_allclose(Q[-1], q2, atol=1e-8)


def test_reset_with_velocity_and_target_velocity():
    s = JointStreamer()
    s.reset(np.zeros(6), dq=np.full(6, 0.5))
    s.set_target(np.full(6, 0.3), dq=np.full(6, 0.2))
    _, V, _ = run(s)
    np.testing.assert_allclose(V[-1], 0.2, atol=1e-8)
    np.testing.assert_allclose(V[0], 0.5)
    with pytest.raises(ValueError):
        s.set_target(np.zeros(6), dq=np.full(6, 10.0))
    with pytest.raises(ValueError):
        s.set_target([0, 0, 0])
    with pytest.raises(ValueError):
        JointStreamer(v_max=[1, 1, 1, 1, 1, 0])


def test_stop_at_rest_is_immediate():
    s = JointStreamer()
    s.reset(np.ones(6))
    assert s.request_stop() == pytest.approx(0.0, abs=1e-9)
    q, dq, _, done = s.step()
    assert done and np.allclose(q, 1.0) and np.allclose(dq, 0.0)


def _track_path(n=8, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.uniform(-0.1, 0.15, (n, 6)), axis=0)


def test_track_passes_through_nodes_without_stopping():
    Q = np.linspace([0, 0, 0, 0, 0, 0], [0.8, -0.4, 0.6, 0.2, 0.1, -0.3], 9)
    s = JointStreamer()
    s.reset(Q[0])
    tr = WaypointTrack(s, Q)
    assert np.all(np.abs(tr.V[1:-1]) > 0)   # monotone path: every inner node has a through speed
    qs, vs, as_ = run(tr)
    np.testing.assert_allclose(qs[-1], Q[-1], atol=1e-8)
    speed = np.linalg.norm(vs, axis=1)
    assert_within_limits(s, qs, vs, as_)
    # Each inner waypoint is passed within one period of motion (ruckig finishes a segment
    # between samples and carries on at the through velocity), at speed (no stop there),
    # and the speed never dips between the first and the last node.
    hits = []
    for q in Q[1:-1]:
        d = np.max(np.abs(qs - q), axis=1)
        assert d.min() <= np.max(np.abs(tr.V)) * s.dt + 1e-9
        hits.append(int(np.argmin(d)))
        assert speed[hits[-1]] > 0.3 * speed.max()
    assert speed[hits[0]:hits[-1]].min() > 0.3 * speed.max()


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 10), st.floats(0.2, 1.0))
def test_track_random_paths_within_limits(seed, n, scale):
    Q = _track_path(n, seed)
    s = JointStreamer()
    s.reset(Q[0])
    tr = WaypointTrack(s, Q, scale=scale)
    fr = []
    qs, vs, as_ = [], [], []
    for _ in range(50000):
        q, dq, ddq, done = tr.step()
        qs.append(q.copy()); vs.append(dq.copy()); as_.append(ddq.copy())
        fr.append(tr.progress.fraction)
        if done:
            break
    qs, vs, as_ = map(np.array, (qs, vs, as_))
    np.testing.assert_allclose(qs[-1], Q[-1], atol=1e-8)
    assert_within_limits(s, qs, vs, as_)
    assert np.all(np.diff(fr) >= -1e-12) and fr[-1] == 1.0
    assert tr.progress.done and tr.progress.index == len(Q) - 1


def test_track_stop_mid_path():
    Q = _track_path(6, 1)
    s = JointStreamer()
    s.reset(Q[0])
    tr = WaypointTrack(s, Q)
    for _ in range(150):
        tr.step()
    predicted = tr.request_stop()
    n = 0
    while True:
        _, dq, _, done = tr.step()
        n += 1
        if done:
            break
    np.testing.assert_allclose(dq, 0.0, atol=1e-9)
    assert n * s.dt <= predicted + 2 * s.dt


def test_tcp_speed_cap_slows_segments():
    kin = UR5e()
    Q = np.array([kin.HOME_Q, kin.HOME_Q + [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]])
    fast = segment_times(Q, kin.v_max, kin.a_max)
    slow = segment_times(Q, kin.v_max, kin.a_max, kin, tcp_speed=0.05)
    # The TCP path of the shoulder swing: an arc, longer than its chord.
    P = np.array([kin.fk(Q[0] + f * (Q[1] - Q[0]))[:3, 3] for f in np.linspace(0, 1, 201)])
    arc = np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))
    chord = np.linalg.norm(P[-1] - P[0])
    assert arc > chord * 1.001
    assert slow[0] == pytest.approx(max(fast[0], arc / 0.05), rel=2e-3)
    # Streaming it: the TCP chord speed between nodes stays near the cap.
    s = JointStreamer(v_max=kin.v_max, a_max=kin.a_max)
    s.reset(Q[0])
    tr = WaypointTrack(s, Q, kin=kin, tcp_speed=0.05)
    qs, vs, _ = run(tr)
    v_tcp = np.array([np.linalg.norm((kin.jacobian(q) @ v)[:3]) for q, v in zip(qs[::10], vs[::10])])
    # Rest-to-rest with a minimum duration: the peak is bounded by ~2x the mean chord speed.
    assert v_tcp.max() < 2.0 * 0.05


def test_pass_through_velocity_zero_on_reversal():
    Q = np.array([[0.0] * 6, [1.0] * 6, [0.5] * 6, [2.0] * 6])
    V = pass_through_velocities(Q, np.ones(3), np.full(6, 3.0))
    assert np.all(V[0] == 0) and np.all(V[-1] == 0)
    assert np.all(V[1] == 0) and np.all(V[2] == 0)   # both inner nodes are reversals


def test_joint_path_from_plan_forms():
    class Node:
        def __init__(self, q):
            self.q = q

    class Plan:
        nodes = (Node([0.0] * 6), Node([0.0] * 6), Node([0.1] * 6))

    np.testing.assert_allclose(joint_path_from_plan(Plan()), [[0.0] * 6, [0.1] * 6])
    np.testing.assert_allclose(joint_path_from_plan([{"q": [0.0] * 6}, {"q": [0.2] * 6}])[1], 0.2)
    with pytest.raises(ValueError, match="jumps"):
        joint_path_from_plan([[0.0] * 6, [0, 0, 0, 0, 0, 3.0]])
    with pytest.raises(ValueError):
        joint_path_from_plan([])
    with pytest.raises(ValueError):
        joint_path_from_plan([[0.0] * 5])


def test_joint_path_from_poses_warm_started():
    kin = UR5e()
    q_true = np.linspace(kin.HOME_Q, kin.HOME_Q + [0.3, 0.2, -0.2, 0.1, 0.1, 0.3], 12)
    Ts = [kin.fk(q) for q in q_true]
    Q = joint_path_from_poses(kin, Ts, kin.HOME_Q)
    np.testing.assert_allclose(Q, q_true, atol=1e-4)
    T_far = np.eye(4); T_far[:3, 3] = (2.0, 0, 0)
    with pytest.raises(ValueError, match="unreachable"):
        joint_path_from_poses(kin, Ts[:3] + [T_far], kin.HOME_Q)


def test_track_from_elsewhere_prepends_the_current_state():
    Q = _track_path(4, 3)
    s = JointStreamer()
    s.reset(Q[0] - 0.2)
    tr = WaypointTrack(s, Q, times=[0.5, 0.5, 0.5])
    assert tr.prepended and len(tr.times) == 4 and tr.progress.index == 0
    seen = set()
    while True:
        _, _, _, done = tr.step()
        seen.add(tr.progress.index)
        if done:
            break
    assert seen == {0, 1, 2, 3} and tr.progress.index == 3
    np.testing.assert_allclose(s.q, Q[-1], atol=1e-8)
    with pytest.raises(ValueError):
        WaypointTrack(s, Q, times=[0.5, -1.0, 0.5])


@settings(max_examples=10, deadline=None)
@given(vec6(-0.08, 0.08).map(lambda v: v[:3]), st.floats(0.02, 0.2), st.floats(-0.5, 0.5))
def test_cartesian_line_is_straight_and_capped(dp, speed, yaw):
    from scipy.spatial.transform import Rotation

    from planning.motion import CartesianLine
    kin = UR5e()
    T0 = kin.fk(kin.HOME_Q)
    T1 = T0.copy()
    T1[:3, 3] += dp
    T1[:3, :3] = Rotation.from_rotvec([0, 0, yaw]).as_matrix() @ T0[:3, :3]
    line = CartesianLine(kin, T0, T1, kin.HOME_Q, tcp_speed=speed, rot_speed=0.5)
    predicted = line.predicted_duration()
    P, n = [kin.fk(kin.HOME_Q)[:3, 3]], 0
    while True:
        q, _, _, done = line.step()
        P.append(kin.fk(q)[:3, 3])
        n += 1
        if done:
            break
    P = np.array(P)
    v = np.linalg.norm(np.diff(P, axis=0), axis=1) / line.dt
    assert v.max() <= speed * (1 + 1e-3) + 1e-4
    np.testing.assert_allclose(kin.fk(q), T1, atol=1e-4)
    u = dp / max(np.linalg.norm(dp), 1e-12)
    d = P - T0[:3, 3]
    assert np.max(np.linalg.norm(d - np.outer(d @ u, u), axis=1)) < 1e-4
    assert n * line.dt <= predicted + 2 * line.dt


def test_cartesian_line_stop_and_reach():
    from planning.motion import CartesianLine
    kin = UR5e()
    T0 = kin.fk(kin.HOME_Q)
    T1 = T0.copy(); T1[2, 3] += 0.1
    line = CartesianLine(kin, T0, T1, kin.HOME_Q, tcp_speed=0.1)
    for _ in range(300):
        line.step()
    z_mid = kin.fk(line.q)[2, 3]
    predicted = line.request_stop()
    n = 0
    while not line.step()[3]:
        n += 1
    assert n * line.dt <= predicted + 2 * line.dt
    assert z_mid < kin.fk(line.q)[2, 3] < T1[2, 3]
    # Restart from where it stopped: it finishes the line.
    line.reset(line.q)
    while not line.step()[3]:
        pass
    np.testing.assert_allclose(kin.fk(line.q), T1, atol=1e-4)
    far = T0.copy(); far[0, 3] += 2.0
    with pytest.raises(RuntimeError, match="reach"):
        bad = CartesianLine(kin, T0, far, kin.HOME_Q, tcp_speed=0.2)
        for _ in range(20000):
            if bad.step()[3]:
                break
