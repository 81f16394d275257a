"""Fixtures shared by several test files (pytest finds them here without imports)."""
from __future__ import annotations

import pytest
from _wire_util import SIM_KW

# Test files bound to the wall clock (real-time loops, the loopback controller and the real
# ur_rtde driver, watchdogs, camera and session threads, timing comparisons): under
# `run_suite.py --workers N` they run after the parallel phase, with the CPU to themselves, as
# on a quiet lab PC. The rest of the suite runs in lock-step simulated time or has no clock.
SERIAL_FILES = frozenset({
    "test_camera.py", "test_clock.py", "test_control_loop.py", "test_control_process.py",
    "test_driver_contracts.py", "test_faults.py", "test_gripper.py", "test_limits_table.py",
    "test_run_faults.py", "test_run_wire.py", "test_segment.py", "test_session.py",
    "test_ur_rtde_robot_wire.py", "test_ursim.py", "test_ursim_driver.py", "test_vision_proc.py",
    "test_watchdog.py", "test_wire_faults.py",
})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in SERIAL_FILES:
            item.add_marker(pytest.mark.serial)


@pytest.fixture
def rig():
    """A simulator in its own process and the project's URRTDERobot connected to it."""
    from drivers.ur_rtde_robot import URRTDERobot
    from drivers.ursim.process import start_simulator

    sim = start_simulator(None, **SIM_KW)
    robot = URRTDERobot(sim.host)
    robot.connect()
    yield sim, robot
    robot.disconnect()
    sim.stop()


