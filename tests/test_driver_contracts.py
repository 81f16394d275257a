"""Every driver protocol against its mock, and the real drivers against fakes of what they talk to:
URRTDERobot over fake rtde_control/rtde_receive modules backed by the same SimArm, the Robotiq client
over the fake URCap, the OpenCV camera over a recorded file. Plus the factory's config handling."""
import logging
import threading
import types

import cv2
import numpy as np
import pytest

from drivers.camera import Camera, Frame
from drivers.clock import SimClock, WallClock
from drivers.factory import make_camera, make_gripper, make_robot
from drivers.fake_urcap import FakeURCap
from drivers.gripper import Gripper, GripperState
from drivers.mock_camera import MockCamera
from drivers.mock_gripper import GripperModel, MockGripper
from drivers.mock_robot import STEP, ArmParams, MockRobot, SimArm
from drivers.opencv_camera import OpenCVCamera
from drivers.robot import Robot, RobotState, SafetyMode
from drivers.robotiq import RobotiqURCap
from drivers.ur_rtde_robot import FLAGS, URRTDERobot, flags_from_names, validate_host
from planning.validate import ConfigError


# -- fake ur_rtde: a controller (SimArm on a SimClock) behind the two Python interfaces ---------------
class FakeController:
    EPOCH = 1234.5          # the controller's clock started long before ours

    def __init__(self, clock):
        self.clock = clock
        self.arm = SimArm(params=ArmParams(noise_q=0.0), t0=clock.now())
        self.link = True
        self.frozen = False
        self.calls = []
        self.ctor_args = {}

    def sync(self):
        while self.arm.t + STEP <= self.clock.now() + 1e-12:
            self.arm.step(STEP)
            if not self.frozen:
                self.snap = self.arm.sense(noisy=False)
        if not hasattr(self, "snap"):
            self.snap = self.arm.sense(noisy=False)


def fake_modules(ctrl):
    class RTDEReceiveInterface:
        def __init__(self, host, frequency=-1.0, variables=(), verbose=False, upper=False, rt_priority=0, /):
            if not ctrl.link:
                raise RuntimeError("Timeout connecting to UR dashboard server.")
            ctrl.ctor_args["receive"] = (host, frequency)

        def isConnected(self):
            return ctrl.link

        def reconnect(self):
            return ctrl.link

        def disconnect(self):
            ctrl.calls.append(("r.disconnect",))

        def _s(self):
            ctrl.sync()
            return ctrl.snap

        def getTimestamp(self):
            return self._s().t + ctrl.EPOCH

        def getActualQ(self):
            return list(self._s().q)

        def getActualQd(self):
            return list(self._s().dq)

        def getActualTCPPose(self):
            return list(self._s().tcp_pose)

        def getActualTCPSpeed(self):
            return list(self._s().tcp_speed)

        def getActualTCPForce(self):
            return list(self._s().tcp_force)

        def getSafetyMode(self):
            return self._s().safety_mode

        def getSafetyStatusBits(self):
            return self._s().safety_status_bits

        def getRuntimeState(self):
            return self._s().runtime_state

        def getRobotMode(self):
            return self._s().robot_mode

    class RTDEControlInterface:
        def __init__(self, host, frequency=-1.0, flags=1, ur_cap_port=50002, rt_priority=0, /):
            if not ctrl.link:
                raise RuntimeError("Timeout connecting to UR dashboard server.")
            ctrl.ctor_args["control"] = (host, frequency, flags, ur_cap_port, rt_priority)

        def _rec(self, *a):
            ctrl.calls.append(a)
            if not ctrl.link:
                raise RuntimeError("RTDE control is not connected")
            ctrl.sync()

        # pybind-style: positional only, like ur_rtde's bindings are used
        def servoJ(self, q, speed, acc, time, lookahead, gain, /):
            self._rec("servoJ", q, speed, acc, time, lookahead, gain)
            assert isinstance(q, list) and all(isinstance(v, float) for v in q)
            if not (0.03 <= lookahead <= 0.2 and 100 <= gain <= 2000):
                raise RuntimeError("lookahead or gain out of range")
            return ctrl.arm.command_servo_j(q, time, lookahead, gain)

        def servoL(self, pose, speed, acc, time, lookahead, gain, /):
            self._rec("servoL", pose)
            q = ctrl.arm.kin.ik_pose(np.array(pose), ctrl.arm.q)
            return ctrl.arm.command_servo_j(q, time, lookahead, gain)

        def servoStop(self, a=10.0, /):
            self._rec("servoStop", a)
            ctrl.arm.command_stop(a)
            return True

        def stopL(self, a, asynchronous, /):
            self._rec("stopL", a, asynchronous)
            ctrl.arm.command_stop(a * 10)
            return True

        def moveJ(self, q, speed, acc, asynchronous, /):
            self._rec("moveJ", q, speed, acc, asynchronous)
            ok = ctrl.arm.command_move_j(q, speed, acc)
            while ok and not ctrl.arm.move_done():          # blocking, like asynchronous=False
                ctrl.clock.advance(STEP)
                ctrl.sync()
            return ok

        def triggerProtectiveStop(self):
            self._rec("triggerProtectiveStop")
            ctrl.arm.protective_stop()
            return True

        def setWatchdog(self, f, /):
            self._rec("setWatchdog", f)
            ctrl.arm.set_watchdog(f)
            return True

        def kickWatchdog(self):
            self._rec("kickWatchdog")
            ctrl.arm.kick_watchdog()
            return True

        def isConnected(self):
            return ctrl.link

        def reconnect(self):
            return ctrl.link

        def stopScript(self):
            ctrl.calls.append(("stopScript",))

        def disconnect(self):
            ctrl.calls.append(("c.disconnect",))

    return (types.SimpleNamespace(RTDEControlInterface=RTDEControlInterface),
            types.SimpleNamespace(RTDEReceiveInterface=RTDEReceiveInterface))


# -- the robot contract --------------------------------------------------------------------------
class MockSide:
    def __init__(self):
        self.clock = SimClock()
        self.robot = MockRobot(self.clock, params=ArmParams(noise_q=0.0))

    def true_q(self):
        return self.robot.true_q

    def drop(self):
        self.robot.inject("link_loss")

    def restore(self):
        self.robot.clear("link_loss")


class RealSide:
    def __init__(self):
        self.clock = SimClock()
        self.ctrl = FakeController(self.clock)
        c, r = fake_modules(self.ctrl)
        self.robot = URRTDERobot("127.0.0.1", clock=self.clock, control_module=c, receive_module=r,
                                 reconnect_backoff=0.0)

    def true_q(self):
        self.ctrl.sync()
        return self.ctrl.arm.q.copy()

    def drop(self):
        self.ctrl.link = False

    def restore(self):
        self.ctrl.link = True


@pytest.fixture(params=["mock", "ur_rtde"])
def side(request):
    return MockSide() if request.param == "mock" else RealSide()


def test_robot_contract(side):
    robot, clock = side.robot, side.clock
    assert isinstance(robot, Robot)
    robot.connect()
    st = robot.state()
    assert isinstance(st, RobotState) and st.connected and st.can_move and st.reason == ""
    for name in ("q", "dq", "tcp_pose", "tcp_speed", "tcp_force"):
        assert np.asarray(getattr(st, name)).shape == (6,), name
    assert abs(st.t - clock.now()) <= 2 * STEP            # on the host clock, whatever the controller's epoch
    # streaming
    target = side.true_q() + np.array([0.1, -0.1, 0.1, 0.05, 0.05, 0.05])
    for _ in range(500):
        clock.advance(STEP)
        robot.servo_j(target, STEP, 0.1, 300)
    assert np.allclose(robot.state().q, target, atol=1e-4)
    # arguments ur_rtde would reject never reach the wire
    for bad in ((STEP, 0.01, 300), (STEP, 0.1, 5000)):
        with pytest.raises(ValueError):
            robot.servo_j(target, *bad)
    with pytest.raises(ValueError):
        robot.servo_j([0.0] * 5, STEP, 0.1, 300)
    # stop to rest
    for _ in range(50):
        clock.advance(STEP)
        robot.servo_j(target + 0.3, STEP, 0.1, 300)
    robot.servo_stop(10.0)
    clock.advance(1.0)
    assert np.abs(robot.state().dq).max() < 1e-6
    # protective stop
    robot.trigger_protective_stop()
    clock.advance(STEP)
    st = robot.state()
    assert st.safety_mode == SafetyMode.PROTECTIVE_STOP and st.protective_stopped
    assert "protective stop" in st.reason and not st.can_move
    # link loss and reconnect
    side.drop()
    with pytest.raises(ConnectionError, match="lost"):
        robot.state()
    with pytest.raises(ConnectionError):
        robot.servo_j(target, STEP, 0.1, 300)
    assert not robot.reconnect()
    side.restore()
    assert robot.reconnect()
    assert robot.state().connected


def test_move_j_contract(side):
    robot, clock = side.robot, side.clock
    robot.connect()
    target = side.true_q() + 0.2
    robot.move_j(target, 1.0, 2.0)
    assert np.allclose(side.true_q(), target, atol=1e-3)
    assert clock.now() > 0.2


# -- URRTDERobot specifics ---------------------------------------------------------------------------
def test_ur_rtde_constructors_get_positional_args_and_flags():
    s = RealSide()
    s.robot.flags = flags_from_names(["upload_script", "no_ext_ft"])
    s.robot.connect()
    assert s.ctrl.ctor_args["receive"] == ("127.0.0.1", 500.0)
    assert s.ctrl.ctor_args["control"] == ("127.0.0.1", 500.0, FLAGS["upload_script"] | FLAGS["no_ext_ft"],
                                           50002, 0)
    s.robot.servo_j(s.true_q(), STEP, 0.1, 300)
    name, _q, _speed, _acc, dt, la, gain = s.ctrl.calls[-1]
    assert name == "servoJ" and (dt, la, gain) == (STEP, 0.1, 300.0)


def test_ur_rtde_connect_failure_is_a_connection_error_with_a_fix():
    s = RealSide()
    s.ctrl.link = False
    with pytest.raises(ConnectionError, match="cannot connect to 127.0.0.1.*fix"):
        s.robot.connect()


def test_ur_rtde_warns_when_other_threads_already_run(caplog):
    s = RealSide()
    ev = threading.Event()
    th = threading.Thread(target=ev.wait, name="early-bird")
    th.start()
    try:
        with caplog.at_level(logging.WARNING, logger="drivers.ur_rtde_robot"):
            s.robot.connect()
        assert "early-bird" in caplog.text
    finally:
        ev.set()
        th.join()


def test_ur_rtde_frozen_stream_shows_as_a_timestamp_that_stops():
    s = RealSide()
    s.robot.connect()
    s.clock.advance(0.1)
    t1 = s.robot.state().t
    s.ctrl.frozen = True
    s.clock.advance(0.1)
    assert s.robot.state().t == t1
    s.ctrl.frozen = False
    s.clock.advance(0.01)
    assert s.robot.state().t > t1


def test_ur_rtde_refused_command_is_a_robot_error():
    from drivers.robot import RobotError
    s = RealSide()
    s.robot.connect()
    s.robot.trigger_protective_stop()
    with pytest.raises(RobotError, match="refused"):
        s.robot.servo_j(s.true_q(), STEP, 0.1, 300)       # the script is stopped: servoJ returns False


def test_ur_rtde_protective_stop_reported_false_is_success_when_the_state_shows_it(monkeypatch):
    from drivers.robot import RobotError
    s = RealSide()
    s.robot.connect()
    ctl = s.robot._c

    def like_ur_rtde():             # the script halts before it can say "done": False
        s.ctrl.arm.protective_stop()
        s.clock.advance(STEP)       # the state shows it from the controller's next cycle
        return False
    monkeypatch.setattr(ctl, "triggerProtectiveStop", like_ur_rtde)
    s.robot.trigger_protective_stop()
    assert s.robot.state().protective_stopped
    s2 = RealSide()
    s2.robot.connect()
    s2.robot.pstop_confirm_s = 0.02
    monkeypatch.setattr(s2.robot._c, "triggerProtectiveStop", lambda: False)   # refused, nothing happened
    with pytest.raises(RobotError, match="no protective stop seen"):
        s2.robot.trigger_protective_stop()


def test_ur_rtde_disconnect_is_idempotent():
    s = RealSide()
    s.robot.connect()
    s.robot.disconnect()
    s.robot.disconnect()
    calls = [c[0] for c in s.ctrl.calls if c[0] in ("stopScript", "c.disconnect", "r.disconnect")]
    # the script is stopped first; the two interfaces then disconnect in parallel, once each
    assert calls[0] == "stopScript" and sorted(calls[1:]) == ["c.disconnect", "r.disconnect"]
    assert not s.robot.connected


def _stub_robot(c_flags, r_flags, stamp):
    """A URRTDERobot on the wall clock over stubs: connection flags from iterators, a timestamp fn."""
    class C:
        def __init__(self, *a):
            pass

        def isConnected(self):
            return next(c_flags)

        def stopScript(self):
            pass

        def disconnect(self):
            pass

    class R(C):
        def isConnected(self):
            return next(r_flags)

        def getTimestamp(self):
            return stamp()
    return URRTDERobot("127.0.0.1", clock=WallClock(), control_module=types.SimpleNamespace(RTDEControlInterface=C),
                       receive_module=types.SimpleNamespace(RTDEReceiveInterface=R), settle_s=0.05,
                       settle_timeout_s=0.3)


def test_ur_rtde_link_settles_only_when_steady():
    import itertools
    import time
    live = _stub_robot(itertools.repeat(True), itertools.repeat(True), time.monotonic)
    live.connect()
    t0 = time.monotonic()
    assert live.wait_link_settled() and time.monotonic() - t0 < 0.1          # a live stream: at once
    frozen = _stub_robot(itertools.repeat(True), itertools.repeat(True), lambda: 5.0)
    frozen.connect()
    assert not frozen.wait_link_settled()                                     # up but not advancing
    flapping = _stub_robot(itertools.cycle([True, False]), itertools.repeat(False), lambda: 5.0)
    flapping.connect()
    assert not flapping.wait_link_settled()                                   # reconnecting on its own
    down = _stub_robot(itertools.repeat(False), itertools.repeat(False), lambda: 5.0)
    down.connect()
    t0 = time.monotonic()
    assert down.wait_link_settled() and 0.04 < time.monotonic() - t0 < 0.3  # steadily down


@pytest.mark.parametrize("host", ["192.168.1.10", "ur5e-lab.local", "localhost", "::1"])
def test_valid_hosts(host):
    assert validate_host(host) == host


@pytest.mark.parametrize("host", ["", "  ", "192.168.1.10:30004", "http://robot", "300.1.1.1", "a b", None, 42])
def test_invalid_hosts_name_the_field(host):
    with pytest.raises(ConfigError, match=r"^robot\.host: "):
        validate_host(host)


def test_unknown_flag_names_the_field():
    with pytest.raises(ConfigError, match=r"robot\.flags\[1\]: unknown flag 'fast'"):
        flags_from_names(["upload_script", "fast"])


# -- the gripper contract ------------------------------------------------------------------------
@pytest.fixture(params=["mock", "robotiq"])
def gripper(request):
    if request.param == "mock":
        g = MockGripper(SimClock(), object_width=0.015, activation_time=0.3)
        g.connect()
        yield g
        return
    with FakeURCap(GripperModel(object_width=0.015, activation_time=0.3)) as srv:
        g = RobotiqURCap(*srv.address, timeout=1.0, poll=0.01)
        g.connect()
        yield g
        g.disconnect()


def test_gripper_contract(gripper):
    assert isinstance(gripper, Gripper)
    gripper.activate()
    st = gripper.state()
    assert isinstance(st, GripperState) and st.activated and not st.fault and not st.estopped
    gripper.close(force=20, speed=255)
    st = gripper.wait(timeout=3.0)
    assert st.object_detected and st.width == pytest.approx(0.015, abs=0.001)
    gripper.open()
    st = gripper.wait(timeout=3.0)
    assert st.pos == 0 and not st.object_detected
    gripper.move(100, 200, 50)
    assert gripper.wait(timeout=3.0).pos == 100
    with pytest.raises(ValueError):
        gripper.move(300)


# -- the camera contract -----------------------------------------------------------------------------
@pytest.fixture(params=["mock", "opencv"])
def camera(request, tmp_path):
    if request.param == "mock":
        clock = SimClock()

        def render(cm, xy, dlo, extras, rng):
            return np.full((12, 16, 3), 7, np.uint8)
        cam = MockCamera(object(), None, None, clock, fps=20, render=render)
        yield cam, lambda: clock.advance(0.06)
        return
    path = str(tmp_path / "c.avi")
    wr = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (16, 12))
    for i in range(30):
        wr.write(np.full((12, 16, 3), 7 * i, np.uint8))
    wr.release()
    cam = OpenCVCamera(path)
    yield cam, lambda: threading.Event().wait(0.12)
    cam.stop()


def test_camera_contract(camera):
    cam, wait = camera
    assert isinstance(cam, Camera)
    cam.start()
    wait()
    f = cam.latest()
    assert isinstance(f, Frame) and f.image.dtype == np.uint8 and f.image.shape == (12, 16, 3)
    wait()
    g = cam.latest()
    assert g.index > f.index and g.t > f.t and g.dropped >= 0
    cam.stop()


# -- factory ---------------------------------------------------------------------------------------
def test_factory_builds_each_kind():
    clock = SimClock()
    assert isinstance(make_robot({"type": "mock", "noise": 0.0, "seed": 2}, clock), MockRobot)
    r = make_robot({"type": "ur_rtde", "host": "192.168.1.102", "flags": ["upload_script", "verbose"]})
    assert isinstance(r, URRTDERobot) and r.flags == 5 and isinstance(r.clock, WallClock)
    assert isinstance(make_gripper({"type": "mock", "force": 20}, clock), MockGripper)
    assert isinstance(make_gripper({"type": "robotiq", "host": "10.0.0.2", "port": 63352}), RobotiqURCap)
    cam = make_camera({"type": "opencv", "device": 0, "width": 640, "height": 480, "fps": 30})
    assert isinstance(cam, OpenCVCamera) and cam.source == 0
    cm = types.SimpleNamespace(width=640, height=480)
    assert isinstance(make_camera({"type": "mock", "fps": 15}, clock, camera_model=cm), MockCamera)


def test_factory_noise_zero_means_a_quiet_mock():
    clock = SimClock()
    r = make_robot({"type": "mock", "noise": 0.0}, clock)
    r.connect()
    assert np.array_equal(r.state().q, r.true_q)


@pytest.mark.parametrize("maker, cfg, match", [
    (make_robot, {"type": "ur5"}, r"robot\.type: must be one of ur_rtde\|mock"),
    (make_robot, {"type": "ur_rtde"}, r"robot\.host: must be"),
    (make_robot, {"type": "ur_rtde", "host": "1.2.3.4", "frequncy": 500}, r"robot\.frequncy: unknown key"),
    (make_robot, {"type": "ur_rtde", "host": "1.2.3.4", "frequency": 1000}, r"robot\.frequency: must be <= 500"),
    (make_robot, {"type": "mock", "noise": -1}, r"robot\.noise: must be >= 0"),
    (make_robot, {"type": "mock", "q0": [0, 0]}, r"robot\.q0: must be a list of 6"),
    (make_gripper, {"type": "robotiq", "host": "x y"}, r"gripper\.host: "),
    (make_gripper, {"type": "mock", "force": 300}, r"gripper\.force: must be <= 255"),
    (make_camera, {"type": "opencv", "device": 0, "source": "a.mp4"}, r"camera\.source: give either"),
    (make_camera, {"type": "opencv", "fps": -3}, r"camera\.fps: must be > 0"),
    (make_camera, {"type": "mock", "width": 320}, r"camera\.width: 320 differs"),
])
def test_factory_errors_name_the_field(maker, cfg, match):
    kw = {"clock": SimClock()}
    if maker is make_camera:
        kw["camera_model"] = types.SimpleNamespace(width=640, height=480)
    with pytest.raises(ConfigError, match=match):
        maker(cfg, **kw)
