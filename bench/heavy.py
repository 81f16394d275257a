"""Heavy elastica solve time (planning/heavy.py): per stage II node along a path, warm-started
by the previous node, for strips from the stiff mock-up to meat-soft, against the closed form
evaluated on the same nodes in the same process.

    .venv/bin/python bench/heavy.py [--nodes 40] [--n 100]
    .venv/bin/python bench/heavy.py --threshold [--job config/jobs/default.yaml]

Prints p50/p95 per node and the clamp residual; nothing is asserted. ``--threshold``: where the
gravity-free plan stops being the strip's shape. The job is planned once (its shapes do not depend
on EI), then the simulated rod (drivers/sim/strip.py, gravity on, via planning.continuation.follow_case)
is driven through the plan's stage II and III gripper poses at load ratios from 0.1 to 1000, and
the largest deviation of the rod from the planned shapes (about the tip) is printed per load ratio:
the judge is the rod, which shares no code with the planner. planning/heavy.py
GRAVITY_FREE_MAX_LOAD_RATIO comes from this table.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from planning import elastica as el
from planning import heavy as hv
from planning.job import load_dlo_profile


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=40)
    ap.add_argument("--n", type=int, default=100, help="RK4 steps per arc")
    ap.add_argument("--threshold", action="store_true", help="the gravity-free plan against the rod over load ratios")
    ap.add_argument("--job", default=str(Path(__file__).resolve().parent.parent / "config" / "jobs" / "default.yaml"))
    a = ap.parse_args(argv)
    if a.threshold:
        return threshold(a.job)
    steak = load_dlo_profile("stiff_mockup")       # the steak's geometry, the mock-up's EI first
    Lf = steak.free_length
    w = hv.weight_per_length(steak)
    path = [(math.pi / 2 * (1 - t) + 0.4 * t, 0.3, Lf / (0.05 + 0.6 * t)) for t in np.linspace(0.05, 1, a.nodes)]
    print(f"stage II path of {a.nodes} nodes, L_f {Lf * 1e3:.0f} mm, w {w:.2f} N/m, RK4 {a.n} steps")
    for EI in (steak.EI, 1e-3, 3e-4):
        times, res, ok = [], [], 0
        delta = np.zeros(3)        # the last node's heavy solution minus its gravity-free one
        t_cf = []
        for phi0, k, Lt in path:
            s0 = Lt / 4
            t0 = time.perf_counter()
            g = el.shape(k, s0, Lt, Lf, 0.0, 0.0, phi0)
            t_cf.append(time.perf_counter() - t0)
            grip = (float(g.x), float(g.y), float(g.phi))
            # warm start: this node's gravity-free solution moved by the last node's weight correction
            free = np.array([phi0, *el.tip_force(EI, k, s0, Lt, phi0)], dtype=float)
            guess = free + delta
            t0 = time.perf_counter()
            sol = hv.solve_stage2((0.0, 0.0), grip, EI=EI, w=w, L_f=Lf, guess=guess, n=a.n)
            times.append(time.perf_counter() - t0)
            res.append(sol.residual)
            if sol.residual < 1e-6 * Lf:
                ok += 1
                delta = np.array([sol.phi0, *sol.R]) - free
        t = np.array(times) * 1e3
        print(f"EI {EI:.1e} (load ratio {w * Lf ** 3 / EI:6.1f}): solved {ok}/{len(path)}, per node p50 "
              f"{np.percentile(t, 50):.1f} ms, p95 {np.percentile(t, 95):.1f} ms; closed form p50 "
              f"{np.percentile(np.array(t_cf) * 1e3, 50):.3f} ms; worst residual {max(res) * 1e3:.2g} mm")
    # the forward map in the planner's own coordinates: an initial value problem per node, the
    # whole path in one batch; a node stays valid only if its heavy arc stays above the tray
    P = np.array(path)
    s0 = P[:, 2] / 4
    free_end = el.shape(P[:, 1:2], s0[:, None], P[:, 2:3], np.array([[Lf]]), 0.0, 0.0, P[:, 0:1])
    for EI in (steak.EI, 1e-3, 3e-4, 3e-5):
        Rx, Ry = el.tip_force(EI, P[:, 1], s0, P[:, 2], P[:, 0])
        t0 = time.perf_counter()
        arc = hv.integrate(0.0, 0.0, P[:, 0], el.curvature(P[:, 1], s0, P[:, 2], 0.0), np.stack([Rx, Ry], -1),
                           EI=EI, w=w, L_f=Lf, n=a.n)
        dt = time.perf_counter() - t0
        above = np.min(arc.y[:, 1:], axis=1) >= -1e-4
        moved = np.hypot(arc.x[:, -1] - free_end.x[:, 0], arc.y[:, -1] - free_end.y[:, 0])
        print(f"forward map, EI {EI:.1e} (load ratio {w * Lf ** 3 / EI:7.1f}): {len(path)} nodes in one batch "
              f"{dt * 1e3:.1f} ms; {int(above.sum())}/{len(path)} stay above the tray; the weight moves the "
              f"clamp by up to {np.max(moved) * 1e3:.1f} mm")
    return 0


def threshold(job_path: str) -> int:
    import dataclasses

    from planning import continuation as K
    from planning.job import load_job
    from planning.planner import Planner
    job = load_job(job_path)
    t0 = time.perf_counter()
    plan = Planner(job).plan()
    w = hv.weight_per_length(job.dlo)
    Lf = job.dlo.free_length
    n2 = sum(1 for n in plan.nodes if n.stage == 2)
    n3 = sum(1 for n in plan.nodes if n.stage == 3)
    print(f"{job.name}: planned in {time.perf_counter() - t0:.1f} s ({n2} stage II, {n3} stage III nodes); "
          f"w {w:.2f} N/m, L_f {Lf * 1e3:.0f} mm; the rod (40 segments, gravity on) through the plan")
    print(f"{'load ratio':>10} {'EI':>9} {'stage II max':>12} {'stage III max':>13} {'tip slide':>9} {'bow':>5}")
    from cell.curl import expected_bow
    # a strip curled the way the plan bows, by the least curl LOAD resolves (cell/curl.py turns the
    # wrist so that a resolved curl agrees): the touch's pitchfork is LOAD's business, not gravity's,
    # and a larger curl is itself a deviation from the plan (0.1 rad: 8 mm at load ratio 0.1)
    case = K.Case("agreeing curl", 0.03 * expected_bow(job.direction))
    print(f"case: rest curvature {case.rest_curvature:+.2f} rad (agrees with the planned bow)")
    for lr in (0.1, 1.0, 10.0, 20.0, 30.0, 50.0, 100.0, 200.0, 500.0):
        EI = w * Lf ** 3 / lr
        tj = dataclasses.replace(job, dlo=dataclasses.replace(job.dlo, EI=EI))
        r = K.follow_case(job, plan, case, true_job=tj, stage3=True)
        st = [n.stage for n in plan.nodes if n.stage >= 2]
        st = st[:len(r.errors)]
        e2 = max((e for e, s_ in zip(r.errors, st) if s_ == 2), default=math.nan)
        e3 = max((e for e, s_ in zip(r.errors, st) if s_ == 3), default=math.nan)
        print(f"{lr:10.3g} {EI:9.2e} {e2 * 1e3:10.1f} mm {e3 * 1e3:11.1f} mm {r.slide * 1e3:7.1f} mm "
              f"{'kept' if r.wrong_bow < 0 else 'other':>5}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
