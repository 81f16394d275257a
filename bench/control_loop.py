"""The 500 Hz control loop on the wall clock against the mock robot: period error, alone and under load.

Runs ``drivers.control_loop.ControlLoop.run_realtime`` (gc frozen and off, sleep
then spin to each deadline) streaming a ruckig trajectory that bounces between
two joint targets to the mock UR5e, for ``--seconds`` per scenario:

    alone / with a ResNet-18 inference loop in another process (torchvision
    resnet18(weights=None), torch.set_num_threads(1), 224 px, as perception runs)
  x without / with real-time priority (SCHED_FIFO, when the OS permits it)

and prints p50/p99/p99.9/max of |period - 2 ms|, the cycles longer than 2x the
period, the deadlines skipped, and the tick's own duration. Figures, no asserts.

    .venv/bin/python bench/control_loop.py --seconds 20
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.clock import WallClock
from drivers.control_loop import ControlLoop
from drivers.mock_robot import ArmParams, MockRobot


class PingPong:
    """A streamer that bounces a JointStreamer between two targets, re-targeting inside step()."""

    def __init__(self, inner, a, b):
        self.inner, self.a, self.b = inner, a, b
        self.toward_b = True
        self.bounces = 0

    def reset(self, q, dq=None):
        self.inner.reset(q, dq)
        self.inner.set_target(self.b)

    def set_target(self, q, dq=None):
        self.inner.set_target(q, dq)

    def request_stop(self):
        self.inner.request_stop()

    def step(self):
        out = self.inner.step()
        if out[3]:
            self.toward_b = not self.toward_b
            self.inner.set_target(self.b if self.toward_b else self.a)
            self.bounces += 1
        return out[0], out[1], out[2], False


def resnet_worker(stop, ready, count):
    import torch
    import torchvision
    torch.set_num_threads(1)
    model = torchvision.models.resnet18(weights=None).eval()
    x = torch.randn(1, 3, 224, 224)
    with torch.inference_mode():
        model(x)
        ready.set()
        while not stop.is_set():
            model(x)
            with count.get_lock():
                count.value += 1


def fifo_permitted() -> tuple[bool, str]:
    if not hasattr(os, "sched_setscheduler"):
        return False, "os.sched_setscheduler not available"
    pid = os.fork()
    if pid == 0:   # try in a child so the parent's policy is untouched
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            os._exit(0)
        except OSError:
            os._exit(1)
    _, status = os.waitpid(pid, 0)
    ok = os.waitstatus_to_exitcode(status) == 0
    return ok, "" if ok else "not permitted (needs CAP_SYS_NICE or an rtprio limit)"


def run_scenario(seconds: float, period: float, priority: int | None, spin: float, cpu: int | None = None):
    from planning.motion import JointStreamer
    from planning.ur5e import UR5e

    clock = WallClock()
    robot = MockRobot(clock, params=ArmParams())
    robot.connect()
    q0 = UR5e.HOME_Q.copy()
    a, b = q0 - 0.15, q0 + 0.15
    streamer = PingPong(JointStreamer(dt=period, v_max=np.full(6, 1.0), a_max=np.full(6, 4.0)), a, b)
    loop = ControlLoop(robot, streamer, clock, period=period)
    loop.sync_from_robot()
    stop = threading.Event()
    timer = threading.Timer(seconds, stop.set)
    timer.start()
    summary = loop.run_realtime(stop, priority=priority, spin=spin, cpu=cpu, lock_memory=True)  # own process
    timer.cancel()
    return summary, loop, streamer.bounces


def bare_loop(seconds: float, period: float, priority: int | None, spin: float, cpu: int | None = None):
    """The same sleep-then-spin with no work: what the OS and the VM alone cost."""
    from drivers import rt
    from drivers.control_loop import LoopStats
    stats = LoopStats(period, int(seconds / period) + 8)
    st = rt.enter_realtime(priority, lock_memory=True, cpu=cpu)
    try:
        deadline = time.monotonic() + period
        end = deadline + seconds
        while deadline < end:
            t = rt.sleep_until(deadline, spin)
            stats.record(t, deadline, time.monotonic())
            deadline += period
    finally:
        rt.exit_realtime(st)
    return stats.summary(), st


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="per scenario (default 60)")
    ap.add_argument("--period", type=float, default=0.002)
    ap.add_argument("--spin", type=float, default=0.001, help="spin this long before each deadline (s)")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority when permitted")
    ap.add_argument("--no-load", action="store_true", help="skip the ResNet-18 scenarios")
    ap.add_argument("--rt-only", action="store_true", help="skip the scenarios without real-time priority")
    ap.add_argument("--cpu", type=int, default=None, help="pin the loop thread to this CPU")
    ap.add_argument("--baseline", type=float, default=5.0,
                    help="seconds of bare sleep-then-spin (no work) under SCHED_FIFO first; 0 skips")
    args = ap.parse_args(argv)
    if args.seconds <= 0 or args.period <= 0:
        ap.error("--seconds and --period must be > 0")

    fifo_ok, why = fifo_permitted()
    print(f"control loop bench: {args.seconds:g} s per scenario at {1 / args.period:g} Hz, spin {args.spin * 1e3:g} ms, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    print(f"SCHED_FIFO: {'permitted' if fifo_ok else why}" + (f"; loop pinned to CPU {args.cpu}" if args.cpu is not None
                                                              else ""))
    if args.baseline > 0 and fifo_ok:
        b, st = bare_loop(args.baseline, args.period, args.priority, args.spin, args.cpu)
        print(f"baseline, no work, {st.describe()}:\n  {b.line()}")
    ctx = mp.get_context("spawn")
    loads = [False] if args.no_load else [False, True]
    rows = []
    for load in loads:
        proc = stop = None
        count = ctx.Value("l", 0)
        if load:
            stop, ready = ctx.Event(), ctx.Event()
            proc = ctx.Process(target=resnet_worker, args=(stop, ready, count), daemon=True)
            proc.start()
            if not ready.wait(120):
                print("ResNet worker did not start", file=sys.stderr)
                return 1
        for rt_on in ((True,) if args.rt_only else (False, True)):
            if rt_on and not fifo_ok:
                rows.append((load, rt_on, None, why, 0.0))
                continue
            c0, t0 = count.value, time.monotonic()
            summ, loop, _bounces = run_scenario(args.seconds, args.period, args.priority if rt_on else None,
                                               args.spin)
            rate = (count.value - c0) / (time.monotonic() - t0)
            rows.append((load, rt_on, summ, loop.rt_status.describe() if loop.rt_status else "", rate))
            if loop.fault:
                print(f"  loop fault: {loop.fault}")
        if proc is not None:
            stop.set()
            proc.join(10)

    us = 1e6
    print()
    print(f"{'scenario':<28}{'cycles':>8}{'p50 us':>9}{'p99 us':>9}{'p99.9 us':>10}{'max us':>10}"
          f"{'>2x':>6}{'missed':>8}{'tick p99 us':>13}")
    for load, rt_on, s, status, rate in rows:
        name = f"{'ResNet-18 load' if load else 'alone'}, {'SCHED_FIFO' if rt_on else 'no RT prio'}"
        if s is None:
            print(f"{name:<28}  skipped: {status}")
            continue
        print(f"{name:<28}{s.cycles:>8d}{s.p50 * us:>9.1f}{s.p99 * us:>9.1f}{s.p999 * us:>10.1f}{s.max * us:>10.1f}"
              f"{s.over_2x:>6d}{s.missed:>8d}{s.compute_p99 * us:>13.1f}")
        extra = f"   ({status}" + (f"; ResNet-18 {rate:.1f} inferences/s" if load else "") + ")"
        print(extra)
    print("\nperiod error = |actual period - nominal|; targets with RT priority: p99.9 <= 200 us, no cycle > 4 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
