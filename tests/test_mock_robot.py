"""The mock UR5e: kinematics against an independent DH product, servo tracking, limits, noise, contact."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from drivers.clock import SimClock
from drivers.mock_robot import STEP, ArmParams, MockRobot, SimArm
from drivers.robot import RobotError, SafetyMode

# UR5e DH from the notes (independent of planning.ur5e), TCP 0.174 m along the flange z.
D = [0.1625, 0, 0, 0.1333, 0.0997, 0.0996]
A = [0, -0.425, -0.3922, 0, 0, 0]
AL = [np.pi / 2, 0, 0, np.pi / 2, -np.pi / 2, 0]


def dh_tcp(q, tcp_z=0.174):
    T = np.eye(4)
    for i in range(6):
        ct, stt, ca, sa = np.cos(q[i]), np.sin(q[i]), np.cos(AL[i]), np.sin(AL[i])
        T = T @ np.array([[ct, -stt * ca, stt * sa, A[i] * ct], [stt, ct * ca, -ct * sa, A[i] * stt],
                          [0, sa, ca, D[i]], [0, 0, 0, 1]])
    return T @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, tcp_z], [0, 0, 0, 1]])


def quiet(**kw):
    return ArmParams(noise_q=0.0, noise_force=0.0, noise_torque=0.0, **kw)


def robot(seed=0, params=None, q0=None):
    c = SimClock()
    r = MockRobot(c, params=params or quiet(), q0=q0, seed=seed)
    r.connect()
    return c, r


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6))
def test_tcp_pose_matches_an_independent_dh_product(q):
    _c, r = robot(q0=np.array(q))
    s = r.state()
    T = dh_tcp(np.array(q))
    assert np.allclose(s.tcp_pose[:3], T[:3, 3], atol=1e-9)
    R = Rotation.from_rotvec(s.tcp_pose[3:]).as_matrix()
    assert np.allclose(R, T[:3, :3], atol=1e-9)


def test_tcp_speed_matches_finite_difference_of_the_pose():
    c, r = robot()
    q0 = r.true_q
    target = q0 + np.array([0.3, -0.2, 0.25, 0.1, -0.1, 0.2])
    for _ in range(100):
        c.advance(STEP)
        r.servo_j(target, STEP, 0.1, 300)
    s0 = r.state()
    c.advance(STEP)
    s1 = r.state()
    v_fd = (s1.tcp_pose[:3] - s0.tcp_pose[:3]) / STEP
    v = 0.5 * (s0.tcp_speed[:3] + s1.tcp_speed[:3])
    assert np.linalg.norm(v) > 0.05
    assert np.allclose(v, v_fd, atol=2e-3 * max(1.0, np.linalg.norm(v)))


def step_response(lookahead, gain, t_end=0.3):
    c, r = robot()
    q0 = r.true_q
    target = q0 + 0.1
    errs = []
    for _ in range(int(t_end / STEP)):
        c.advance(STEP)
        r.servo_j(target, STEP, lookahead, gain)
        errs.append(np.abs(r.true_q - target).max())
    return np.array(errs), r


def test_servo_converges_and_lookahead_lags_and_gain_stiffens():
    e_short, _ = step_response(0.03, 300)
    e_long, _ = step_response(0.2, 300)
    e_soft, _ = step_response(0.1, 100)
    e_stiff, _ = step_response(0.1, 2000)
    k = int(0.1 / STEP)                       # error 100 ms after the step
    assert e_long[k] > e_short[k]             # more lookahead: more lag
    assert e_soft[k] > e_stiff[k]             # more gain: stiffer tracking
    e, r = step_response(0.1, 300, t_end=2.0)
    assert e[-1] < 1e-5                       # it gets there
    assert r.arm.at_rest(1e-3)


@settings(max_examples=15, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6), st.floats(0.03, 0.2), st.floats(100, 2000))
def test_servo_never_exceeds_the_arms_speed_and_acceleration(offset, lookahead, gain):
    p = quiet(a_max=np.full(6, 25.0))
    c, r = robot(params=p)
    target = r.true_q + np.array(offset)
    prev = r.arm.dq.copy()
    for _ in range(150):
        c.advance(STEP)
        r.servo_j(target, STEP, lookahead, gain)
        dq = r.arm.dq
        assert np.all(np.abs(dq) <= p.v_max + 1e-9)
        assert np.all(np.abs(dq - prev) <= p.a_max * STEP + 1e-9)
        prev = dq.copy()


def test_noise_is_seeded_and_has_the_configured_size():
    p = ArmParams(noise_q=1e-4)
    a = [robot(seed=3, params=p)[1] for _ in range(2)]
    b = robot(seed=4, params=p)[1]
    qa = [r.state().q for r in a]
    assert np.array_equal(qa[0], qa[1])
    assert not np.array_equal(qa[0], b.state().q)
    _c, r = robot(seed=1, params=p)
    samples = np.array([r.state().q - r.true_q for _ in range(400)])
    assert samples.std() == pytest.approx(1e-4, rel=0.15)


def test_floor_contact_pushes_up_on_the_tcp():
    _c, r = robot(params=quiet(floor_z=10.0, floor_stiffness=1000.0))
    s = r.state()
    assert s.tcp_force[2] == pytest.approx(1000.0 * (10.0 - s.tcp_pose[2]))
    _c2, r2 = robot(params=quiet(floor_z=-10.0))
    assert np.all(r2.state().tcp_force == 0.0)


def test_move_j_blocks_on_simulated_time_and_respects_speed():
    c, r = robot()
    q0 = r.true_q
    target = q0 + np.array([0.5, 0, 0, 0, 0, 0])
    r.move_j(target, v=0.5, a=1.0)
    assert np.allclose(r.true_q, target, atol=1e-4)
    assert c.now() >= 0.5 / 0.5                # 0.5 rad at <= 0.5 rad/s takes >= 1 s
    assert c.now() < 3.0


def test_joint_limit_triggers_a_protective_stop():
    c, r = robot(params=quiet(q_max=np.full(6, 2.0), q_min=np.full(6, -7.0)), q0=np.full(6, 1.9))
    for _ in range(200):
        c.advance(STEP)
        try:
            r.servo_j(np.full(6, 2.5), STEP, 0.03, 2000)
        except RobotError:
            pass
    s = r.state()
    assert s.safety_mode == SafetyMode.PROTECTIVE_STOP
    assert "joint position limit" in s.reason
    assert np.all(r.true_q <= 2.0)


def test_servo_argument_ranges_are_those_of_ur_rtde():
    _c, r = robot()
    q = r.true_q
    for bad in ((STEP, 0.01, 300), (STEP, 0.3, 300), (STEP, 0.1, 50), (STEP, 0.1, 3000), (0.0, 0.1, 300)):
        with pytest.raises(ValueError):
            r.servo_j(q, *bad)
    with pytest.raises(ValueError, match="finite"):
        r.servo_j(np.full(6, np.nan), STEP, 0.1, 300)
    with pytest.raises(ValueError, match="6 values"):
        r.servo_j(np.zeros(5), STEP, 0.1, 300)


def test_servo_l_goes_through_inverse_kinematics():
    c, r = robot()
    pose = r.state().tcp_pose.copy()
    pose[2] -= 0.03
    for _ in range(600):
        c.advance(STEP)
        r.servo_l(pose, STEP, 0.1, 300)
    assert np.allclose(r.state().tcp_pose[:3], pose[:3], atol=1e-4)
    with pytest.raises(RobotError, match="inverse kinematics"):
        r.servo_l([5.0, 0, 0, 0, 0, 0], STEP, 0.1, 300)
    assert not r.state().can_move


def test_sim_arm_runs_without_any_clock():
    arm = SimArm(params=quiet())
    q0 = arm.q.copy()
    arm.command_servo_j(q0 + 0.05)
    for _ in range(500):
        arm.step(STEP)
    assert arm.t == pytest.approx(1.0)
    assert np.allclose(arm.q, q0 + 0.05, atol=1e-5)


def test_dry_runs_are_deterministic():
    def run():
        c, r = robot(seed=7, params=ArmParams())
        out = []
        target = r.true_q + 0.2
        for _ in range(300):
            c.advance(STEP)
            r.servo_j(target, STEP, 0.1, 300)
            out.append(r.state().q)
        return np.array(out)
    assert np.array_equal(run(), run())
