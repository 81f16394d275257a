"""The safety gate, its latch, the limits loader and the monitors."""
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.frames import CellGeometry
from planning.ur5e import UR5e
from planning.validate import ConfigError
from safety import (
    CameraStalenessMonitor,
    DeadlineMonitor,
    ForceMonitor,
    GatedRobot,
    KeepOut,
    Limits,
    MonitorSet,
    SafetyGate,
    SafetyModeMonitor,
    SafetyTrip,
    StateFreshnessMonitor,
    limits_from_config,
)

# Independent TCP oracle: plain DH product (not the module under test) + Robotiq offset.
_D = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
_A = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
_AL = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]


def tcp_point(q, tcp_z=0.174):
    T = np.eye(4)
    for th, d, a, al in zip(q, _D, _A, _AL):
        ct, stt, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -stt * ca, stt * sa, a * ct], [stt, ct * ca, -ct * sa, a * stt],
                          [0, sa, ca, d], [0, 0, 0, 1]])
    return (T @ [0, 0, tcp_z, 1])[:3]


KIN = UR5e()
HOME = KIN.HOME_Q.copy()
P_HOME = tcp_point(HOME)
# A tight box around home and a tray plane 10 cm below it: random walks reach both.
LIMITS = Limits(workspace=np.r_[P_HOME - 0.06, P_HOME + 0.06],
                keep_out=(KeepOut(np.array([0.0, 0.0, P_HOME[2] - 0.03]), np.array([0.0, 0.0, 1.0]), 0.002),),
                tcp_speed=0.25, v_max=np.full(6, math.pi), a_max=np.full(6, 16.0),
                max_step=np.full(6, 0.01),
                q_min=HOME - 0.5, q_max=HOME + 0.5)


class FakeRobot:
    """Records every call that reaches the driver; tracks commands perfectly."""

    def __init__(self, q0):
        self.q = np.array(q0, dtype=float)
        self.log = []
        self.t = 0.0

    def state(self):
        self.t += 0.002
        return SimpleNamespace(t=self.t, q=self.q.copy(), dq=np.zeros(6))

    def servo_j(self, q, dt, lookahead, gain):
        self.log.append(("servo_j", np.array(q, dtype=float), dt))
        self.q = np.array(q, dtype=float)

    def servo_l(self, pose, dt, lookahead, gain):
        self.log.append(("servo_l", np.array(pose), dt))

    def move_j(self, q, v, a, **kw):
        self.log.append(("move_j", np.array(q, dtype=float), v, a))
        self.q = np.array(q, dtype=float)

    def servo_stop(self, a=10.0):
        self.log.append(("servo_stop",))

    def stop_l(self, a=10.0):
        self.log.append(("stop_l",))

    def trigger_protective_stop(self):
        self.log.append(("protective_stop",))

    def kick_watchdog(self):
        pass

    def set_watchdog(self, f):
        pass


def independent_violation(lim, q, prev, prev2, dt, dt_prev):
    """The limits, re-derived without the gate's code: None or what is violated."""
    if not np.all(np.isfinite(q)):
        return "nan"
    if np.any(q < lim.q_min) or np.any(q > lim.q_max):
        return "joint"
    p = tcp_point(q)
    ws = lim.workspace
    if np.any(p < ws[:3]) or np.any(p > ws[3:]):
        return "workspace"
    for k in lim.keep_out:
        if np.dot(k.normal, p - k.point) < k.margin:
            return "keep_out"
    if np.any(np.abs(q - prev) > lim.max_step):
        return "step"
    v = (q - prev) / dt
    if np.any(np.abs(v) > lim.v_max):
        return "velocity"
    if prev2 is not None and np.any(np.abs(v - (prev - prev2) / dt_prev) / dt > lim.a_max):
        return "acceleration"
    if np.linalg.norm(p - tcp_point(prev)) / dt > lim.tcp_speed:
        return "tcp_speed"
    return None


# The property test's limits are tight around home so short random streams reach every one of them.
PROP = Limits(workspace=np.r_[P_HOME - 0.004, P_HOME + 0.004],
              keep_out=(KeepOut(np.array([0.0, 0.0, P_HOME[2] - 0.003]), np.array([0.0, 0.0, 1.0]), 0.001),),
              tcp_speed=0.25, v_max=np.full(6, math.pi), a_max=np.full(6, 16.0),
              max_step=np.full(6, 0.01), q_min=HOME - 0.015, q_max=HOME + 0.015)

KINDS = ["cruise", "accel", "accel", "kick", "nan", "jump", "hold", "edge", "seek"]
DTS = [0.002, 0.002, 0.004, 0.008, 0.001]
step_kind = st.sampled_from(KINDS)


@settings(max_examples=120, deadline=None)
@given(st.lists(st.tuples(step_kind, st.integers(0, 5), st.floats(-1, 1), st.booleans(),
                          st.sampled_from(DTS)), min_size=1, max_size=60),
       st.integers(0, 2**31 - 1), st.sampled_from([5, 5, 6, 0, 1, 2, 3, 4]))
def test_nothing_outside_the_limits_reaches_the_driver(ops, seed, moving):
    """Random command streams (a velocity that drifts, jumps, NaNs, teleports, holds, seeks a
    workspace face) against a recording fake robot: every command that reached it obeys every
    limit, re-checked here without the gate's code."""
    drive_and_check(ops, seed, moving)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_long_uniform_random_streams_never_leak(seed):
    """The same with long streams drawn uniformly (hypothesis favours simple values; this does not)."""
    rng = np.random.default_rng(seed)
    ops = [(KINDS[rng.integers(len(KINDS))], int(rng.integers(6)), float(rng.uniform(-1, 1)),
            bool(rng.random() < 0.5), DTS[rng.integers(len(DTS))]) for _ in range(300)]
    drive_and_check(ops, seed + 1, int(rng.integers(7)))


def drive_and_check(ops, seed, moving):
    rng = np.random.default_rng(seed)
    fake = FakeRobot(HOME)
    gated = GatedRobot(fake, SafetyGate(PROP, KIN))
    gated.state()
    q = HOME.copy()
    # Which joints move: one (the wrist's last joint turns the TCP in place, so it reaches the
    # joint limits without a TCP speed trip) or all of them.
    mask = np.ones(6) if moving == 6 else np.eye(6)[moving]
    burst = lambda m: rng.uniform(-1, 1, 6) * mask * (4.0 if abs(m) > 0.3 else 0.4)
    v = burst(ops[0][2])                       # rad/s, the stream's current velocity
    for kind, joint, mag, reset_after, dt in ops:
        if kind == "accel":                    # up to 40 rad/s^2 (the limit is 16)
            v = v + mask * rng.normal(0, 1, 6) / math.sqrt(mask.sum()) * 40.0 * abs(mag) * dt
        elif kind == "kick":                   # a velocity jump on one joint
            v[joint] += 3.0 * mag
        elif kind == "hold":
            v = np.zeros(6)
        elif kind == "seek":                   # head for a face of the box (or the plane) at <= 0.2 m/s
            face = np.zeros(6)
            face[joint // 2] = 0.2 * abs(mag) * (1 if joint % 2 else -1)
            v = np.linalg.pinv(KIN.jacobian(q)) @ face
        elif kind == "edge":                   # the arm was moved (freedrive, move_j) near a joint limit
            fake.q = q = fake.q.copy()
            side = PROP.q_max[joint] if mag > 0 else PROP.q_min[joint]
            q[joint] = HOME[joint] + (side - HOME[joint]) * (0.9 + 0.09 * abs(mag))
            fake.log.append(("moved", q.copy()))   # the stream restarts from the measured state
            gated.reset()
        cmd = q + v * dt
        if kind == "jump":
            cmd[joint] += 0.02 * mag
        elif kind == "nan":
            cmd[joint] = float("nan")
        gated.state()
        try:
            gated.servo_j(cmd, dt, 0.1, 300)
            q = cmd
        except SafetyTrip as e:
            if e.kind == "latched":
                continue
            fake.log.append(("TRIP", e.kind))
            # Latched: the next motion command is refused too.
            with pytest.raises(SafetyTrip):
                gated.servo_j(q, dt, 0.1, 300)
            if reset_after:
                gated.stop_l(1.0)              # stops pass a tripped gate
            gated.reset()
            fake.log.append(("RESET",))
            q = fake.q.copy()
            v = burst(mag)                     # a new stream: sometimes fast from its first command
    # Replay what reached the driver and check it independently.
    # prev: the stream's reference (the measured state for its first command, then the last
    # command); prev2 only once prev is itself a command (acceleration needs two commands).
    prev, prev2, dt_prev, prev_is_cmd = HOME.copy(), None, None, False
    tripped = False
    for entry in fake.log:
        name = entry[0]
        if name == "TRIP":
            tripped = True
        elif name == "RESET":
            tripped = False
        elif name in ("servo_stop", "stop_l", "move_j", "moved"):
            prev2, prev_is_cmd = None, False  # a new stream starts from the measured state
            if name in ("move_j", "moved"):
                prev = entry[1]
        elif name == "servo_j":
            assert not tripped, "a motion command passed a tripped gate"
            _, qc, dtc = entry
            why = independent_violation(PROP, qc, prev, prev2, dtc, dt_prev)
            assert why is None, f"gate let through a {why} violation"
            prev2 = prev if prev_is_cmd else None
            prev, dt_prev, prev_is_cmd = qc, dtc, True
    # Every trip stopped the arm before anything else.
    for i, entry in enumerate(fake.log):
        if entry[0] == "TRIP":
            assert fake.log[i - 1][0] == "servo_stop"


def _gate():
    return SafetyGate(LIMITS, KIN), SimpleNamespace(q=HOME.copy(), dq=np.zeros(6))


@pytest.mark.parametrize("delta,kind", [
    (np.r_[0.02, 0, 0, 0, 0, 0], "step"),
    (np.r_[0.0, 0, 0, 0, 0, 0.009], "velocity"),   # 0.009 rad in 2 ms = 4.5 rad/s > pi
])
def test_single_command_trips(delta, kind):
    gate, state = _gate()
    with pytest.raises(SafetyTrip) as e:
        gate.check_servo_j(HOME + delta, state, 0.002)
    assert e.value.kind == kind


def test_invalid_commands():
    gate, state = _gate()
    for bad, kind in ((np.r_[HOME[:5], np.inf], "invalid"), (HOME[:5], "invalid"), ("abc", "invalid")):
        with pytest.raises(SafetyTrip) as e:
            gate.check_servo_j(bad, state, 0.002)
        assert e.value.kind == kind
    for dt in (0.0, -1.0, float("nan"), 1.0):
        with pytest.raises(SafetyTrip):
            gate.check_servo_j(HOME, state, dt)
    with pytest.raises(SafetyTrip, match="no robot state"):
        gate.check_servo_j(HOME, None, 0.002)


def test_joint_limit_workspace_and_keep_out():
    gate, _ = _gate()
    # Joint limit: a state already at the limit, commanded a hair beyond.
    q = HOME.copy(); q[0] = LIMITS.q_max[0] + 1e-4
    with pytest.raises(SafetyTrip) as e:
        gate.check_servo_j(q, SimpleNamespace(q=q - 2e-4), 0.002)
    assert e.value.kind == "joint_limit"
    # Keep-out: find a configuration straight below home, 2.9 cm down (inside the 3 cm plane + margin).
    T = KIN.fk(HOME); T[2, 3] -= 0.0295
    qd = KIN.ik(T, HOME)
    gate2 = SafetyGate(LIMITS, KIN)
    with pytest.raises(SafetyTrip, match="keep-out") as e:
        gate2.check_servo_j(qd, SimpleNamespace(q=qd), 0.002)
    assert e.value.kind == "workspace"
    T = KIN.fk(HOME); T[0, 3] += 0.07
    qx = KIN.ik(T, HOME)
    with pytest.raises(SafetyTrip, match="workspace box"):
        SafetyGate(LIMITS, KIN).check_servo_j(qx, SimpleNamespace(q=qx), 0.002)


def test_acceleration_and_tcp_speed():
    gate, state = _gate()
    d = np.r_[0, 0, 0, 0, 0, 1.0]
    gate.check_servo_j(HOME, state, 0.002)
    gate.check_servo_j(HOME + 0.0001 * d, state, 0.002)
    # From 0.05 rad/s to 3 rad/s in one period: acceleration ~1500 rad/s^2.
    with pytest.raises(SafetyTrip) as e:
        gate.check_servo_j(HOME + 0.0001 * d + 0.006 * d, state, 0.002)
    assert e.value.kind == "acceleration"
    # TCP speed: the shoulder at 0.9 rad/s moves the TCP ~0.4 m/s; ramp up gently to it.
    g2 = SafetyGate(Limits(a_max=np.full(6, 1e6), workspace=[-2, -2, -2, 2, 2, 2]), KIN)
    q = HOME.copy()
    g2.check_servo_j(q, SimpleNamespace(q=q), 0.002)
    with pytest.raises(SafetyTrip) as e:
        for _ in range(5):
            q = q + np.r_[0.0018, 0, 0, 0, 0, 0]
            g2.check_servo_j(q, None, 0.002)
    assert e.value.kind == "tcp_speed"


def test_gated_robot_latch_and_reset():
    fake = FakeRobot(HOME)
    trips = []
    gated = GatedRobot(fake, SafetyGate(LIMITS, KIN), on_trip=trips.append)
    gated.state()
    gated.servo_j(HOME + 1e-4, 0.002, 0.1, 300)
    with pytest.raises(SafetyTrip):
        gated.servo_j(HOME + 0.5, 0.002, 0.1, 300)
    assert fake.log[-1] == ("servo_stop",) and len(trips) == 1
    for call in (lambda: gated.servo_j(HOME, 0.002, 0.1, 300), lambda: gated.move_j(HOME),
                 lambda: gated.servo_l(KIN.fk_pose(HOME), 0.002, 0.1, 300)):
        with pytest.raises(SafetyTrip, match="tripped"):
            call()
    gated.stop_l(1.0)                  # stops always pass
    gated.trigger_protective_stop()
    assert [e[0] for e in fake.log[-2:]] == ["stop_l", "protective_stop"]
    gated.reset()
    gated.state()
    gated.servo_j(fake.q + 1e-4, 0.002, 0.1, 300)
    assert fake.log[-1][0] == "servo_j"
    # A driver method that is not listed is not reachable through the gate.
    assert not hasattr(gated, "speed_j") and not hasattr(gated, "move_l")


def test_servo_l_is_gated_through_ik():
    fake = FakeRobot(HOME)
    gated = GatedRobot(fake, SafetyGate(LIMITS, KIN))
    gated.state()
    pose = KIN.fk_pose(HOME)
    gated.servo_l(pose, 0.002, 0.1, 300)
    assert fake.log[-1][0] == "servo_l"
    far = pose.copy(); far[2] -= 0.05      # 5 cm in one period
    with pytest.raises(SafetyTrip):
        gated.servo_l(far, 0.002, 0.1, 300)
    assert fake.log[-1] == ("servo_stop",)


def test_move_j_path_and_speed():
    lim = Limits(workspace=[-2, -2, -2, 2, 2, 2],
                 keep_out=(KeepOut(np.array([0, 0, P_HOME[2] - 0.05]), np.array([0, 0, 1.0])),))
    gate = SafetyGate(lim, KIN)
    st_ = SimpleNamespace(q=HOME.copy())
    # Shoulder move of 0.5 rad: the TCP speed cap lowers v well below 1.05 rad/s.
    target = HOME + np.r_[0.5, 0, 0, 0, 0, 0]
    _, v, _ = gate.check_move_j(target, st_, 1.05, 1.4)
    J = [np.linalg.norm((KIN.jacobian(HOME + s * (target - HOME)) @ np.r_[1.0, 0, 0, 0, 0, 0])[:3])
         for s in np.linspace(0, 1, 20)]
    assert v * max(J) <= 0.25 + 1e-9 and v < 1.05
    # A move whose straight joint path dips below the plane is refused even though both ends are fine.
    T = KIN.fk(HOME); T[2, 3] -= 0.2
    low = KIN.ik(T, HOME)
    with pytest.raises(SafetyTrip):
        gate.check_move_j(low, st_, 1.0, 1.0)
    with pytest.raises(SafetyTrip):
        gate.check_move_j(target, st_, float("nan"), 1.0)


def test_limits_from_config():
    geo = CellGeometry()
    lim = limits_from_config({"tcp_speed": 0.2, "joint_acc": 10, "joint_speed_scale": 0.5}, geo, KIN, "cell.yaml: ")
    assert lim.tcp_speed == 0.2 and np.allclose(lim.a_max, 10) and np.allclose(lim.v_max, math.pi / 2)
    np.testing.assert_allclose(lim.workspace, geo.workspace)
    assert len(lim.keep_out) == 1 and lim.keep_out[0].point[2] == pytest.approx(geo.base_T_tray[2])
    lim = limits_from_config({"keep_out": [{"point": [0, 0, 0.1], "normal": [0, 0, 2], "margin": 0.01}]})
    np.testing.assert_allclose(lim.keep_out[0].normal, [0, 0, 1])
    assert lim.keep_out[0].distance([0, 0, 0.105]) < 0
    assert Limits.from_config({}).tcp_speed == 0.25
    for doc, where in (({"tcp_sped": 0.2}, "limits.tcp_sped"), ({"tcp_speed": -1}, "limits.tcp_speed"),
                       ({"workspace": [0, 0, 0, -1, 1, 1]}, "limits.workspace"),
                       ({"keep_out": [{"point": [0, 0, 0], "normal": [0, 0, 0]}]}, "limits.keep_out[0].normal"),
                       ({"joint_acc": [1, 2, 3]}, "limits.joint_acc"),
                       ({"joint_min": [1] * 6, "joint_max": [0] * 6}, "limits.joint_max")):
        with pytest.raises(ConfigError, match=where.replace("[", r"\[").replace("]", r"\]")):
            limits_from_config(doc, source="cell.yaml: ")


def _state(**kw):
    base = {"t": 0.0, "q": np.zeros(6), "tcp_force": np.zeros(6), "safety_mode": 1,
            "safety_status_bits": 1, "runtime_state": 2, "connected": True}
    base.update(kw)
    return SimpleNamespace(**base)


def test_safety_mode_monitor():
    m = SafetyModeMonitor()
    assert m.check(0.0, _state()) is None
    assert m.check(0.0, _state(safety_mode=2, safety_status_bits=2)) is None     # reduced mode moves
    assert m.check(0.0, _state(safety_status_bits=1 | 4)).kind == "protective_stop"
    assert m.check(0.0, _state(safety_mode=3)).kind == "protective_stop"
    assert m.check(0.0, _state(safety_status_bits=1 << 7, safety_mode=7)).kind == "emergency_stop"
    assert m.check(0.0, _state(safety_mode=5, safety_status_bits=1 << 4)).kind == "safety_mode"
    # a program stop with normal safety trips once it lasts the grace (3 packages) ...
    assert m.check(0.0, _state(t=1.0, runtime_state=1)) is None
    assert m.check(0.0, _state(t=1.004, runtime_state=1)) is None
    trip = m.check(0.0, _state(t=1.006, runtime_state=1))
    assert trip.kind == "program_stopped" and "program stopped" in trip.reason and "STOPPED" in trip.reason
    m.reset()
    # ... so that a safety stop whose mode shows a package after the program ended is named as one
    assert m.check(0.0, _state(t=2.0, runtime_state=1)) is None
    assert m.check(0.0, _state(t=2.002, runtime_state=1, safety_mode=7, safety_status_bits=1 << 7)).kind \
        == "emergency_stop"
    assert m.check(0.0, _state(t=3.0)) is None                       # playing again: the grace restarts
    assert m.check(0.0, _state(t=3.002, runtime_state=1)) is None
    assert m.check(0.0, _state(connected=False)).kind == "link_lost"
    assert SafetyModeMonitor(require_program=False).check(0.0, _state(runtime_state=1)) is None


def test_state_freshness_monitor():
    m = StateFreshnessMonitor(timeout=0.05)
    t = 0.0
    for i in range(50):                      # advancing: fine
        t += 0.002
        assert m.check(t, _state(t=t)) is None
    frozen = t
    trip = None
    for i in range(40):                      # frozen timestamp
        t += 0.002
        trip = m.check(t, _state(t=frozen))
        if trip:
            break
    assert trip is not None and trip.kind == "state_stale"
    assert 0.05 < t - frozen <= 0.054
    # Another clock: only the frozen-ness counts.
    m2 = StateFreshnessMonitor(0.05, same_clock=False)
    assert m2.check(100.0, _state(t=3.0)) is None and m2.check(100.04, _state(t=3.04)) is None
    assert m2.check(100.2, _state(t=3.04)).kind == "state_stale"
    m3 = StateFreshnessMonitor(0.05)
    assert m3.check(0.0, None) is None and m3.check(0.06, None).kind == "state_stale"


def test_camera_and_force_monitors():
    c = CameraStalenessMonitor(0.5)
    assert c.check(0.0, None, None) is None
    assert c.check(0.4, None, None) is None
    assert c.check(0.6, None, None).kind == "camera_stale"
    assert c.check(1.0, None, 0.9) is None
    assert c.check(1.5, None, 0.9).kind == "camera_stale"
    f = ForceMonitor(40.0, samples=3)
    hit = _state(tcp_force=np.r_[0, 0, 45.0, 0, 0, 0])
    ok = _state(tcp_force=np.r_[5.0, -3, 2, 0.1, 0, 0])
    assert f.check(0, hit) is None and f.check(0, hit) is None and f.check(0, ok) is None   # spike
    assert f.check(0, hit) is None and f.check(0, hit) is None
    assert f.check(0, hit).kind == "collision"
    assert f.check(0, _state(tcp_force=np.r_[np.nan, 0, 0, 0, 0, 0])).kind == "collision"


def test_deadline_monitor():
    d = DeadlineMonitor(max_missed=3, window=1.0)
    stats = SimpleNamespace(missed=0, over_2x=0)
    assert d.check(0.0, loop_stats=stats) is None
    stats.missed = 2
    assert d.check(0.5, loop_stats=stats) is None
    stats.missed = 3
    assert d.check(2.0, loop_stats=stats) is None     # 1 more since t = 0.5 .. window moved on
    stats.missed, stats.over_2x = 5, 2
    assert d.check(2.5, loop_stats=stats).kind == "deadline"
    assert DeadlineMonitor(0).check(0.0, loop_stats={"missed": 4}) is None   # first sample is the baseline


def test_monitor_set_reports_first_trip_and_keeps_every_memory():
    ms = MonitorSet.from_limits(Limits(tcp_force=10.0, force_samples=1))
    assert ms.check(0.0, _state(t=0.0), 0.0, SimpleNamespace(missed=0, over_2x=0)) is None
    trip = ms.check(0.002, _state(t=0.002, safety_status_bits=4, tcp_force=np.r_[0, 0, 20, 0, 0, 0]), 0.0, None)
    assert trip.kind == "protective_stop" and ms.tripped is trip
    ms.reset()
    assert ms.tripped is None


def test_gate_with_mock_robot_and_control_loop():
    """End to end: a ruckig track streamed through the gate into the mock UR5e; then a bad target."""
    pytest.importorskip("drivers.mock_robot")
    from drivers.clock import SimClock
    from drivers.control_loop import ControlLoop
    from drivers.mock_robot import MockRobot
    from planning.motion import JointStreamer, WaypointTrack

    clock = SimClock()
    robot = MockRobot(clock, KIN, q0=HOME)
    robot.connect()
    lim = Limits(workspace=[-0.8, -0.8, 0.0, 0.8, 0.8, 0.9])
    gated = GatedRobot(robot, SafetyGate(lim, KIN))
    streamer = JointStreamer(v_max=KIN.v_max * 0.5, a_max=KIN.a_max * 0.5)
    T = KIN.fk(HOME); T[0, 3] += 0.05; T[2, 3] -= 0.05
    goal = KIN.ik(T, HOME)
    streamer.reset(HOME)
    track = WaypointTrack(streamer, np.linspace(HOME, goal, 5), kin=KIN, tcp_speed=0.1)
    loop = ControlLoop(gated, track, clock)
    loop.sync_from_robot()       # the measured (noisy) state: the track restarts from it
    loop.run_for(10.0, until_done=True)
    assert loop.fault == "" and loop.done
    loop.run_for(0.6)            # the controller's lookahead lag: let the arm settle on the goal
    assert loop.fault == ""
    np.testing.assert_allclose(robot.true_q,
                               goal, atol=2e-3)
    # A command teleporting the arm is refused; the arm is stopped and the reason reported.
    gated.state()
    with pytest.raises(SafetyTrip):
        gated.servo_j(goal + 0.3, 0.002, 0.1, 300)
    assert gated.tripped is not None and "steps" in gated.tripped.reason


@pytest.mark.parametrize("fault,kind", [("protective_stop", "protective_stop"),
                                        ("emergency_stop", "emergency_stop"),
                                        ("frozen_state", "state_stale")])
def test_monitors_catch_mock_faults_and_the_arm_comes_to_rest(fault, kind):
    """Fault injection on the mock UR5e while streaming: the monitors trip with the right kind,
    the gate latches and stops the arm, and it comes to rest."""
    pytest.importorskip("drivers.mock_robot")
    from drivers.clock import SimClock
    from drivers.mock_robot import MockRobot
    from planning.motion import JointStreamer

    clock = SimClock()
    robot = MockRobot(clock, KIN, q0=HOME)
    robot.connect()
    lim = Limits(workspace=[-0.8, -0.8, 0.0, 0.8, 0.8, 0.9])
    gated = GatedRobot(robot, SafetyGate(lim, KIN))
    mons = MonitorSet.from_limits(lim, camera=False)
    s = JointStreamer(v_max=KIN.v_max * 0.3, a_max=KIN.a_max * 0.5)
    st_ = gated.state()
    s.reset(st_.q)
    s.set_target(HOME + np.r_[0.0, 0, 0, 0, 0, 1.0])       # wrist 3 turns: TCP stays put
    trip = None
    for i in range(1500):
        st_ = gated.state()
        if i == 300:
            robot.inject(fault, duration=None if fault != "frozen_state" else 1.0)
        trip = mons.check(clock.now(), st_, None, None)
        if trip is not None:
            gated.halt(trip)
            break
        q, _, _, _ = s.step()
        gated.servo_j(q, 0.002, 0.1, 300)
        clock.advance(0.002)
    assert trip is not None and trip.kind == kind, trip
    assert 0.6 <= trip.t <= 0.6 + lim.state_timeout + 0.01
    assert gated.tripped is not None and gated.tripped.kind == kind
    with pytest.raises(SafetyTrip):
        gated.servo_j(s.q, 0.002, 0.1, 300)
    clock.advance(1.5)
    q_a = robot.true_q
    clock.advance(0.1)
    assert np.max(np.abs(robot.true_q - q_a)) < 1e-6   # at rest


def test_links_respect_keep_out_planes():
    # Tool pointing up: the TCP clears a plane that the flange and the wrist are below.
    T = np.eye(4); T[:3, 3] = (0.45, -0.10, 0.30)
    q = KIN.ik(T, HOME)
    assert q is not None
    plane = KeepOut(np.array([0, 0, 0.2]), np.array([0, 0, 1.0]), 0.0)
    lim = Limits(workspace=[-2, -2, -2, 2, 2, 2], keep_out=(plane,))
    with pytest.raises(SafetyTrip, match="inside keep-out") as e:
        SafetyGate(lim, KIN).check_servo_j(q, SimpleNamespace(q=q), 0.002)
    assert not e.value.reason.startswith("TCP")
    # Without the link check only the TCP counts, and it is above the plane.
    lim2 = Limits(workspace=[-2, -2, -2, 2, 2, 2], keep_out=(plane,), check_links=False)
    SafetyGate(lim2, KIN).check_servo_j(q, SimpleNamespace(q=q), 0.002)


def test_halt_from_another_thread_stops_a_running_move_j():
    import threading

    from safety.monitors import Trip

    class Blocking(FakeRobot):
        def __init__(self, q0):
            super().__init__(q0)
            self.started, self.release = threading.Event(), threading.Event()

        def move_j(self, q, v, a, **kw):
            self.log.append(("move_j", np.array(q), v, a))
            self.started.set()
            assert self.release.wait(5.0)

        def stop_l(self, a=10.0):
            super().stop_l(a)
            self.release.set()            # the controller aborts the move

    fake = Blocking(HOME)
    trips = []
    gated = GatedRobot(fake, SafetyGate(Limits(workspace=[-2, -2, -2, 2, 2, 2]), KIN), on_trip=trips.append)
    th = threading.Thread(target=gated.move_j, args=(HOME + 0.05, 0.5, 1.0))
    th.start()
    assert fake.started.wait(5.0)
    gated.halt(Trip("collision", "TCP force 55 N over 40 N", 1.0))
    th.join(5.0)
    assert not th.is_alive()
    names = [e[0] for e in fake.log]
    assert names[-2:] == ["servo_stop", "stop_l"]
    assert gated.tripped.kind == "collision" and len(trips) == 1
    gated.halt("again")                  # a second halt stops again but reports once
    assert len(trips) == 1 and fake.log[-1][0] == "servo_stop"
