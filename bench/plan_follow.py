"""Open-loop ceiling of the placement: the planner's path driven straight into the simulated strip.

    .venv/bin/python bench/plan_follow.py [--n 50] [--seed 0] [--config config/mock.yaml]
        [--engine rod|mujoco] [--rest-curvature A] [--friction-scale LO HI]
        [--workers N | --address HOST:PORT] [--out runs/plan_follow.jsonl] [--resume] [--compare]
        [--only I ...] [--draws per-job|sequential] [--plan-only]

The same randomised jobs and model errors as ``bench/campaign.py`` (four food profiles, random
targets, directions and start poses, model errors drawn within ``sim.bounds``, the same
``job_specs``), planned as the cell plans (LOAD's measured length, with a measurement error,
less its press margin; the release compensation), but no arm, camera or perception: the
simulated strip hangs straight below the vertical gripper as the transport leaves it, is lowered
onto the stage I touch, the gripper poses of the planned stage II/III nodes move its clamp
(4 sub-steps per node), and the fingers open. What fails here fails because of the plan and the
physics, not the closed loop: the campaign's success rate cannot exceed this. The jobs run as Ray
tasks (bench/campaign_runner.py); ``--compare`` times the sequential loop against 1 and 2 local
Ray workers in one run. ``--plan-only`` plans the jobs and drives nothing: each row names its plan
by a digest of its nodes, so two runs (other worker counts, other machines) can be compared for
the same plans. Printed figures only; nothing is asserted.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ENTRY = "bench.plan_follow:run_open_loop"
PLAN_ENTRY = "bench.plan_follow:run_plan_only"


def load_check(job, model_error, recovery, measure_error: float):
    """The cell's LOAD step (cell.runtime.planned_job_for_length) with vision's length error."""
    from cell.runtime import planned_job_for_length
    true_Lf = model_error.apply(job.dlo, job.surface)[0].free_length    # the true strip's hanging length
    return planned_job_for_length(job, true_Lf + measure_error, recovery)[0]


def follow(job, model_error, substeps: int = 4, true_job=None, compensate: bool = True, engine: str = "rod",
           on_release=None):
    """(plan, strip after release, slip while held, planning seconds), as the cell plans: with the
    release compensation (cell/release_model.py) unless ``compensate`` is off."""
    from cell.release_model import compensated_job
    from cell.release_model import follow as drive
    from planning.planner import Planner
    t0 = time.perf_counter()
    from cell.config import RecoveryConfig
    from planning.planner import PlannerSettings
    settings = PlannerSettings(touch_lift=RecoveryConfig().touch_lift(job.dlo.free_length))
    plan = Planner(job, settings=settings).plan()
    if compensate:
        moved, comp = compensated_job(job, plan)
        if comp.applied:
            plan = Planner(moved, settings=settings).plan()
    t_plan = time.perf_counter() - t0
    s, held = drive(job, plan, model_error, substeps, true_job=true_job, from_transport=True, engine=engine,
                    on_release=on_release)
    return plan, s, held, t_plan


def run_open_loop(context: dict, spec: dict) -> dict:
    """The runner's entry: one job open loop, its row."""
    from bench.campaign_runner import laid_fraction, touching_fraction
    from cell.config import RecoveryConfig
    from drivers.sim.model_error import ModelError
    from planning.job import job_from_dict
    from planning.planner import PlanningError
    job = job_from_dict(spec["job"], spec["name"])
    me = ModelError(**spec["model_error"])
    laid = []
    planned = load_check(job, me, RecoveryConfig(**context["recovery"]), spec["length_error"])
    base = {"engine": context["engine"], "model_error": spec["model_error"], "length_error": spec["length_error"]}
    try:
        plan, s, held, t_plan = follow(planned, me, true_job=job, compensate=context["compensate"],
                                       engine=context["engine"],
                                       on_release=lambda st: laid.append((laid_fraction(st), touching_fraction(st),
                                                                          st.tip_offset(job.target.x))))
    except PlanningError as e:
        return {"ok": False, "success": False, "state": "NO_PLAN", "tip": math.nan, "why": str(e), **base}
    signed = float(s.tip_offset(job.target.x))
    tip = abs(signed)
    at_release = float(laid[0][2]) if laid else math.nan
    ok = tip <= 0.005 and held <= 0.001 and s.is_flat() and not s.folded()
    end = plan.meta.get("end", {})
    return {"ok": bool(ok), "success": bool(ok), "state": "PLACED" if ok else "MISSED", "tip": tip,
            "slip": float(held), "rel": float(s.release_slip),
            # the tip's signed offset from the target as the fingers open and how far the release moved it
            # (the rod's overdamped lay-down and MuJoCo's springback part there)
            "tip_signed": signed, "tip_at_release": at_release, "release_shift": signed - at_release,
            "flat": bool(s.is_flat()), "fold": bool(s.folded()),
            "goal": bool(end.get("goal_reached", False)), "plan_s": t_plan,
            "laid_fraction": laid[0][0] if laid else math.nan, "touching_fraction": laid[0][1] if laid else math.nan,
            "planned_laid_fraction": float(end.get("laid_length_m", math.nan)) / planned.dlo.free_length,
            **base}


def plan_digest(plan) -> str:
    """sha256 of the plan's nodes as the plan JSON writes them: equal digests, the same plan to the bit."""
    import hashlib
    import json
    return hashlib.sha256(json.dumps([n.to_json() for n in plan.nodes], sort_keys=True).encode()).hexdigest()


def run_plan_only(context: dict, spec: dict) -> dict:
    """The runner's entry for ``--plan-only``: the job planned as ``run_open_loop`` plans it (LOAD's
    length, the release compensation), no physics; its row says which plan (``digest``) the search
    found and how far it searched, so runs on other worker counts or machines can be compared."""
    from cell.config import RecoveryConfig
    from cell.release_model import compensated_job
    from drivers.sim.model_error import ModelError
    from planning.job import job_from_dict
    from planning.planner import Planner, PlannerSettings, PlanningError
    job = job_from_dict(spec["job"], spec["name"])
    planned = load_check(job, ModelError(**spec["model_error"]), RecoveryConfig(**context["recovery"]),
                         spec["length_error"])
    settings = PlannerSettings(touch_lift=RecoveryConfig().touch_lift(planned.dlo.free_length))
    base = {"engine": None, "model_error": spec["model_error"], "length_error": spec["length_error"]}
    t0 = time.perf_counter()
    try:
        plan = Planner(planned, settings=settings).plan()
        if context["compensate"]:
            moved, comp = compensated_job(planned, plan)
            if comp.applied:
                plan = Planner(moved, settings=settings).plan()
    except PlanningError as e:
        return {"ok": False, "success": False, "state": "NO_PLAN", "tip": math.nan, "why": str(e), **base}
    search = plan.meta.get("search", {})
    end = plan.meta.get("end", {})
    return {"ok": True, "success": True, "state": "PLANNED", "digest": plan_digest(plan), "nodes": len(plan.nodes),
            "expansions": search.get("expansions"), "cut_by_time": search.get("cut_by_time", []),
            "goal": bool(end.get("goal_reached", False)), "plan_s": time.perf_counter() - t0,
            "planned_laid_fraction": float(end.get("laid_length_m", math.nan)) / planned.dlo.free_length, **base}


HEADER = (f"{'#':>4s} {'job':34s} {'ok':3s} {'tip_mm':>7s} {'slip_mm':>7s} {'rel_mm':>7s} {'flat':>4s} {'fold':>4s} "
          f"{'goal':>5s} {'laid':>5s} {'k0':>6s} {'plan_s':>6s} {'shift_mm':>8s}")


def print_row(r: dict) -> None:
    k0 = (r.get("model_error") or {}).get("rest_curvature", 0.0)
    if r.get("state") == "CRASH":
        print(f"{r['index']:4d} {r['job']:34s} CRASH {r.get('infra_error') or r.get('reason')}")
    elif r.get("state") == "PLANNED":
        print(f"{r['index']:4d} {r['job']:34s} planned {r['nodes']} nodes, laid {r['planned_laid_fraction']:.2f}, "
              f"expansions {r['expansions']}, plan {r['digest'][:12]}{' CUT BY TIME' if r['cut_by_time'] else ''} "
              f"{r['plan_s']:6.2f} s")
    elif r.get("state") == "NO_PLAN":
        print(f"{r['index']:4d} {r['job']:34s} no  planning failed: {str(r['why'])[:80]}")
    else:
        print(f"{r['index']:4d} {r['job']:34s} {'yes' if r['ok'] else 'no':3s} {r['tip'] * 1e3:7.2f} "
              f"{r['slip'] * 1e3:7.2f} {r['rel'] * 1e3:7.2f} {'y' if r['flat'] else 'n':>4s} "
              f"{'y' if r['fold'] else 'n':>4s} {'y' if r['goal'] else 'n':>5s} {r['laid_fraction']:5.2f} "
              f"{k0:+6.2f} {r['plan_s']:6.2f} {r.get('release_shift', math.nan) * 1e3:+8.2f}")
    sys.stdout.flush()


def summarise(rows: list[dict]) -> dict:
    ok = sum(bool(r.get("ok")) for r in rows)
    tips = np.array([r["tip"] for r in rows if isinstance(r.get("tip"), (int, float)) and math.isfinite(r["tip"])])
    laid = np.array([r["laid_fraction"] for r in rows if isinstance(r.get("laid_fraction"), (int, float))
                     and math.isfinite(r["laid_fraction"])])
    by_sign = {}
    for name, pick in (("k0<0", lambda k: k < 0), ("k0=0", lambda k: k == 0), ("k0>0", lambda k: k > 0)):
        sel = [r for r in rows if pick((r.get("model_error") or {}).get("rest_curvature", 0.0))]
        if sel:
            by_sign[name] = [sum(bool(r.get("ok")) for r in sel), len(sel)]
    return {"jobs": len(rows), "ok": ok, "by_rest_curvature_sign": by_sign,
            "no_plan": sum(r.get("state") == "NO_PLAN" for r in rows),
            "crash": sum(r.get("state") == "CRASH" for r in rows),
            "tip_median_mm": float(np.median(tips) * 1e3) if tips.size else None,
            "tip_p95_mm": float(np.percentile(tips, 95) * 1e3) if tips.size else None,
            "tip_max_mm": float(tips.max() * 1e3) if tips.size else None,
            "laid_fraction_median": float(np.median(laid)) if laid.size else None,
            "laid_fraction_min": float(laid.min()) if laid.size else None,
            "laid_fraction_ge_90": int(np.sum(laid >= 0.9)), "laid_fraction_n": int(laid.size)}


def print_summary(s: dict) -> None:
    print(f"open loop: {s['ok']}/{s['jobs']} = {100 * s['ok'] / max(1, s['jobs']):.0f} % within 5 mm, "
          f"slip <= 1 mm, flat, no fold (no plan {s['no_plan']}, crashed {s['crash']}); "
          f"by rest-curvature sign {s['by_rest_curvature_sign']}")
    if s["tip_median_mm"] is not None:
        print(f"tip error: median {s['tip_median_mm']:.2f} mm, p95 {s['tip_p95_mm']:.2f} mm, max {s['tip_max_mm']:.2f} mm")
    if s["laid_fraction_n"]:
        print(f"laid fraction at release: median {s['laid_fraction_median']:.2f}, min {s['laid_fraction_min']:.2f}, "
              f">= 0.9 in {s['laid_fraction_ge_90']}/{s['laid_fraction_n']}")


def main(argv=None) -> int:
    from bench import campaign_runner as cr
    from planning.validate import ConfigError
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default=str(ROOT / "config" / "mock.yaml"))
    ap.add_argument("--no-compensation", action="store_true", help="without the release compensation")
    ap.add_argument("--plan-only", action="store_true",
                    help="plan the jobs only (no physics): each row names its plan by a digest, to compare runs")
    ap.add_argument("--length-error", type=float, default=0.0007,
                    help="m, LOAD's vision error on the hanging length (+/- uniform; the dry run measures ~0.7 mm)")
    cr.add_arguments(ap, str(ROOT / "runs" / "plan_follow.jsonl"))
    args = ap.parse_args(argv)
    try:
        return _main(args, cr)
    except ConfigError as e:
        print(f"plan_follow: error: {e}", file=sys.stderr)
        return 2


def _main(args, cr) -> int:
    from bench.campaign import job_specs
    from cell.config import load_config
    from drivers.sim.model_error import ModelErrorBounds
    from planning.validate import ConfigError
    cr.validate_run_options(args)
    if not (math.isfinite(args.length_error) and args.length_error >= 0):
        raise ConfigError(f"--length-error: must be >= 0 m, got {args.length_error:g}")
    workers, note = cr.resolve_workers(args)
    cfg = load_config(Path(args.config), dry_run=True)
    if cfg.sim is None:
        raise ConfigError(f"{Path(args.config).name}: sim: the config has no sim section (model error bounds) "
                          "(fix: a mock config with sim.bounds, e.g. config/mock.yaml)")
    bdoc = cr.bounds_doc(cfg.sim.bounds, args)
    bounds = ModelErrorBounds.from_config(bdoc, "sim.bounds")
    specs = job_specs(args.seed, args.n, bounds, args.draws, args.only)
    for sp in specs:    # LOAD's length error: its own stream of (seed, index), as before
        sp["length_error"] = float(np.random.default_rng([args.seed, sp["index"]])
                                   .uniform(-args.length_error, args.length_error))
    context = {"recovery": dataclasses.asdict(cfg.recovery), "engine": args.engine,
               "compensate": not args.no_compensation}
    entry = PLAN_ENTRY if args.plan_only else ENTRY
    identity = {"script": "plan_follow" + (" --plan-only" if args.plan_only else ""), "seed": args.seed, "draws": args.draws, "bounds": bdoc,
                "engine": args.engine, "compensate": not args.no_compensation, "length_error": args.length_error,
                "recovery": context["recovery"]}
    out = Path(args.out)
    if note:
        print(f"plan_follow: {note}", file=sys.stderr)
    print(HEADER)
    if args.compare:
        stats = cr.compare(entry, context, specs, out, identity, on_row=print_row)[0]
    else:
        print(f"--- {len(specs)} jobs, " + (f"Ray cluster {args.address}" if args.address else
                                           f"{workers} local Ray workers" if workers else "sequential"))
        stats = cr.run_jobs(entry, context, specs, workers=workers, address=args.address, out=out,
                            identity=identity, resume=args.resume, on_row=print_row)
        if stats.ran < len(specs):
            print(f"(resumed: {len(specs) - stats.ran} jobs from {out})")
    s = summarise(stats.rows)
    print()
    print_summary(s)
    print(f"wall: {stats.total_s:.1f} s ({stats.mode}, {stats.ran} jobs run; Ray start-up {stats.startup_s:.1f} s)")
    print(f"summary: {cr.write_summary(out, args, identity, s, stats)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
