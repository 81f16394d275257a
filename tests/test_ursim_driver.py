"""The project's real robot driver (``URRTDERobot`` over ur_rtde 1.6.5) end to end against the
loopback controller simulator: connect, a ruckig trajectory streamed by the 500 Hz
``ControlLoop``, and each wire fault detected with its reason, the arm at rest."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")
pytest.importorskip("rtde_receive")
dashboard_client = pytest.importorskip("dashboard_client")

from drivers.clock import WallClock
from drivers.control_loop import ControlLoop
from planning.motion import JointStreamer
from planning.ur5e import UR5e

from _wire_util import wait_until


def start_loop(robot, target):
    loop = ControlLoop(robot, JointStreamer(dt=0.002, v_max=np.full(6, 0.8), a_max=np.full(6, 2.0)), WallClock())
    loop.sync_from_robot()
    loop.set_target(np.asarray(target, dtype=float))
    stop = threading.Event()
    th = loop.start_thread(stop, priority=None)
    return loop, stop, th


@pytest.mark.timeout(60)
def test_driver_streams_a_ruckig_trajectory_through_the_wire(rig):
    _sim, robot = rig
    st = robot.state()
    assert st.can_move and st.reason == "" and np.allclose(st.q, UR5e.HOME_Q, atol=1e-3)
    target = st.q + np.r_[0.25, -0.15, 0.2, 0.1, -0.1, 0.3]
    loop, stop, th = start_loop(robot, target)
    assert wait_until(lambda: loop.done or bool(loop.fault), 10.0)
    time.sleep(0.3)                                   # the servo lag settles
    stop.set()
    th.join(3.0)
    assert loop.fault == ""
    s = loop.stats.summary()
    assert s.cycles > 500
    end = robot.state()
    assert np.abs(end.q - target).max() < 3e-3
    assert np.allclose(end.tcp_pose[:3], UR5e().fk_pose(target)[:3], atol=3e-3)
    robot.move_j(st.q, 1.0, 1.5)                      # blocking joint move back
    assert np.abs(robot.state().q - st.q).max() < 2e-3


@pytest.mark.timeout(60)
@pytest.mark.parametrize("fault,reason", [("protective_stop", "protective stop"),
                                          ("emergency_stop", "emergency stop"),
                                          ("safeguard_stop", "SAFEGUARD_STOP"),
                                          ("program_stop", "control script not running")])
def test_arm_faults_stop_the_loop_with_the_reason(rig, fault, reason):
    sim, robot = rig
    target = robot.state().q + np.r_[0.6, 0, 0, 0, 0, 0]
    loop, stop, th = start_loop(robot, target)
    time.sleep(0.3)
    sim.inject(fault)
    assert wait_until(lambda: bool(loop.fault), 2.0)
    assert wait_until(lambda: np.abs(robot.state().dq).max() < 1e-6, 2.0)   # at rest
    stop.set()
    th.join(3.0)
    st = robot.state()
    assert not st.can_move and reason in st.reason
    # The control interface may see the stopped script a cycle before the receive interface
    # sees the safety mode, so the loop's first words can be the refused servoJ.
    assert reason in loop.fault or "refused" in loop.fault


@pytest.mark.timeout(60)
def test_protective_stop_recovery_resumes_streaming(rig):
    sim, robot = rig
    q0 = robot.state().q
    sim.inject("protective_stop")
    assert wait_until(lambda: robot.state().protective_stopped, 1.0)
    d = dashboard_client.DashboardClient(sim.host)
    d.connect()
    time.sleep(0.25)
    d.unlockProtectiveStop()
    d.disconnect()
    robot.reupload_script()
    assert wait_until(lambda: robot.state().can_move, 3.0)
    target = q0 + np.r_[0.1, 0, 0, 0, 0, 0]
    loop, stop, th = start_loop(robot, target)
    assert wait_until(lambda: loop.done or bool(loop.fault), 8.0)
    stop.set()
    th.join(3.0)
    assert loop.fault == ""


ISOLATED = "DLO_TEST_ISOLATED"


@pytest.mark.timeout(150)
def test_link_loss_in_its_own_interpreter():
    """The link-loss test below, in a fresh interpreter. ur_rtde 1.6.5 can take its process down
    when the connection drops under it (seen here: SIGSEGV inside servoJ while the link went,
    SIGABRT inside RTDEControlInterface.reconnect); the cell runs the driver in the ControlProcess
    child for that reason (a dead child is a link fault, tests/test_wire_faults.py), and this test
    does the same so that such a crash cannot kill the test run. A crash of ur_rtde is retried
    once and reported; a failed assertion is a failure."""
    node = f"{__file__}::test_link_loss_is_reported_and_reconnect_restores_the_driver"
    env = {**os.environ, ISOLATED: "1"}
    env.pop("DLO_TEST_TRACE", None)
    for attempt in (1, 2):
        r = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", node],
                           env=env, capture_output=True, text=True, timeout=120)
        if r.returncode >= 0:
            break
        print(f"attempt {attempt}: the interpreter died by {signal.Signals(-r.returncode).name} "
              f"(ur_rtde under a dropped link)", file=sys.stderr)
    assert r.returncode == 0 and "1 passed" in r.stdout, (r.stdout + r.stderr)[-4000:]


@pytest.mark.skipif(os.environ.get(ISOLATED) != "1", reason="runs in its own interpreter "
                    "(test_link_loss_in_its_own_interpreter)")
@pytest.mark.timeout(60)
def test_link_loss_is_reported_and_reconnect_restores_the_driver(rig):
    sim, robot = rig
    loop, stop, th = start_loop(robot, robot.state().q + np.r_[0.5, 0, 0, 0, 0, 0])
    time.sleep(0.2)
    sim.inject("drop_connection", refuse_s=1.0)
    assert wait_until(lambda: bool(loop.fault), 3.0)
    assert "link lost" in loop.fault or "ConnectionError" in loop.fault
    stop.set()
    th.join(3.0)
    assert not robot.connected
    with pytest.raises(ConnectionError):
        robot.state()
    time.sleep(1.1)
    assert robot.reconnect()
    st = robot.state()
    assert st.can_move
    robot.move_j(st.q + 0.05)
    assert np.abs(robot.state().q - (st.q + 0.05)).max() < 2e-3


@pytest.mark.timeout(60)
def test_frozen_state_stream_stops_the_loop(rig):
    sim, robot = rig
    loop, stop, th = start_loop(robot, robot.state().q + np.r_[0.5, 0, 0, 0, 0, 0])
    time.sleep(0.2)
    sim.inject("freeze", seconds=1.0)
    assert wait_until(lambda: bool(loop.fault), 1.0)
    assert "frozen" in loop.fault
    stop.set()
    th.join(3.0)
    # 1 s is inside ur_rtde's 2.5 s receive timeout: the stream resumes on the same connection.
    assert wait_until(lambda: robot.connected and robot.state().t > loop.last_state.t, 2.0)
    assert wait_until(lambda: np.abs(robot.state().dq).max() < 1e-6, 2.0)


@pytest.mark.timeout(60)
def test_delayed_packages_show_as_state_age(rig):
    sim, robot = rig
    clock = robot.clock
    age0 = clock.now() - robot.state().t
    sim.inject("delay", seconds=0.2, duration=1.5)
    time.sleep(0.5)
    age = clock.now() - robot.state().t
    assert age > age0 + 0.15                      # what a freshness monitor trips on
    time.sleep(1.3)
    assert clock.now() - robot.state().t < age0 + 0.05
