"""Planning time: the bundled jobs, a 20-job sweep, and re-plans from stage II/III states.

    .venv/bin/python bench/planning.py [--jobs 20] [--replans 3] [--bend-factor F]

Prints one line per plan and the medians. Timings are wall-clock on this machine
(warm process: the per-k tables and c_PC are loaded once, the cold first plan is
printed separately), and CPU time of this process (what a shared host does not inflate as much).
Targets (issue 13 item 5): a bundled job's whole plan <= 0.3 s, re-plan from stage II/III
p90 <= 30 ms, ``dlo-cell plan`` as a process <= 1.5 s.

The baseline runs in the same process, interleaved job by job: the planner on the reference
path (``PlannerSettings(fast_eval=False, search_replay=False, prefetch_starts=0)``: stages.stage2/3
+ constraints.batch_codes instead of fasteval.codes23, every re-search from scratch, no batched
start neighbourhoods), whose plans and re-plans must be the fast path's, JSON for JSON (the count of
differing ones is printed); and ``dlo-cell plan`` as a process with the table cache off
(DLO_CELL_CACHE=off: the tables built in the process, as before planning/tablecache.py), beside the
imports alone (what no planning speed-up can remove). ``--no-baseline`` skips it. The last lines
put each target beside the fast path's and the baseline's CPU figure.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planning.job import job_from_dict, load_job
from planning.plan import ObservedState
from planning.planner import Planner, PlannerSettings, PlanningError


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


def plan_doc(plan) -> str:
    """A plan's JSON without its planning time (what the fast and the reference path must share)."""
    import json
    d = plan.to_json()
    d["meta"] = {k: v for k, v in d["meta"].items() if k != "planning_time_s"}
    return json.dumps(d, sort_keys=True)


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
                r = planner.replan(obs)
                out.append((stage, time.perf_counter() - t, "", time.process_time() - c, r))
            except PlanningError as e:
                out.append((stage, time.perf_counter() - t, str(e), time.process_time() - c, None))
    return out


def stage3_ceiling(job, force: float, n_bisect: int = 8) -> tuple[float, str]:
    """What the constraints permit at the end of stage III, whatever the search: the largest laid
    fraction l / L_f for which some grid (k, L~) of stage III passes every batched check (fingers
    at the clearance or higher, friction, stability, bend radius, anchoring, tool tilt, reach
    envelope) with the contact force bound ``force``; bisection over l (valid ends shrink with l),
    and the checks that block just beyond it."""
    from planning import constraints as C
    from planning import stages as S
    from planning.frames import CellGeometry
    j = dataclasses.replace(job, dlo=dataclasses.replace(job.dlo, max_contact_force=force))
    st = S.Setup(j, CellGeometry())
    tol = PlannerSettings().tol
    K, Lt = np.meshgrid(np.arange(1, 199) * 0.005, np.geomspace(0.02, 1.6, 160))
    K, Lt = K.ravel(), Lt.ravel()

    def codes(l):
        return C.batch_codes(st, S.stage3(st, np.full(K.shape, l), K, Lt), tol)
    lo, hi = 0.0, st.L_f - 1e-3
    if not np.any(codes(lo) == C.OK):
        return 0.0, "no valid stage III node at l = 0"
    for _ in range(n_bisect):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.any(codes(mid) == C.OK) else (lo, mid)
    c = np.bincount(codes(hi), minlength=len(C.CODES))
    return lo / st.L_f, ", ".join(C.CODES[i] for i in np.argsort(-c)[:3] if c[i] and i != C.OK)


def process_times(root: Path, runs: int, baseline: bool = True) -> tuple[str, dict]:
    """`dlo-cell plan config/jobs/default.yaml` as a process (imports, tables, plan, summary),
    wall seconds and CPU (user + system); with the table cache on, and (baseline) off and the
    imports alone, interleaved. Returns the line and the CPU samples per variant."""
    import subprocess
    exe = Path(sys.executable).with_name("dlo-cell")
    cmd = [str(exe), "plan", str(root / "config/jobs/default.yaml")] if exe.exists() else \
        [sys.executable, "-m", "cell.cli", "plan", str(root / "config/jobs/default.yaml")]
    imports = [sys.executable, "-c", "import cell.cli, cell.commands.plan, planning.job, planning.planner, "
               "planning.ur5e, planning.plan"]
    import resource
    out = {"cache": [], "off": [], "imports": []}
    cpu = {"cache": [], "off": [], "imports": []}
    for _ in range(runs):
        for variant in (("cache", "off", "imports") if baseline else ("cache",)):
            env = dict(os.environ)
            if variant == "off":
                env["DLO_CELL_CACHE"] = "off"
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            subprocess.run(imports if variant == "imports" else cmd, cwd=root, env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, check=False)
            out[variant].append(time.perf_counter() - t)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu[variant].append(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime)
    line = (f"`dlo-cell plan` process: wall median {statistics.median(out['cache']):.2f} s, cpu median "
            f"{statistics.median(cpu['cache']):.2f} s (range {min(cpu['cache']):.2f}-{max(cpu['cache']):.2f}) "
            f"over {runs} runs (target <= 1.5 s)")
    if out["off"]:
        line += (f"; baseline (tables built in the process) wall median {statistics.median(out['off']):.2f} s, "
                 f"cpu median {statistics.median(cpu['off']):.2f} s; the imports alone cpu median "
                 f"{statistics.median(cpu['imports']):.2f} s")
    return line, cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=20)
    ap.add_argument("--replans", type=int, default=3, help="re-plans per stage (II, III) per job")
    ap.add_argument("--no-baseline", action="store_true", help="skip the interleaved baseline runs")
    ap.add_argument("--ceiling", action="store_true",
                    help="only print, per bundled job, the most of the strip any held stage III end can lay "
                         "(at the job's force bound, the food's crush bound, and unbounded)")
    ap.add_argument("--process-runs", type=int, default=3, help="`dlo-cell plan` process runs (each variant)")
    ap.add_argument("--bend-factor", type=float, default=None,
                    help="minimum bend radius in strip thicknesses (default: the planner's, 1.0; "
                         "1e-6 switches the constraint off to compare with older figures)")
    a = ap.parse_args(argv)
    settings = None
    if a.bend_factor is not None:
        from planning.constraints import Tolerances
        settings = PlannerSettings(tol=Tolerances(bend_radius_factor=a.bend_factor))
    root = Path(__file__).resolve().parents[1]
    if a.ceiling:
        for p in sorted((root / "config/jobs").glob("*.yaml")):
            job = load_job(p)
            bounds = [("job", job.dlo.contact_force_limit), ("crush", job.dlo.crush_force), ("unbounded", 1e12)]
            for what, f in bounds:
                if f is None:
                    continue
                frac, why = stage3_ceiling(job, f)
                print(f"{p.stem:14s} force bound {what:9s} {min(f, 1e4):7.1f} N: at most {100 * frac:4.1f} % of "
                      f"L_f = {job.dlo.free_length * 1e3:.0f} mm laid with the fingers >= {job.clearance * 1e3:.0f} mm "
                      f"up (beyond: {why})")
        return 0
    t = time.perf_counter()
    _, plan, dt, err = timed_plan(load_job(root / "config/jobs/default.yaml"), settings)
    print(f"cold first plan (tables built in-process): {time.perf_counter() - t:.3f} s")
    try:
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (wall times include waiting "
              f"for a core; cpu = this process's CPU time)")
    except OSError:
        pass
    base_settings = None if a.no_baseline else dataclasses.replace(
        settings or PlannerSettings(), fast_eval=False, search_replay=False, prefetch_starts=0)
    differ = compared = 0
    fast_b = {2: [], 3: [], "cpu2": [], "cpu3": []}    # the fast path's re-plans of the bundled jobs
    base = {"plan": [], "plan_cpu": [], 2: [], 3: [], "cpu2": [], "cpu3": []}
    times, cpus, rtimes, rcpus = [], [], {2: [], 3: []}, {2: [], 3: []}
    fails = relaxed = 0
    bundled_t = []
    bundled = sorted((root / "config/jobs").glob("*.yaml"))
    jobs = [(p.stem, load_job(p)) for p in bundled] + [(j.name, j) for j in sweep_jobs(a.jobs)]
    print(f"{'job':14s} {'L':>5s} {'mu':>5s} {'dir':5s} {'wall':>7s} {'cpu':>6s} {'nodes':>6s} {'I/II/III':>10s} {'exp':>9s} "
          f"{'l end':>6s} {'replan II/III med (ms)':>22s}")
    bundled_names = {p.stem for p in bundled}
    for name, job in jobs:
        bdocs = None
        if base_settings is not None:
            bp, bplan, (bdt, bdc), berr = timed_plan(job, base_settings)
            bdocs = [plan_doc(bplan) if bplan is not None else berr]
            if bplan is not None:
                brp = replans(bp, bplan, a.replans, np.random.default_rng(zlib.crc32(name.encode())))
                bdocs += [plan_doc(x[4]) if x[4] is not None else x[2] for x in brp]
                if name in bundled_names:
                    base["plan"].append(bdt)
                    base["plan_cpu"].append(bdc)
                    for st, t_, e_, c_, _ in brp:
                        if not e_:
                            base[st].append(t_)
                            base[f"cpu{st}"].append(c_)
        planner, plan, (dt, dc), err = timed_plan(job, settings)
        rp = [] if plan is None else replans(planner, plan, a.replans, np.random.default_rng(zlib.crc32(name.encode())))
        if bdocs is not None:
            docs = [plan_doc(plan) if plan is not None else err]
            docs += [plan_doc(x[4]) if x[4] is not None else x[2] for x in rp]
            compared += len(bdocs)
            differ += sum(x != y for x, y in zip(bdocs, docs)) + abs(len(bdocs) - len(docs))
        if plan is None:
            fails += 1
            print(f"{name:14s} {job.dlo.length:5.2f} {job.surface.mu:5.2f} {job.direction:5s} {dt:7.3f} {dc:6.3f} "
                  f"FAILED: {err}")
            continue
        times.append(dt)
        if name in bundled_names:
            bundled_t.append((dt, dc))
        relaxed += not plan.meta.get("goal", "").startswith("fingers")
        cpus.append(dc)
        per = plan.meta["nodes_per_stage"]
        ex = plan.meta["search"]["expansions"]
        med = {}
        for st in (2, 3):
            v = [x[1] for x in rp if x[0] == st and not x[2]]
            rtimes[st] += v
            rcpus[st] += [x[3] for x in rp if x[0] == st and not x[2]]
            if name in bundled_names:
                fast_b[st] += v
                fast_b[f"cpu{st}"] += [x[3] for x in rp if x[0] == st and not x[2]]
            med[st] = 1e3 * statistics.median(v) if v else float("nan")
        nfail = sum(1 for x in rp if x[2])
        print(f"{name:14s} {job.dlo.length:5.2f} {job.surface.mu:5.2f} {job.direction:5s} {dt:7.3f} {dc:6.3f} "
              f"{len(plan.nodes):6d} {per['1']:>3}/{per['2']:>2}/{per['3']:>2} "
              f"{ex.get('I', 0):>4}/{ex.get('II+III', 0):<4} {plan.nodes[-1].l:6.3f} "
              f"{med[2]:9.0f} / {med[3]:5.0f}" + (f"  ({nfail} replan failures)" if nfail else "")
              + ("" if plan.meta.get("goal", "").startswith("fingers") else f"  [{plan.meta['goal']}]"))
    print()
    if base_settings is not None:
        print(f"fast path vs reference: {differ} of {compared} plans and re-plans differ (JSON, planning time aside)")
    if times:
        print(f"plans: {len(times)} planned, {fails} failed; wall median {statistics.median(times):.3f} s, "
              f"p90 {np.percentile(times, 90):.3f} s, max {max(times):.3f} s; cpu median "
              f"{statistics.median(cpus):.3f} s (target median <= 1 s); {relaxed} end relaxed (goal band out of reach)")
    if bundled_t:
        w, c = zip(*bundled_t)
        line = (f"bundled jobs' whole plan: wall median {statistics.median(w):.3f} s, max {max(w):.3f} s; "
                f"cpu median {statistics.median(c):.3f} s, max {max(c):.3f} s (target <= 0.3 s)")
        if base["plan"]:
            line += (f"; baseline (reference path) wall median {statistics.median(base['plan']):.3f} s, "
                     f"cpu median {statistics.median(base['plan_cpu']):.3f} s")
        print(line)
    for st in (2, 3):
        if fast_b[st]:
            print(f"re-plan from stage {'II' if st == 2 else 'III'} (bundled jobs): {len(fast_b[st])} runs, "
                  f"median {1e3 * statistics.median(fast_b[st]):.0f} ms, p90 {1e3 * np.percentile(fast_b[st], 90):.0f} ms, "
                  f"cpu median {1e3 * statistics.median(fast_b[f'cpu{st}']):.0f} ms, "
                  f"p90 {1e3 * np.percentile(fast_b[f'cpu{st}'], 90):.0f} ms (target p90 <= 30 ms)")
        if base[st]:
            print(f"baseline re-plan from stage {'II' if st == 2 else 'III'} (bundled jobs): {len(base[st])} runs, "
                  f"median {1e3 * statistics.median(base[st]):.0f} ms, p90 {1e3 * np.percentile(base[st], 90):.0f} ms, "
                  f"cpu median {1e3 * statistics.median(base[f'cpu{st}']):.0f} ms, "
                  f"p90 {1e3 * np.percentile(base[f'cpu{st}'], 90):.0f} ms")
    proc = None
    if a.process_runs > 0:
        line, proc = process_times(root, a.process_runs, baseline=base_settings is not None)
        print(line)
    for st in (2, 3):
        if rtimes[st]:
            print(f"re-plan from stage {'II' if st == 2 else 'III'}: {len(rtimes[st])} runs, median "
                  f"{1e3 * statistics.median(rtimes[st]):.0f} ms, p90 {1e3 * np.percentile(rtimes[st], 90):.0f} ms, "
                  f"cpu median {1e3 * statistics.median(rcpus[st]):.0f} ms, p90 {1e3 * np.percentile(rcpus[st], 90):.0f} ms "
                  f"(target p90 <= 30 ms)")
    print()
    print("targets (issue 13 item 5; CPU seconds of this process, bundled jobs; fast path | baseline | target):")
    rows = []
    if bundled_t:
        c = [x[1] for x in bundled_t]
        rows.append(("whole plan, median / max", f"{statistics.median(c):.3f} / {max(c):.3f} s",
                     f"{statistics.median(base['plan_cpu']):.3f} / {max(base['plan_cpu']):.3f} s" if base["plan_cpu"]
                     else "-", "<= 0.3 s", max(c) <= 0.3))
    for st in (2, 3):
        v = fast_b[f"cpu{st}"]
        if v:
            bv = base[f"cpu{st}"]
            rows.append((f"re-plan from stage {'II' if st == 2 else 'III'}, median / p90",
                         f"{1e3 * statistics.median(v):.0f} / {1e3 * np.percentile(v, 90):.0f} ms",
                         f"{1e3 * statistics.median(bv):.0f} / {1e3 * np.percentile(bv, 90):.0f} ms" if bv else "-",
                         "p90 <= 30 ms", np.percentile(v, 90) <= 0.030))
    if proc and proc["cache"]:
        rows.append(("`dlo-cell plan` process, median", f"{statistics.median(proc['cache']):.2f} s",
                     f"{statistics.median(proc['off']):.2f} s (cache off; imports {statistics.median(proc['imports']):.2f} s)"
                     if proc["off"] else "-", "<= 1.5 s", statistics.median(proc["cache"]) <= 1.5))
    for what, f, b, t, ok in rows:
        print(f"  {what:38s} {f:>18s} | {b:>40s} | {t:12s} {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
