"""URRTDERobot over the real ur_rtde client against the loopback controller simulator: the
protective-stop trigger that ur_rtde reports as refused, the stop reason when servoJ is refused a
cycle before the state shows the stop, a disconnect that waits for a frozen link to settle, and a
stall past ur_rtde's 2.5 s receive timeout contained in the control process."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")
pytest.importorskip("rtde_receive")

from drivers.clock import WallClock
from drivers.control_loop import ControlLoop
from drivers.robot import RobotError
from drivers.ursim.process import start_simulator
from planning.motion import JointStreamer

from _wire_util import SIM_KW, wait_until


def start_loop(robot, target, refusal_grace=0.03):
    # 30 ms rather than the loop's 10 ms default: on the shared 2-core CI machine the client's
    # receive thread can lag a few cycles behind the refusal.
    loop = ControlLoop(robot, JointStreamer(dt=0.002, v_max=np.full(6, 0.8), a_max=np.full(6, 2.0)), WallClock(),
                       refusal_grace=refusal_grace)
    loop.sync_from_robot()
    loop.set_target(np.asarray(target, dtype=float))
    stop = threading.Event()
    th = loop.start_thread(stop, priority=None)
    return loop, stop, th


@pytest.mark.timeout(40)
def test_trigger_protective_stop_succeeds_although_ur_rtde_says_false(rig):
    _sim, robot = rig
    robot.trigger_protective_stop()                   # no "refused": the receive side shows the stop
    st = robot.state()
    assert st.protective_stopped and "protective stop" in st.reason and not st.can_move


@pytest.mark.timeout(40)
def test_trigger_protective_stop_without_a_stop_is_refused(rig):
    sim, robot = rig
    sim.inject("program_stop")                        # no control script: the trigger cannot work
    assert wait_until(lambda: not robot.state().can_move, 2.0)
    robot.pstop_confirm_s = 0.1
    t0 = time.monotonic()
    with pytest.raises(RobotError, match="no protective stop seen"):
        robot.trigger_protective_stop()
    assert time.monotonic() - t0 < 1.0
    assert not robot.state().protective_stopped


@pytest.mark.timeout(60)
@pytest.mark.parametrize("fault,reason", [("protective_stop", "protective stop"),
                                          ("emergency_stop", "emergency stop"),
                                          ("program_stop", "control script not running")])
def test_a_stop_while_streaming_is_reported_by_its_reason_not_as_a_refused_servo(rig, fault, reason):
    sim, robot = rig
    # The race is per stop: try it a few times (an e-stop would need a power cycle to repeat).
    for _ in range(1 if fault == "emergency_stop" else 3):
        loop, stop, th = start_loop(robot, robot.state().q + np.r_[0.4, 0, 0, 0, 0, 0])
        time.sleep(0.2)
        sim.inject(fault)
        assert wait_until(lambda lp=loop: bool(lp.fault), 2.0)
        stop.set()
        th.join(3.0)
        assert reason in loop.fault and "refused" not in loop.fault, loop.fault
        assert wait_until(lambda: np.abs(robot.state().dq).max() < 1e-6, 2.0)
        if fault == "emergency_stop":
            break
        if fault == "protective_stop":
            import dashboard_client
            time.sleep(0.25)
            d = dashboard_client.DashboardClient(sim.host)
            d.connect()
            d.unlockProtectiveStop()
            d.disconnect()
        robot.reupload_script()
        assert wait_until(lambda: robot.state().can_move, 3.0)


@pytest.mark.timeout(40)
def test_disconnect_is_idempotent_and_safe_from_two_threads(rig):
    _sim, robot = rig
    errors = []

    def close():
        try:
            robot.disconnect()
        except Exception as e:  # noqa: BLE001 -- the test reports it
            errors.append(e)
    ths = [threading.Thread(target=close) for _ in range(2)]
    for t in ths:
        t.start()
    for t in ths:
        t.join(10.0)
    assert not errors and not any(t.is_alive() for t in ths)
    robot.disconnect()                                # a third time: nothing to do
    assert not robot.connected
    with pytest.raises(ConnectionError, match="not connected"):
        robot.state()


@pytest.mark.timeout(40)
def test_disconnect_after_a_frozen_stream_waits_for_the_link_to_settle(rig):
    sim, robot = rig
    loop, stop, th = start_loop(robot, robot.state().q + np.r_[0.3, 0, 0, 0, 0, 0])
    time.sleep(0.2)
    t_freeze = time.monotonic()
    sim.inject("freeze", seconds=1.0)                 # inside ur_rtde's 2.5 s receive timeout
    assert wait_until(lambda: "frozen" in loop.fault, 1.0)
    assert not robot.wait_link_settled(timeout=0.2)   # still frozen: not settled
    stop.set()
    th.join(5.0)                                      # (its servo_stop waits for the stream too)
    robot.disconnect()                                # closes only once the stream has resumed
    assert time.monotonic() - t_freeze > 0.9
    assert robot._c is None and not robot.connected
    robot.connect()                                   # the controller takes a new client
    assert robot.state().connected


@pytest.mark.timeout(60)
def test_a_stall_past_the_receive_timeout_is_contained_in_the_control_process():
    """ur_rtde 1.6.5's control interface reconnects from its own receive thread after a > 2.5 s
    stall and can crash the process doing it; in the control process that crash (or its
    recovery) stays in the child, and the owner is told why streaming stopped."""
    from drivers.control_process import ControlProcess
    sim = start_simulator(None, **SIM_KW)
    try:
        with ControlProcess({"type": "ur_rtde", "host": sim.host}, {}, v_max=np.full(6, 0.3),
                            a_max=np.full(6, 1.0), priority=None, lock_memory=False,
                            start_timeout=45.0) as cp:
            q0 = cp.state().q
            cp.set_targets(q0 + np.r_[0.2, 0, 0, 0, 0, 0])
            assert wait_until(lambda: abs(cp.state().dq[0]) > 0.05, 5.0), cp.fault()
            sim.inject("freeze", seconds=3.0)
            assert wait_until(lambda: "frozen" in cp.fault(), 2.0), cp.fault()
            time.sleep(4.0)                               # past the 2.5 s timeout and the reconnect
            f = cp.fault()
            assert "frozen" in f                          # the first reason is kept, dead or alive
            assert cp.alive or "control process died" in f
        assert sim.alive                                  # the owner and the controller carry on
        assert wait_until(lambda: np.abs(sim.status()["dq"]).max() < 1e-6, 3.0)   # the arm is at rest
    finally:
        sim.stop()


@pytest.mark.timeout(60)
def test_control_process_that_cannot_connect_says_why():
    from drivers.control_process import ControlProcess, ControlProcessError
    with pytest.raises(ControlProcessError, match="startup: ConnectionError"):
        ControlProcess({"type": "ur_rtde", "host": "127.0.0.254"}, {}, priority=None, lock_memory=False,
                       start_timeout=45.0).start()
