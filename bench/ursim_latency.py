"""Latency and loop timing through the real ur_rtde client against the loopback simulator.

1. Round trip: from a servoJ call with a new target to (a) the state's target_q
   showing it (client -> controller -> client, the wire alone) and (b) actual_q
   starting to move toward it (plus the arm's servo response).
2. The 500 Hz servoJ loop's period error, with this project's deadline clock
   (sleep then spin) and with ur_rtde's initPeriod/waitPeriod, and how often the
   state timestamp a cycle reads is fresh.

    .venv/bin/python bench/ursim_latency.py [--trials 100] [--seconds 10]

Prints figures; asserts nothing. The simulator runs in its own process.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import rtde_control
import rtde_receive

from drivers.ursim.process import start_simulator


def pct(x, ps=(50, 95, 99, 99.9)):
    x = np.asarray(x)
    return "  ".join(f"p{p:g} {np.percentile(x, p) * 1e3:6.2f} ms" for p in ps) + f"  max {x.max() * 1e3:6.2f} ms"


def round_trips(r, c, trials: int):
    wire, motion = [], []
    q0 = np.array(r.getActualQ())
    for k in range(trials):
        step = 0.01 if k % 2 == 0 else -0.01
        q = q0.copy()
        q[5] += step
        t0 = time.perf_counter()
        t_wire = t_move = None
        next_send = t0
        while time.perf_counter() - t0 < 1.0 and (t_wire is None or t_move is None):
            now = time.perf_counter()
            if now >= next_send:
                c.servoJ(q.tolist(), 0.5, 0.5, 0.002, 0.03, 2000)
                next_send += 0.002
            if t_wire is None and abs(r.getTargetQ()[5] - q[5]) < 1e-9:
                t_wire = time.perf_counter() - t0
            if t_move is None and (r.getActualQ()[5] - q0[5]) * np.sign(step) > 1e-4:
                t_move = time.perf_counter() - t0
            time.sleep(0.0001)
        if t_wire is not None:
            wire.append(t_wire)
        if t_move is not None:
            motion.append(t_move)
        c.servoStop(20.0)
        q0 = np.array(r.getActualQ())
    return wire, motion


def loop_timing(r, c, seconds: float, use_wait_period: bool):
    n = int(seconds / 0.002)
    q0 = np.array(r.getActualQ())
    starts = np.zeros(n)
    stamps = np.zeros(n)
    t_next = time.perf_counter()
    for k in range(n):
        if use_wait_period:
            t_start = c.initPeriod()
        else:
            t_next += 0.002
            while True:                       # sleep until ~0.3 ms before the deadline, then spin
                rem = t_next - time.perf_counter()
                if rem <= 0:
                    break
                if rem > 0.0003:
                    time.sleep(rem - 0.0003)
        starts[k] = time.perf_counter()
        stamps[k] = r.getTimestamp()
        q = q0.copy()
        q[0] += 0.05 * np.sin(2 * np.pi * 0.25 * k * 0.002)
        c.servoJ(q.tolist(), 0.5, 0.5, 0.002, 0.1, 300)
        if use_wait_period:
            c.waitPeriod(t_start)
    c.servoStop(10.0)
    err = np.abs(np.diff(starts) - 0.002)
    fresh = np.mean(np.diff(stamps) > 0)
    drift = (starts[-1] - starts[0]) - 0.002 * (n - 1)
    return err, int(np.sum(np.diff(starts) > 0.004)), fresh, drift


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--host", default=None, help="loopback address (default: any free 127.x.y.z)")
    args = ap.parse_args()
    sim = start_simulator(args.host, noisy=False, max_lifetime_s=args.seconds * 3 + args.trials + 60)
    try:
        r = rtde_receive.RTDEReceiveInterface(sim.host)
        c = rtde_control.RTDEControlInterface(sim.host)
        print(f"simulator on {sim.host}")
        wire, motion = round_trips(r, c, args.trials)
        print(f"servoJ -> target_q in state  ({len(wire)}/{args.trials}): {pct(wire)}")
        print(f"servoJ -> actual_q moves     ({len(motion)}/{args.trials}): {pct(motion)}")
        for label, wp in (("own deadline clock", False), ("ur_rtde waitPeriod", True)):
            err, over, fresh, drift = loop_timing(r, c, args.seconds, wp)
            print(f"500 Hz loop, {label:18s}: |period error| {pct(err)}; cycles > 4 ms: {over}; "
                  f"fresh state {fresh * 100:5.1f} %; drift {drift * 1e3:+7.2f} ms over {args.seconds:g} s")
        c.stopScript()
        c.disconnect()
        r.disconnect()
    finally:
        sim.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
