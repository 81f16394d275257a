"""Why the control loop gets its own process: the 500 Hz loop against the mock robot while the
owner's process is busy with pure-Python work (a thread that holds the GIL, as planning and
recording do), once with the loop as a thread of the owner and once as ``ControlProcess``.

Prints the loop's period-error figures (p50/p99/p99.9/max, cycles over 2x period, missed
deadlines) for each. Figures, no asserts. Real-time priority is not requested unless --rt.

    .venv/bin/python bench/control_process.py --seconds 10
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.clock import WallClock
from drivers.control_loop import ControlLoop
from drivers.control_process import ControlProcess, WaypointStreamer
from drivers.mock_robot import ArmParams, MockRobot
from planning.motion import JointStreamer
from planning.ur5e import UR5e


def gil_hog(stop: threading.Event) -> None:
    """Pure-Python work in the owner (holds the GIL between switch intervals)."""
    x = 0
    while not stop.is_set():
        for i in range(10000):
            x = (x * 31 + i) % 1000003


def waypoints(n: int = 40) -> np.ndarray:
    q0 = UR5e.HOME_Q
    return np.array([q0 + np.r_[0, 0, 0, 0, 0, 0.3 * (-1) ** k] for k in range(n)])


def run_thread(seconds: float, priority) -> str:
    clock = WallClock()
    robot = MockRobot(clock, params=ArmParams(noise_q=0.0))
    robot.connect()
    loop = ControlLoop(robot, WaypointStreamer(JointStreamer(dt=0.002, v_max=np.full(6, 0.5),
                                                             a_max=np.full(6, 2.0))), clock)
    loop.sync_from_robot()
    loop.set_target(waypoints())
    stop = threading.Event()
    th = loop.start_thread(stop, priority=priority)
    time.sleep(seconds)
    stop.set()
    th.join(5.0)
    return loop.stats.summary().line() + (f"  fault: {loop.fault}" if loop.fault else "")


def run_process(seconds: float, priority) -> str:
    with ControlProcess({"type": "mock", "noise": 0.0}, {}, v_max=np.full(6, 0.5), a_max=np.full(6, 2.0),
                        priority=priority, lock_memory=priority is not None) as cp:
        cp.set_targets(waypoints())
        time.sleep(seconds)
        s = cp.stats()
        fault = cp.fault()
    return s.line() + (f"  fault: {fault}" if fault else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rt", action="store_true", help="ask for SCHED_FIFO 80 in the loop")
    a = ap.parse_args(argv)
    prio = 80 if a.rt else None
    for name, fn in (("thread of a busy owner ", run_thread), ("ControlProcess, busy owner", run_process)):
        stop = threading.Event()
        hog = threading.Thread(target=gil_hog, args=(stop,), daemon=True)
        hog.start()
        try:
            line = fn(a.seconds, prio)
        finally:
            stop.set()
            hog.join()
        print(f"{name:28s} {line}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
