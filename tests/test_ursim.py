"""The loopback UR controller simulator, driven by the real ur_rtde 1.6.5 client.

Two halves: fast in-process checks of the pieces (protocol codec, program splitting,
motion math, the emulated control script's register handshake, dashboard replies),
and end-to-end checks where ``rtde_control``/``rtde_receive`` connect to a simulator
in its own process (``start_simulator``) and must see what a real arm would show.
"""
from __future__ import annotations

import math
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.robot import RobotMode, RuntimeState, SafetyMode
from drivers.ursim import motion
from drivers.ursim.controller import Controller, SimConfig
from drivers.ursim.dashboard import handle_line
from drivers.ursim.rtde_server import INPUT_TYPES, OUTPUT_TYPES, Recipe
from drivers.ursim.script_port import make_program, move_path, register_offset, split_programs
from planning.ur5e import UR5e

# ---------------------------------------------------------------------------------------------
# In-process pieces
# ---------------------------------------------------------------------------------------------

FAKE_SCRIPT = ("def rtde_control():\n"
               "    global reg_offset_float = # float register offset\n0\n"
               "    global reg_offset_int = # int register offset\n0\n"
               "    def exec_move_path():\n        textmsg(\"exec_move_path\")\n        # inject move path\n"
               "\tsignal_async_progress(0)\n\tmovej([0.1,-1.5,1.2,-1.2,-1.5,0.2],a=1.4,v=1.05,r=0)\n"
               "    end\n"
               "        textmsg(\"RTDE Control Script Loaded (14.02.2024-12:23)\")\n"
               "        while keep_running:\n            sync()\n        end\n"
               "end\n")


@settings(max_examples=40, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=len(FAKE_SCRIPT)), max_size=8))
def test_script_stream_yields_one_program_however_it_is_chunked(cuts):
    buf, items = "", []
    bounds = sorted(set(cuts)) + [len(FAKE_SCRIPT)]
    start = 0
    for b in bounds:
        buf += FAKE_SCRIPT[start:b]
        start = b
        got, buf = split_programs(buf)
        items += got
    assert items == [("program", FAKE_SCRIPT)]
    assert buf == ""


def test_statements_and_program_markers():
    items, rest = split_programs("stopl(1.0)\ntextmsg(\"hi\")\ndef f():\n  sync()\nend\npartial")
    assert items == [("statement", "stopl(1.0)"), ("statement", 'textmsg("hi")'), ("program", "def f():\n  sync()\nend\n")]
    assert rest == "partial"
    assert register_offset(FAKE_SCRIPT) == 0
    assert register_offset(FAKE_SCRIPT.replace("offset\n0", "offset\n24")) == 24
    (kind, is_pose, vals, kw), = move_path(FAKE_SCRIPT)
    assert kind == "movej" and not is_pose and vals[0] == 0.1 and kw == {"a": 1.4, "v": 1.05, "r": 0.0}


def _vec(n):
    return st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=n, max_size=n)


@settings(max_examples=50, deadline=None)
@given(d=st.floats(-1e9, 1e9, allow_nan=False), i=st.integers(-2**31, 2**31 - 1), u=st.integers(0, 2**32 - 1),
       v6=_vec(6), v3=_vec(3))
def test_recipe_round_trip_is_big_endian(d, i, u, v6, v3):
    names = ["timestamp", "robot_mode", "runtime_state", "actual_q", "elbow_position"]
    r = Recipe(3, names, [OUTPUT_TYPES[n] for n in names])
    pkt = r.encode([d, i, u, v6, v3])
    size, mtype = struct.unpack(">HB", pkt[:3])
    assert size == len(pkt) == 3 + 1 + 8 + 4 + 4 + 48 + 24 and mtype == ord("U")
    assert pkt[3] == 3
    assert struct.unpack(">d", pkt[4:12])[0] == d
    back = r.decode(pkt[3:])
    assert back == {"timestamp": d, "robot_mode": i, "runtime_state": u, "actual_q": v6, "elbow_position": v3}


def test_input_types_match_what_the_control_interface_sets_up():
    assert INPUT_TYPES["input_int_register_0"] == "INT32"
    assert INPUT_TYPES["input_double_register_23"] == "DOUBLE"
    assert INPUT_TYPES["external_force_torque"] == "VECTOR6D"
    short = Recipe(2, ["input_int_register_0", "input_double_register_0"], ["INT32", "DOUBLE"])
    assert short.decode(bytes([2]) + struct.pack(">i", 11)) == {"input_int_register_0": 11}


def test_every_output_variable_is_published_with_its_declared_arity():
    from drivers.ursim.rtde_server import TYPES
    snap = Controller(SimConfig()).latest()
    for name, t in OUTPUT_TYPES.items():
        val = snap.get(name)
        n = len(val) if isinstance(val, list) else 1
        assert n == TYPES[t][1], name
    # ur_rtde's receive interface asks for these 58 on PolyScope 5.15: none may be NOT_FOUND.
    asked = ("timestamp target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
             "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
             "target_TCP_pose target_TCP_speed actual_digital_input_bits joint_temperatures "
             "actual_execution_time robot_mode joint_mode safety_mode actual_tool_accelerometer speed_scaling "
             "target_speed_fraction actual_momentum actual_main_voltage actual_robot_voltage "
             "actual_robot_current actual_joint_voltage actual_digital_output_bits runtime_state "
             "standard_analog_input0 standard_analog_input1 standard_analog_output0 standard_analog_output1 "
             "robot_status_bits safety_status_bits ft_raw_wrench payload payload_cog payload_inertia "
             "output_int_register_2").split()
    asked += [f"output_int_register_{i}" for i in range(12, 20)] + [f"output_double_register_{i}" for i in range(12, 20)]
    assert len(asked) == 58 and all(n in OUTPUT_TYPES for n in asked)


@settings(max_examples=60, deadline=None)
@given(d=st.floats(1e-4, 5.0), v=st.floats(0.01, 3.0), a=st.floats(0.05, 40.0))
def test_trapezoid_respects_speed_and_acceleration(d, v, a):
    T = motion.trapezoid_duration(d, v, a)
    ts = np.linspace(0.0, T, 401)
    s = np.array([motion.trapezoid_position(t, d, v, a) for t in ts])
    assert s[0] == 0.0 and abs(s[-1] - d) < 1e-9 * max(1.0, d)
    assert np.all(np.diff(s) >= -1e-12)
    h = ts[1] - ts[0]
    speed = np.diff(s) / h
    assert speed.max() <= v * (1 + 1e-6) + 1e-9
    # Minimal time: no profile within the limits covers d faster than bang-bang at (v, a).
    assert T <= max(2 * math.sqrt(d / a), d / v + v / a) + 1e-9


@settings(max_examples=30, deadline=None)
@given(p0=_vec(3), p1=_vec(3), r0=st.lists(st.floats(-2, 2), min_size=3, max_size=3),
       r1=st.lists(st.floats(-2, 2), min_size=3, max_size=3), s=st.floats(0, 1))
def test_pose_interpolation_ends_and_straight_line(p0, p1, r0, r1, s):
    a = np.array(p0 + r0) * np.r_[1e-6, 1e-6, 1e-6, 1, 1, 1]
    b = np.array(p1 + r1) * np.r_[1e-6, 1e-6, 1e-6, 1, 1, 1]
    ea, eb = motion.interpolate_pose(a, b, 0.0), motion.interpolate_pose(a, b, 1.0)
    assert np.allclose(motion.pose_to_se3(ea).homogeneous, motion.pose_to_se3(a).homogeneous, atol=1e-9)
    assert np.allclose(motion.pose_to_se3(eb).homogeneous, motion.pose_to_se3(b).homogeneous, atol=1e-9)
    mid = motion.interpolate_pose(a, b, s)
    assert np.allclose(mid[:3], (1 - s) * a[:3] + s * b[:3], atol=1e-12)
    d_ab = motion.pose_distance(a, b)[1]
    assert motion.pose_distance(a, mid)[1] <= d_ab + 1e-9


def same_pose(a, b, tol=1e-3) -> bool:
    """Poses equal as transforms (a rotation vector near pi has two spellings)."""
    return bool(np.allclose(motion.pose_to_se3(a).homogeneous, motion.pose_to_se3(b).homogeneous, atol=tol))


def _controller(**kw) -> Controller:
    ctl = Controller(SimConfig(noisy=False, script_start_delay_s=0.0, **kw))
    ctl.submit_program(make_program(FAKE_SCRIPT))
    for _ in range(3):
        ctl.step()
    assert ctl.arm.playing
    return ctl


def _send(ctl, cmd, doubles=(), ints=()):
    vals = {"input_int_register_0": cmd}
    vals.update({f"input_double_register_{i}": float(x) for i, x in enumerate(doubles)})
    vals.update({f"input_int_register_{i + 1}": int(x) for i, x in enumerate(ints)})
    ctl.write_inputs(vals)


def _steps(ctl, n):
    for _ in range(n):
        ctl.step()


def test_control_script_handshake_movej_then_clear():
    ctl = _controller()
    assert ctl.out_int[0] == 1                              # ready
    q0 = ctl.arm.q.copy()
    target = q0 + np.r_[0.2, -0.1, 0, 0, 0, 0.3]
    _send(ctl, 1, list(target) + [1.0, 2.0], [0])
    _steps(ctl, 5)
    assert ctl.out_int[0] == 1                              # executing: not done yet
    for _ in range(2000):
        ctl.step()
        if ctl.out_int[0] == 2:
            break
    assert ctl.out_int[0] == 2
    assert np.max(np.abs(ctl.arm.q - target)) < 1e-3
    _send(ctl, 0)
    ctl.step()
    assert ctl.out_int[0] == 1


def test_control_script_servoj_streams_and_servo_stop_rests():
    ctl = _controller()
    q0 = ctl.arm.q.copy()
    for k in range(300):
        q = q0 + np.r_[0.1 * math.sin(k * 0.002 * math.pi), 0, 0, 0, 0, 0]
        _send(ctl, 11, list(q) + [0.5, 0.5, 0.002, 0.05, 600])
        ctl.step()
        assert ctl.out_int[0] == 1                          # real-time: always ready
    assert abs(ctl.arm.q[0] - q[0]) < 0.02
    _send(ctl, 16, [10.0])
    for _ in range(500):
        ctl.step()
        if ctl.out_int[0] == 2:
            break
    assert ctl.out_int[0] == 2 and ctl.arm.at_rest()


def test_wire_arm_is_the_mock_arm_cycle_for_cycle():
    """The emulated script drives the drivers' SimArm exactly as the in-process mock's commands do."""
    from drivers.mock_robot import SimArm
    ctl = _controller()
    twin = SimArm(UR5e(), None, ctl.arm.q.copy())
    twin.p.noise_q = twin.p.noise_force = twin.p.noise_torque = 0.0
    q0 = ctl.arm.q.copy()
    for k in range(400):
        q = q0 + np.r_[0.2, -0.1, 0.15, 0, 0.1, -0.2] * math.sin(k * 0.002 * 2.0)
        _send(ctl, 11, list(q) + [0.5, 0.5, 0.002, 0.07, 500])
        ctl.step()
        twin.command_servo_j(q, 0.002, 0.07, 500)
        twin.step(0.002)
        assert np.array_equal(ctl.arm.q, twin.q)
    assert np.abs(ctl.arm.q - q0).max() > 0.05                  # it did move


def test_control_script_ik_result_and_stop_script():
    ctl = _controller()
    kin = UR5e()
    q_goal = ctl.arm.q + 0.05
    pose = kin.fk_pose(q_goal)
    _send(ctl, 30, list(pose) + list(q_goal) + [1e-10, 1e-10])
    _steps(ctl, 2)
    assert ctl.out_int[0] == 2
    assert same_pose(kin.fk_pose(np.array(ctl.out_double[:6])), pose, 1e-5)
    _send(ctl, 0)
    _steps(ctl, 1)
    _send(ctl, 255)
    _steps(ctl, 3)
    assert ctl.arm.runtime_state == RuntimeState.STOPPED and ctl.program is None


def test_control_script_unreachable_ik_halts_the_program():
    ctl = _controller()
    _send(ctl, 46, [3.0, 0.0, 0.3, 0.0, 3.14, 0.0])        # 3 m away: out of reach
    _steps(ctl, 3)
    assert ctl.arm.runtime_state == RuntimeState.STOPPED
    assert ctl.out_int[0] != 2                               # never signals done
    assert any("no solution" in e.text for e in ctl.events)


def test_dashboard_replies_use_polyscope_wording():
    import re
    ctl = Controller(SimConfig(unlock_delay_s=0.05))
    assert re.search(r"\d+.\d+.\d+.\d+", handle_line(ctl, "PolyscopeVersion")[0])
    assert handle_line(ctl, "get serial number")[0].isdigit()
    assert handle_line(ctl, "is in remote control")[0] == "true"
    assert handle_line(ctl, "robotmode")[0] == "Robotmode: RUNNING"
    assert handle_line(ctl, "programState")[0].startswith("STOPPED")
    assert handle_line(ctl, "stop")[0] == "Stopped"
    assert handle_line(ctl, "play")[0] == "Failed to execute: play"
    assert handle_line(ctl, "load /programs/a.urp")[0] == "Loading program: /programs/a.urp"
    assert handle_line(ctl, "play")[0] == "Starting program"
    for _ in range(int(SimConfig().script_start_delay_s / 0.002) + 20):
        time.sleep(0.002)
        ctl.step()
    assert handle_line(ctl, "programState")[0] == "PLAYING a" and ctl.arm.playing
    assert handle_line(ctl, "stop")[0] == "Stopped" and not ctl.arm.playing
    ctl.protective_stop("test")
    assert handle_line(ctl, "safetystatus")[0] == "Safetystatus: PROTECTIVE_STOP"
    assert handle_line(ctl, "unlock protective stop")[0].startswith("Cannot unlock")
    time.sleep(0.06)
    assert handle_line(ctl, "unlock protective stop")[0] == "Protective stop releasing"
    assert handle_line(ctl, "safetymode")[0] == "Safetymode: NORMAL"
    assert handle_line(ctl, "bogus")[0] == "could not understand: 'bogus'"
    assert handle_line(ctl, "quit") == ("Disconnected", True)


def test_estop_needs_release_power_and_brakes():
    ctl = Controller(SimConfig())
    ctl.emergency_stop("button")
    assert ctl.arm.safety_mode == SafetyMode.ROBOT_EMERGENCY_STOP and ctl.arm.robot_mode == RobotMode.POWER_OFF
    ctl.release_emergency_stop()
    assert ctl.arm.safety_mode == SafetyMode.NORMAL and not ctl.arm.safe_to_run()
    handle_line(ctl, "power on")
    assert ctl.arm.robot_mode == RobotMode.IDLE
    handle_line(ctl, "brake release")
    assert ctl.arm.robot_mode == RobotMode.RUNNING and ctl.arm.safe_to_run()


# ---------------------------------------------------------------------------------------------
# The real ur_rtde client against a simulator in its own process
# ---------------------------------------------------------------------------------------------

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")
dashboard_client = pytest.importorskip("dashboard_client")

from drivers.ursim.process import start_simulator

from _wire_util import SIM_KW, wait_until


class Client:
    """Both ur_rtde interfaces (receive first, as the driver does) and a dashboard client."""

    def __init__(self, host):
        self.r = rtde_receive.RTDEReceiveInterface(host)
        self.c = rtde_control.RTDEControlInterface(host)
        self.d = dashboard_client.DashboardClient(host)
        self.d.connect()

    def close(self):
        for f in (lambda: self.c.stopScript(), self.c.disconnect, self.r.disconnect, self.d.disconnect):
            try:
                f()
            except RuntimeError:
                pass


@pytest.fixture(scope="module")
def sim():
    h = start_simulator(None, **SIM_KW)
    yield h
    h.stop()


@pytest.fixture(scope="module")
def client(sim):
    cl = Client(sim.host)
    yield cl
    cl.close()


@pytest.fixture
def fresh():
    """A simulator and client of its own, for tests that break things."""
    h = start_simulator(None, **SIM_KW)
    cl = Client(h.host)
    yield h, cl
    cl.close()
    h.stop()


@pytest.mark.timeout(60)
def test_connect_state_and_500hz_stream(sim, client):
    r, c, d = client.r, client.c, client.d
    assert sim.host.startswith("127.") and sim.host != "127.0.0.1"    # so the remote-control check ran
    assert c.isConnected() and r.isConnected() and c.isProgramRunning()
    assert np.allclose(r.getActualQ(), UR5e.HOME_Q, atol=1e-3)
    assert same_pose(r.getActualTCPPose(), UR5e().fk_pose(r.getActualQ()))
    assert r.getSafetyMode() == 1 and r.getRobotMode() == 7 and r.getRuntimeState() == 2
    assert "5.15.0" in d.polyscopeVersion() and d.getSerialNumber().isdigit()
    t0 = r.getTimestamp()
    time.sleep(0.5)
    t1 = r.getTimestamp()
    assert 0.4 < t1 - t0 < 0.6                                    # controller time runs with wall time
    assert abs(round(t1 / 0.002) * 0.002 - t1) < 1e-9             # in 2 ms cycles


@pytest.mark.timeout(60)
def test_servoj_trajectory_at_500hz_is_followed(sim, client):
    r, c = client.r, client.c
    q0 = np.array(r.getActualQ())
    dt, n = 0.002, 750
    amp = np.r_[0.15, -0.08, 0.1, 0.0, 0.0, 0.2]
    errs, t_start = [], time.perf_counter()
    for k in range(n):
        q = q0 + amp * math.sin(math.pi * k * dt)                 # 1.5 s: out and most of the way back
        assert c.servoJ(q.tolist(), 0.5, 0.5, dt, 0.05, 800)
        if k % 25 == 0:
            errs.append(np.abs(np.array(r.getActualQ()) - q).max())
        deadline = t_start + (k + 1) * dt
        while time.perf_counter() < deadline:
            time.sleep(0.0002)
    peak = q0 + amp * math.sin(math.pi * 0.5)
    assert max(errs[5:]) < 0.08                                    # tracks with lag, never runs away
    c.servoStop(10.0)
    assert wait_until(lambda: np.abs(r.getActualQd()).max() < 1e-6, 2.0)
    q_end = np.array(r.getActualQ())
    assert np.abs(q_end - q0).max() < np.abs(peak - q0).max()      # it came back toward the start
    assert np.abs(q_end - (q0 + amp * math.sin(math.pi * n * dt))).max() < 0.03


@pytest.mark.timeout(60)
def test_movej_movel_and_stopl(sim, client):
    r, c = client.r, client.c
    kin = UR5e()
    q_goal = np.asarray(UR5e.HOME_Q) + np.r_[0.1, -0.05, 0.05, 0.0, 0.05, -0.1]
    assert c.moveJ(q_goal.tolist(), 1.0, 1.5)
    assert np.abs(np.array(r.getActualQ()) - q_goal).max() < 2e-3
    p0 = np.array(r.getActualTCPPose())
    p1 = p0 + np.r_[0.06, -0.04, 0.05, 0, 0, 0]
    samples, stop = [], threading.Event()

    def sample():
        while not stop.is_set():
            samples.append(np.array(r.getActualTCPPose()[:3]))
            time.sleep(0.005)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    assert c.moveL(p1.tolist(), 0.15, 1.0)
    stop.set()
    th.join(1.0)
    assert np.abs(np.array(r.getActualTCPPose())[:3] - p1[:3]).max() < 1e-3
    d = p1[:3] - p0[:3]
    dev = [np.linalg.norm(np.cross(s - p0[:3], d)) / np.linalg.norm(d) for s in samples]
    assert len(samples) > 20 and max(dev) < 2e-3                   # a straight line, not a joint arc
    assert same_pose(kin.fk_pose(r.getActualQ()), r.getActualTCPPose())
    # stopL while moving: the async moveL is cut short and the arm comes to rest.
    assert c.moveL(p0.tolist(), 0.25, 1.0, True)
    time.sleep(0.15)
    c.stopL(2.0, False)
    assert wait_until(lambda: np.abs(r.getActualQd()).max() < 1e-6, 2.0)
    assert np.linalg.norm(np.array(r.getActualTCPPose())[:3] - p0[:3]) > 0.01


@pytest.mark.timeout(60)
def test_inverse_kinematics_and_safety_limit_queries(sim, client):
    r, c = client.r, client.c
    kin = UR5e()
    q_near = np.array(r.getActualQ())
    target = kin.fk_pose(q_near + np.r_[0.1, 0.05, -0.05, 0.1, -0.1, 0.2])
    q = c.getInverseKinematics(target.tolist(), q_near.tolist())
    assert len(q) == 6 and same_pose(kin.fk_pose(q), target, 1e-4)
    q_def = c.getInverseKinematics(target.tolist())
    assert same_pose(kin.fk_pose(q_def), target, 1e-4)
    assert c.isJointsWithinSafetyLimits(q_near.tolist())
    assert not c.isJointsWithinSafetyLimits([7.0, 0, 0, 0, 0, 0])
    assert c.isPoseWithinSafetyLimits(target.tolist())
    assert not c.isPoseWithinSafetyLimits([2.5, 0.0, 0.3, 0.0, 3.14, 0.0])
    # An unreachable IK target is a runtime error on the controller: the script stops.
    assert c.getInverseKinematics([2.5, 0.0, 0.3, 0.0, 3.14, 0.0]) == []
    assert wait_until(lambda: not c.isProgramRunning(), 1.0)
    assert c.reuploadScript() and wait_until(c.isProgramRunning, 3.0)


@pytest.mark.timeout(60)
def test_protective_stop_is_detected_then_cleared(fresh):
    h, cl = fresh
    r, c = cl.r, cl.c
    q0 = np.array(r.getActualQ())
    assert c.moveJ((q0 + 0.3).tolist(), 0.5, 1.0, True)          # moving when the stop hits
    time.sleep(0.2)
    h.inject("protective_stop")
    assert wait_until(r.isProtectiveStopped, 1.0)
    assert r.getSafetyMode() == 3 and wait_until(lambda: not c.isProgramRunning(), 1.0)
    assert wait_until(lambda: np.abs(r.getActualQd()).max() < 1e-6, 1.0)
    assert not c.servoJ(q0.tolist(), 0.5, 0.5, 0.002, 0.1, 300)   # refused while stopped
    assert "PROTECTIVE_STOP" in cl.d.safetystatus()
    time.sleep(0.25)
    cl.d.unlockProtectiveStop()
    assert wait_until(lambda: not r.isProtectiveStopped(), 1.0)
    assert c.reuploadScript() and wait_until(c.isProgramRunning, 3.0)
    assert c.moveJ(q0.tolist())
    # The client can stop the arm itself too; the script halts before signalling "done".
    assert c.triggerProtectiveStop() is False
    assert wait_until(r.isProtectiveStopped, 1.0)


@pytest.mark.timeout(60)
def test_emergency_stop_is_detected_then_recovered(fresh):
    h, cl = fresh
    r, c = cl.r, cl.c
    h.inject("emergency_stop")
    assert wait_until(r.isEmergencyStopped, 1.0)
    assert r.getSafetyMode() == 7 and r.getRobotMode() == 3
    assert wait_until(lambda: not c.isProgramRunning(), 1.0)
    h.inject("estop_release")
    assert wait_until(lambda: not r.isEmergencyStopped(), 1.0)
    assert not c.reuploadScript() or not wait_until(c.isProgramRunning, 0.5)  # unpowered: no program
    cl.d.powerOn()
    cl.d.brakeRelease()
    assert wait_until(lambda: r.getRobotMode() == 7, 1.0)
    assert c.reuploadScript() and wait_until(c.isProgramRunning, 3.0)


@pytest.mark.timeout(60)
def test_program_stopped_by_the_operator(fresh):
    h, cl = fresh
    r, c = cl.r, cl.c
    h.inject("program_stop")
    assert wait_until(lambda: not c.isProgramRunning(), 1.0)
    assert wait_until(lambda: r.getRuntimeState() == 1, 1.0)     # the two interfaces update independently
    assert r.getSafetyMode() == 1 and c.isConnected()
    assert not c.servoJ(r.getActualQ(), 0.5, 0.5, 0.002, 0.1, 300)
    assert c.reuploadScript() and wait_until(c.isProgramRunning, 3.0)


@pytest.mark.timeout(60)
def test_dropped_connection_is_detected_and_reconnect_works(fresh):
    h, cl = fresh
    r, c = cl.r, cl.c
    h.inject("drop_connection", refuse_s=1.0)
    assert wait_until(lambda: not r.isConnected(), 3.0)
    assert wait_until(lambda: not c.isConnected(), 3.0)
    time.sleep(1.1)                                               # cable back in
    assert r.reconnect() and r.isConnected()
    assert c.reconnect() and c.isConnected() and wait_until(c.isProgramRunning, 3.0)
    q0 = np.array(r.getActualQ())
    assert c.moveJ((q0 + 0.05).tolist())
    assert np.abs(np.array(r.getActualQ()) - (q0 + 0.05)).max() < 2e-3


@pytest.mark.timeout(60)
def test_frozen_stream_times_out_the_receiver():
    # Receive interface only: a control interface would auto-reconnect in its own thread,
    # and tearing it down mid-reconnect crashes ur_rtde 1.6.5.
    h = start_simulator(None, **SIM_KW)
    r = rtde_receive.RTDEReceiveInterface(h.host)
    try:
        h.inject("freeze", seconds=3.2)
        t_freeze = time.monotonic()
        time.sleep(0.05)                                          # packages already in flight land
        ts = r.getTimestamp()
        time.sleep(0.3)
        assert r.getTimestamp() == ts                             # no new state while frozen
        assert wait_until(lambda: not r.isConnected(), 4.0)
        assert time.monotonic() - t_freeze > 2.0                  # ur_rtde's 2.5 s receive timeout
        time.sleep(max(0.0, 3.4 - (time.monotonic() - t_freeze)))
        assert r.reconnect() and r.getTimestamp() > ts
    finally:
        r.disconnect()
        h.stop()


@pytest.mark.timeout(60)
def test_delayed_packages_delay_the_state(fresh):
    h, cl = fresh
    r, c = cl.r, cl.c

    def round_trip(dq):
        q = np.array(r.getActualQ()) + dq
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 2.0:
            c.servoJ(q.tolist(), 0.5, 0.5, 0.002, 0.03, 2000)
            if np.abs(np.array(r.getActualQ()) - q).max() < 0.5 * np.abs(dq).max():
                return time.perf_counter() - t0
            time.sleep(0.001)
        return None

    base = round_trip(np.r_[0.01, 0, 0, 0, 0, 0])
    h.inject("delay", seconds=0.1, duration=3.0)
    slow = round_trip(np.r_[-0.01, 0, 0, 0, 0, 0])
    c.servoStop(10.0)
    assert base is not None and slow is not None
    assert slow > base + 0.15                                      # 100 ms each way


@pytest.mark.timeout(60)
def test_watchdog_stops_the_program_when_not_kicked(fresh):
    h, cl = fresh
    c = cl.c
    assert c.setWatchdog(5.0)                                       # kicks needed every 200 ms
    for _ in range(15):
        c.kickWatchdog()
        time.sleep(0.02)
    assert c.isProgramRunning()
    assert wait_until(lambda: not c.isProgramRunning(), 2.0)
    assert any("watchdog" in e for e in h.status()["events"])


@pytest.mark.timeout(60)
def test_second_control_interface_is_refused_and_remote_control_is_checked(sim, client):
    with pytest.raises(RuntimeError, match="already in use"):
        rtde_control.RTDEControlInterface(sim.host)
    h = start_simulator(None, remote_control=False, **SIM_KW)
    try:
        with pytest.raises(RuntimeError, match="remote control"):
            rtde_control.RTDEControlInterface(h.host)
    finally:
        h.stop()


def test_cli_rejects_a_non_loopback_host(capsys):
    from cell.cli import main
    assert main(["ursim", "--host", "10.0.0.5"]) == 2
    err = capsys.readouterr().err
    assert "loopback" in err and err.count("\n") == 1
    assert main(["ursim", "--duration", "-1"]) == 2


@pytest.mark.timeout(60)
def test_cli_runs_a_simulator_the_client_connects_to():
    import subprocess
    import sys

    from drivers.ursim.process import ROOT, candidate_hosts
    host = candidate_hosts()[-1]
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "ursim", "--host", host, "--duration", "3"],
                            cwd=str(ROOT), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("ursim:") and host in line, proc.stderr.read()
        r = rtde_receive.RTDEReceiveInterface(host)
        t0 = r.getTimestamp()
        time.sleep(0.2)
        assert r.getTimestamp() > t0
        r.disconnect()
        assert proc.wait(timeout=10) == 0
        assert "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.timeout(60)
def test_handle_api_errors_and_address_collisions(sim):
    from drivers.ursim.process import SimulatorError
    st = sim.status()
    assert st["host"] == sim.host and "rtde_clients" in st and len(st["q"]) == 6
    with pytest.raises(SimulatorError, match="unknown fault"):
        sim.inject("meteor_strike")
    with pytest.raises(SimulatorError, match="could not bind"):
        start_simulator(sim.host, ready_timeout=20.0)               # the address is taken
    with pytest.raises(SimulatorError, match="loopback"):
        start_simulator("192.168.1.10", ready_timeout=20.0)
    with pytest.raises(TypeError):
        start_simulator(None, warp_drive=True)


class RawRTDE:
    """A bare RTDE v2 client (plain sockets) that checks the replies ur_rtde does not look at."""

    def __init__(self, host):
        import socket
        self.s = socket.create_connection((host, 30004), timeout=2.0)
        self.buf = b""

    def send(self, mtype, payload=b""):
        self.s.sendall(struct.pack(">HB", 3 + len(payload), ord(mtype)) + payload)

    def recv(self):
        while True:
            if len(self.buf) >= 3:
                size, t = struct.unpack(">HB", self.buf[:3])
                if len(self.buf) >= size:
                    msg, self.buf = self.buf[3:size], self.buf[size:]
                    return chr(t), msg
            self.buf += self.s.recv(65536)

    def request(self, mtype, payload=b""):
        self.send(mtype, payload)
        return self.recv()

    def close(self):
        self.s.close()


@pytest.mark.timeout(60)
def test_raw_protocol_replies_types_rates_in_use_and_pause():
    from drivers.ursim.process import candidate_hosts
    from drivers.ursim.simulator import Simulator
    sim = None
    for host in candidate_hosts()[100:110]:
        try:
            sim = Simulator(SimConfig(host=host, noisy=False)).start()   # pure Python client: in-process is fine
            break
        except OSError:
            continue
    assert sim is not None
    a, b = RawRTDE(sim.cfg.host), RawRTDE(sim.cfg.host)
    try:
        assert a.request("V", struct.pack(">H", 2)) == ("V", b"\x01")
        t, msg = a.request("v")
        assert t == "v" and struct.unpack(">IIII", msg) == (5, 15, 0, 116000)
        t, msg = a.request("O", struct.pack(">d", 100.0) + b"timestamp,bogus")
        assert t == "O" and msg == b"\x00DOUBLE,NOT_FOUND"
        t, msg = a.request("O", struct.pack(">d", 100.0) + b"timestamp,actual_q,safety_status_bits")
        assert t == "O" and msg == b"\x01DOUBLE,VECTOR6D,UINT32"
        assert a.request("I", b"input_int_register_5,input_double_register_5") == ("I", b"\x01INT32,DOUBLE")
        assert b.request("I", b"input_int_register_5") == ("I", b"\x00IN_USE")
        assert a.request("S") == ("S", b"\x01")
        stamps = []
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            t, msg = a.recv()
            assert t == "U" and msg[0] == 1 and len(msg) == 1 + 8 + 48 + 4
            stamps.append(struct.unpack(">d", msg[1:9])[0])
        steps = np.diff(stamps)
        assert 35 <= len(stamps) <= 65                              # 100 Hz, not the 500 Hz cycle
        assert np.allclose(np.median(steps), 0.01, atol=1e-9)
        a.send("U", bytes([1]) + struct.pack(">id", 7, 2.5))
        assert wait_until(lambda: sim.ctl.inputs.ints[5] == 7 and sim.ctl.inputs.doubles[5] == 2.5, 1.0)
        a.send("U", bytes([9]) + struct.pack(">i", 1))              # no such input recipe
        while True:
            t, msg = a.recv()
            if t == "M":
                assert b"unknown input recipe 9" in msg
                break
        a.send("P")
        while (m := a.recv())[0] == "U":
            pass
        assert m == ("P", b"\x01")
        a.s.settimeout(0.2)
        import socket
        with pytest.raises(socket.timeout):
            a.recv()                                                # paused: no more packages
        a.close()
        assert wait_until(lambda: b.request("I", b"input_int_register_5")[1] == b"\x01INT32", 1.0)
    finally:
        a.close()
        b.close()
        sim.stop()
