"""Fixtures shared by several test files (pytest finds them here without imports)."""
from __future__ import annotations

import os

import pytest

from _wire_util import SIM_KW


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


def pytest_runtest_logstart(nodeid, location):
    """Name the test in progress in $DLO_TEST_TRACE: a hard crash (abort, segfault) of the
    interpreter prints no pytest summary, and .ci/run then says which test it was."""
    path = os.environ.get("DLO_TEST_TRACE")
    if path:
        with open(path, "w") as f:
            f.write(nodeid + "\n")
