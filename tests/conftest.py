"""Fixtures shared by several test files (pytest finds them here without imports)."""
from __future__ import annotations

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


