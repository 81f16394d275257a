"""UR5e kinematics and ruckig streaming timings (printed figures; no asserts).

    .venv/bin/python bench/kinematics.py [--n 2000]

FK (pinocchio, one call), FK batch (vectorised numpy DH, per pose), Jacobian,
IK warm-started along a path (the planner's use: seed = previous node), IK
from a far seed (falls back to the analytic branches), the analytic 8-branch
IK alone, one ruckig streamer step and one gate check.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from planning.motion import JointStreamer
from planning.ur5e import UR5e
from safety.gate import SafetyGate
from safety.limits import Limits


def timed(fn, n: int) -> tuple[float, float]:
    """(median, p99) seconds per call over n calls, timed in blocks of 10 to beat timer noise."""
    reps = []
    block = 10
    for _ in range(max(1, n // block)):
        t0 = time.perf_counter()
        for _ in range(block):
            fn()
        reps.append((time.perf_counter() - t0) / block)
    a = np.array(reps)
    return float(np.median(a)), float(np.percentile(a, 99))


def line(name: str, med: float, p99: float, extra: str = "") -> None:
    print(f"{name:38s} median {med * 1e6:9.2f} us   p99 {p99 * 1e6:9.2f} us  {extra}")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=2000)
    args = ap.parse_args()
    n = args.n
    kin = UR5e()
    rng = np.random.default_rng(0)
    q = kin.HOME_Q.copy()
    T = kin.fk(q)

    line("fk (pinocchio)", *timed(lambda: kin.fk(q), n))
    line("fk_pose", *timed(lambda: kin.fk_pose(q), n))
    Q = rng.uniform(-np.pi, np.pi, (1000, 6))
    t0 = time.perf_counter()
    for _ in range(5):
        kin.fk_batch(Q)
    per = (time.perf_counter() - t0) / 5 / len(Q)
    print(f"{'fk_batch (numpy DH, 1000 poses)':38s} {per * 1e6:9.2f} us per pose")
    line("jacobian", *timed(lambda: kin.jacobian(q), n))

    # Warm-started along a path: 1 mm / 0.5 deg steps, seed = the previous solution.
    path = np.linspace(q, q + [0.3, 0.25, -0.3, 0.2, 0.15, 0.4], 400)
    poses = [kin.fk(p) for p in path]
    times, iters, analytic = [], [], 0
    for _ in range(3):
        seed = path[0]
        for Tk in poses:
            t0 = time.perf_counter()
            seed = kin.ik(Tk, seed)
            times.append(time.perf_counter() - t0)
            iters.append(kin.last_ik.iterations)
            analytic += kin.last_ik.used_analytic
    a = np.array(times)
    line("ik warm-started along a path", float(np.median(a)), float(np.percentile(a, 99)),
         f"mean {np.mean(iters):.1f} iterations, analytic fallback {analytic}/{len(a)}")

    far = [(kin.fk(x), rng.uniform(-np.pi, np.pi, 6)) for x in rng.uniform(-np.pi, np.pi, (300, 6))]
    times, fails = [], 0
    for Tk, s in far:
        t0 = time.perf_counter()
        r = kin.ik(Tk, s)
        times.append(time.perf_counter() - t0)
        fails += r is None
    a = np.array(times)
    line("ik from a random seed", float(np.median(a)), float(np.percentile(a, 99)), f"failures {fails}/300")
    line("ik_analytic (8 branches)", *timed(lambda: kin.ik_analytic(T), n))
    T_out = np.eye(4)
    T_out[:3, 3] = (1.5, 0.0, 0.3)
    line("ik of an unreachable pose (-> None)", *timed(lambda: kin.ik(T_out, q), max(20, n // 20)))

    s = JointStreamer(v_max=kin.v_max * 0.5, a_max=kin.a_max * 0.5)
    s.reset(q)
    targets = [q + rng.uniform(-0.5, 0.5, 6) for _ in range(10)]
    k = [0]

    def stream_step():
        k[0] += 1
        if k[0] % 400 == 0:
            s.set_target(targets[(k[0] // 400) % 10])     # re-target mid-motion now and then
        s.step()

    line("ruckig step (6 dof, with retargets)", *timed(stream_step, n))
    gate = SafetyGate(Limits(), kin)
    st = type("S", (), {"q": q})()
    gate.check_servo_j(q, st, 0.002)
    qq = [q.copy()]

    def gate_step():
        qq[0] = qq[0] + 1e-5
        gate.check_servo_j(qq[0], st, 0.002)

    line("gate check_servo_j", *timed(gate_step, n))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
