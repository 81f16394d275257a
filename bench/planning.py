"""Planning time: the bundled jobs, a 20-job sweep, and re-plans from stage II/III states.

    .venv/bin/python bench/planning.py [--jobs 20] [--replans 3] [--bend-factor F]

Prints one line per plan and the medians. Timings are wall-clock on this machine
(warm process: the per-k tables and c_PC are built once, the cold first plan is
printed separately). Targets (issue 2): median <= 1 s per plan, <= 100 ms per re-plan.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planning.job import job_from_dict, load_job
from planning.plan import ObservedState
from planning.planner import Planner, PlanningError


def sweep_jobs(n: int, seed: int = 7) -> list:
    """Lengths 0.1-0.4 m, mu 0.3-0.8, both directions, semi-spatial starts; strip centred on the tray."""
    rng = np.random.default_rng(seed)
    jobs = []
    for i in range(n):
        L = float(np.linspace(0.1, 0.4, n)[i])
        mu = float(rng.uniform(0.3, 0.8))
        direction = "right" if i % 2 == 0 else "left"
        sign = 1.0 if direction == "right" else -1.0
        g = 0.02
        Lf = L - g
        EI = float(0.08 * (L / 0.2) ** 2)
        yaw = float(rng.uniform(-0.3, 0.3))
        doc = {
            "name": f"sweep{i:02d}",
            "dlo": {"name": "strip", "length": L, "EI": EI, "width": 0.05, "thickness": 0.008, "grasp_length": g},
            "surface": {"height": 0.0, "mu_dlo_tray": mu, "mu_tray_table": float(rng.uniform(mu, 0.9))},
            "plane": {"x": 0.0, "y": float(rng.uniform(-0.05, 0.05)), "z": 0.0, "yaw": yaw},
            "start": {"x": float(-sign * 0.5 * Lf - sign * rng.uniform(0.02, 0.06)),
                      "y": float(rng.uniform(-0.05, 0.05)),
                      "z": float(Lf + rng.uniform(0.04, 0.10)), "yaw": float(yaw + rng.uniform(-0.35, 0.35))},
            "target": {"x": float(-sign * 0.5 * Lf), "direction": direction},
        }
        jobs.append(job_from_dict(doc, f"sweep{i:02d}"))
    return jobs


def timed_plan(job, settings=None):
    planner = Planner(job, settings=settings)
    t, c = time.perf_counter(), time.process_time()
    try:
        plan = planner.plan()
    except PlanningError as e:
        return planner, None, (time.perf_counter() - t, time.process_time() - c), str(e)
    return planner, plan, (time.perf_counter() - t, time.process_time() - c), ""


def replans(planner, plan, n: int, rng) -> list[float]:
    out = []
    for stage in (2, 3):
        nodes = plan.stage_nodes(stage)
        for j in range(n):
            node = nodes[int(rng.integers(0, len(nodes)))]
            obs = ObservedState.from_node(node)
            obs.k = float(np.clip(obs.k + rng.normal(0, 0.01), 0.01, 0.98))
            obs.Ltilde *= float(1 + rng.normal(0, 0.02))
            t, c = time.perf_counter(), time.process_time()
            try:
                planner.replan(obs)
                out.append((stage, time.perf_counter() - t, "", time.process_time() - c))
            except PlanningError as e:
                out.append((stage, time.perf_counter() - t, str(e), time.process_time() - c))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=20)
    ap.add_argument("--replans", type=int, default=3, help="re-plans per stage (II, III) per job")
    ap.add_argument("--bend-factor", type=float, default=None,
                    help="minimum bend radius in strip thicknesses (default: the planner's, 1.0; "
                         "1e-6 switches the constraint off to compare with older figures)")
    a = ap.parse_args(argv)
    settings = None
    if a.bend_factor is not None:
        from planning.constraints import Tolerances
        from planning.planner import PlannerSettings
        settings = PlannerSettings(tol=Tolerances(bend_radius_factor=a.bend_factor))
    rng = np.random.default_rng(1)
    root = Path(__file__).resolve().parents[1]
    t = time.perf_counter()
    _, plan, dt, err = timed_plan(load_job(root / "config/jobs/default.yaml"), settings)
    print(f"cold first plan (tables built in-process): {time.perf_counter() - t:.3f} s")
    try:
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (wall times include waiting "
              f"for a core; cpu = this process's CPU time)")
    except OSError:
        pass
    times, cpus, rtimes, rcpus = [], [], {2: [], 3: []}, {2: [], 3: []}
    fails = relaxed = 0
    bundled = sorted((root / "config/jobs").glob("*.yaml"))
    jobs = [(p.stem, load_job(p)) for p in bundled] + [(j.name, j) for j in sweep_jobs(a.jobs)]
    print(f"{'job':14s} {'L':>5s} {'mu':>5s} {'dir':5s} {'wall':>7s} {'cpu':>6s} {'nodes':>6s} {'I/II/III':>10s} {'exp':>9s} "
          f"{'l end':>6s} {'replan II/III med (ms)':>22s}")
    for name, job in jobs:
        planner, plan, (dt, dc), err = timed_plan(job, settings)
        if plan is None:
            fails += 1
            print(f"{name:14s} {job.dlo.length:5.2f} {job.surface.mu:5.2f} {job.direction:5s} {dt:7.3f} {dc:6.3f} "
                  f"FAILED: {err}")
            continue
        times.append(dt)
        relaxed += not plan.meta.get("goal", "").startswith("fingers")
        cpus.append(dc)
        per = plan.meta["nodes_per_stage"]
        ex = plan.meta["search"]["expansions"]
        rp = replans(planner, plan, a.replans, rng)
        med = {}
        for st in (2, 3):
            v = [x[1] for x in rp if x[0] == st and not x[2]]
            rtimes[st] += v
            rcpus[st] += [x[3] for x in rp if x[0] == st and not x[2]]
            med[st] = 1e3 * statistics.median(v) if v else float("nan")
        nfail = sum(1 for x in rp if x[2])
        print(f"{name:14s} {job.dlo.length:5.2f} {job.surface.mu:5.2f} {job.direction:5s} {dt:7.3f} {dc:6.3f} "
              f"{len(plan.nodes):6d} {per['1']:>3}/{per['2']:>2}/{per['3']:>2} "
              f"{ex.get('I', 0):>4}/{ex.get('II+III', 0):<4} {plan.nodes[-1].l:6.3f} "
              f"{med[2]:9.0f} / {med[3]:5.0f}" + (f"  ({nfail} replan failures)" if nfail else "")
              + ("" if plan.meta.get("goal", "").startswith("fingers") else f"  [{plan.meta['goal']}]"))
    print()
    if times:
        print(f"plans: {len(times)} planned, {fails} failed; wall median {statistics.median(times):.3f} s, "
              f"p90 {np.percentile(times, 90):.3f} s, max {max(times):.3f} s; cpu median "
              f"{statistics.median(cpus):.3f} s (target median <= 1 s); {relaxed} end relaxed (goal band out of reach)")
    for st in (2, 3):
        if rtimes[st]:
            print(f"re-plan from stage {'II' if st == 2 else 'III'}: {len(rtimes[st])} runs, median "
                  f"{1e3 * statistics.median(rtimes[st]):.0f} ms, p90 {1e3 * np.percentile(rtimes[st], 90):.0f} ms, "
                  f"cpu median {1e3 * statistics.median(rcpus[st]):.0f} ms (target <= 100 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
