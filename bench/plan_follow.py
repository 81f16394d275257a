"""Open-loop ceiling of the placement: the planner's path driven straight into the simulated strip.

    .venv/bin/python bench/plan_follow.py [--n 50] [--seed 0] [--config config/mock.yaml]

The same randomised jobs and model errors as ``bench/campaign.py`` (four food profiles, random
targets, directions and start poses, model errors drawn within ``sim.bounds``), planned as the
cell plans (LOAD's measured length, with a measurement error, less its press margin; the
release compensation), but no arm, camera or perception: the simulated strip hangs straight
below the vertical gripper as the transport leaves it, is lowered onto the stage I touch, the
gripper poses of the planned stage II/III nodes move its clamp (4 sub-steps per node), and the
fingers open. What fails here fails because of the plan and the physics, not the closed loop:
the campaign's success rate cannot exceed this.
Printed figures only; nothing is asserted.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def load_check(job, model_error, recovery, measure_error: float):
    """The cell's LOAD step (cell.runtime.planned_job_for_length) with vision's length error."""
    from cell.runtime import planned_job_for_length
    from drivers.sim.strip import SimStrip
    true_Lf = SimStrip(job.dlo, job.surface, model_error).Lf
    return planned_job_for_length(job, true_Lf + measure_error, recovery)[0]


def follow(job, model_error, substeps: int = 4, true_job=None, compensate: bool = True):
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
    s, held = drive(job, plan, model_error, substeps, true_job=true_job, from_transport=True)
    return plan, s, held, t_plan


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default=str(ROOT / "config" / "mock.yaml"))
    ap.add_argument("--no-compensation", action="store_true", help="without the release compensation")
    ap.add_argument("--length-error", type=float, default=0.0007,
                    help="m, LOAD's vision error on the hanging length (+/- uniform; the dry run measures ~0.7 mm)")
    args = ap.parse_args(argv)

    from bench.campaign import random_job
    from cell.config import load_config
    from drivers.sim.model_error import ModelErrorBounds
    from planning.planner import PlanningError
    cfg = load_config(Path(args.config), dry_run=True)
    bounds = ModelErrorBounds.from_config(cfg.sim.bounds, "sim.bounds")
    rng = np.random.default_rng(args.seed)     # same draw order as bench/campaign.py
    print(f"{'job':34s} {'ok':3s} {'tip_mm':>7s} {'slip_mm':>7s} {'rel_mm':>7s} {'flat':>4s} {'fold':>4s} "
          f"{'goal':>5s} {'plan_s':>6s}")
    rows = []
    for i in range(args.n):
        job = random_job(rng, i)
        me = bounds.sample(rng)
        err = float(np.random.default_rng([args.seed, i]).uniform(-args.length_error, args.length_error))
        try:
            plan, s, held, t_plan = follow(load_check(job, me, cfg.recovery, err), me,
                                           true_job=job, compensate=not args.no_compensation)
        except PlanningError as e:
            rows.append(dict(ok=False, tip=math.nan, why=str(e)))
            print(f"{job.name:34s} no  planning failed: {str(e)[:80]}")
            continue
        tip = abs(s.final_placement_error(job.target.x))
        ok = tip <= 0.005 and held <= 0.001 and s.is_flat() and not s.folded()
        goal = bool(plan.meta.get("end", {}).get("goal_reached", False))
        rows.append(dict(ok=ok, tip=tip, slip=held, rel=s.release_slip, goal=goal))
        print(f"{job.name:34s} {'yes' if ok else 'no':3s} {tip * 1e3:7.2f} {held * 1e3:7.2f} "
              f"{s.release_slip * 1e3:7.2f} {'y' if s.is_flat() else 'n':>4s} {'y' if s.folded() else 'n':>4s} "
              f"{'y' if goal else 'n':>5s} {t_plan:6.2f}")
        sys.stdout.flush()
    ok = sum(r["ok"] for r in rows)
    tips = np.array([r["tip"] for r in rows if math.isfinite(r["tip"])])
    print()
    print(f"open loop: {ok}/{len(rows)} = {100 * ok / max(1, len(rows)):.0f} % within 5 mm, slip <= 1 mm, flat, "
          f"no fold")
    if tips.size:
        print(f"tip error: median {np.median(tips) * 1e3:.2f} mm, p95 {np.percentile(tips, 95) * 1e3:.2f} mm, "
              f"max {tips.max() * 1e3:.2f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
