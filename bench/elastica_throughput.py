"""Closed-form elastica throughput: shape points per second, vectorised vs a per-point loop.

    .venv/bin/python bench/elastica_throughput.py [--shapes 2000] [--points 101]

Three evaluators of the same (x, y, phi) samples:
- per point: a straightforward Python loop calling the closed form for one (k, s0, L~, s) at a time;
- vectorised: one broadcast call of planning.elastica.shape over (N, 1) parameters x (1, M) arclengths;
- per-k table: planning.stages' gather/lerp on the unit-period tables (the planner's fast path).
Prints points/s of each and the ratios; checks that all three agree.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planning import elastica as E
from planning import stages as S
from planning.frames import CellGeometry
from planning.job import load_job


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", type=int, default=2000)
    ap.add_argument("--points", type=int, default=101)
    ap.add_argument("--loop-shapes", type=int, default=40, help="shapes for the (slow) per-point loop")
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    n, m = a.shapes, a.points
    k = rng.integers(1, 190, n) * 0.005
    Lt = rng.uniform(0.2, 0.8, n)
    phi0 = rng.uniform(0, np.pi / 2, n)
    job = load_job(Path(__file__).resolve().parents[1] / "config/jobs/default.yaml")
    setup = S.Setup(job, CellGeometry())
    L_f = setup.L_f
    Lt = np.maximum(Lt, L_f / 0.9)
    s = np.linspace(0.0, L_f, m)

    # per-point loop (scalar calls)
    nl = min(a.loop_shapes, n)
    t = time.perf_counter()
    loop = np.empty((nl, m, 3))
    for i in range(nl):
        for j in range(m):
            sh = E.shape(k[i], 0.25 * Lt[i], Lt[i], s[j], setup.x_tip, setup.h, phi0[i])
            loop[i, j] = (float(sh.x), float(sh.y), float(sh.phi))
    t_loop = time.perf_counter() - t
    pps_loop = nl * m / t_loop

    # vectorised closed form
    E.shape(k[:10, None], 0.25 * Lt[:10, None], Lt[:10, None], s[None, :])
    t = time.perf_counter()
    sh = E.shape(k[:, None], 0.25 * Lt[:, None], Lt[:, None], s[None, :], setup.x_tip, setup.h, phi0[:, None])
    vec = sh.xyphi()
    t_vec = time.perf_counter() - t
    pps_vec = n * m / t_vec

    # per-k table (built once per process; time it separately)
    t = time.perf_counter()
    setup.table()
    t_build = time.perf_counter() - t
    S.stage2(setup, phi0[:10], k[:10], Lt[:10])
    t = time.perf_counter()
    tab = S.stage2(setup, phi0, k, Lt, fast=True).shape
    t_tab = time.perf_counter() - t
    pps_tab = n * m / t_tab

    err_vec = float(np.max(np.abs(vec[:nl] - loop)))
    err_tab = float(np.max(np.abs(tab[:, :, :2] - vec[:, :, :2])) / Lt.max())
    print(f"{n} shapes x {m} points (loop: {nl} shapes)")
    print(f"per-point loop : {pps_loop:12,.0f} points/s  ({1e6 / pps_loop:8.2f} us/point)")
    print(f"vectorised     : {pps_vec:12,.0f} points/s  ({1e6 / pps_vec:8.3f} us/point, "
          f"{1e6 * t_vec / n:.1f} us/shape)   ratio vs loop {pps_vec / pps_loop:8.0f}x")
    print(f"per-k table    : {pps_tab:12,.0f} points/s  ({1e6 / pps_tab:8.3f} us/point)   "
          f"ratio vs loop {pps_tab / pps_loop:8.0f}x, vs vectorised {pps_tab / pps_vec:.1f}x "
          f"(table built once in {t_build:.2f} s)")
    print(f"agreement: vectorised vs loop {err_vec:.1e} m; table vs closed form {err_tab:.1e} L~")
    return 0


if __name__ == "__main__":
    sys.exit(main())
