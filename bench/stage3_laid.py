"""Stage III's end judged by the strip engines: how much of each bundled plan's strip lies on the
tray before the fingers open, and how it lies after.

    .venv/bin/python bench/stage3_laid.py [--jobs config/jobs/default.yaml ...] [--engines rod mujoco]
        [--tol 0.001] [--bow-agree 0.001]
    .venv/bin/python bench/stage3_laid.py --ceiling-only [--clearance 0.006] [--force-scale 100]

Each job is planned and driven open loop node by node as bench/cross_validate.py does (its
``drive``, the fingers kept closed), then per engine: the free part's nodes within ``--tol`` (plus the imposed bow) of
the tray before opening (the laid fraction the issue asks for, against the plan's meta.end.laid_fraction),
the plan's finger height, the tip's slide while held; then the fingers open and the strip's tip
error, flat, folded. Beside them the closed-finger ceiling of planning/release_reach.py (the most
any closed-finger state could lay with the fingers in the goal band) and the constraints that bind
there. Nothing is tuned here; MuJoCo is the independent judge. ``--ceiling-only`` prints only the
ceiling, for the jobs with another clearance (m) and/or their contact force limit scaled: what a
lower release height or another force bound would buy, before anything is planned with it.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", nargs="*", default=sorted(str(p) for p in (ROOT / "config" / "jobs").glob("*.yaml")))
    ap.add_argument("--engines", nargs="*", default=["rod", "mujoco"])
    ap.add_argument("--tol", type=float, default=1e-3, help="m: a node within this of the tray is laid")
    ap.add_argument("--bow-agree", type=float, default=1e-3, metavar="B",
                    help="m: stress-free out-of-straightness the plan's way (bench/cross_validate.py)")
    ap.add_argument("--ceiling-only", action="store_true")
    ap.add_argument("--clearance", type=float, default=None, help="m (with --ceiling-only)")
    ap.add_argument("--force-scale", type=float, default=1.0, help="x the contact force limit (with --ceiling-only)")
    args = ap.parse_args(argv)
    if args.ceiling_only:
        return ceilings(args)
    from bench.cross_validate import drive, plan_job, planned_bow_sign
    from drivers.sim.model_error import ModelError
    from planning import release_reach
    from planning.job import load_job
    from planning.planner import Planner
    rows = []
    for path in args.jobs:
        job = load_job(path)
        plan = plan_job(job)
        end = plan.meta["end"]
        pl = Planner(job)
        pl.plan()
        band = job.clearance + pl.settings.goal_tol * job.dlo.length
        reach = release_reach.ceiling(pl.setup, pl.settings.tol, pl.tcp_offset, band,
                                      start=end["laid_length_m"] - 0.01 * pl.setup.L_f)
        me = ModelError(initial_bow=planned_bow_sign(plan) * abs(args.bow_agree))
        print(f"== {job.name}: plan lays {end['laid_fraction'] * 100:.1f} % of L_f, fingers "
              f"{end['finger_height_m'] * 1e3:.1f} mm (clearance {job.clearance * 1e3:.0f} mm), contact force "
              f"{end['max_contact_force_N']:.1f} N (limit {end['contact_force_limit_N']:.1f} N from "
              f"{end['contact_force_source']}; crush force {end.get('crush_force_N') or math.nan:.1f} N); "
              f"closed-finger ceiling {reach.laid_fraction * 100:.1f} %, blocked at "
              f"{reach.blocked_at_m / pl.setup.L_f * 100:.1f} % by {', '.join(reach.binding) or '-'}", flush=True)
        for e in args.engines:
            _, strip, held, wall = drive(e, job, plan, me, 2, every=10 ** 6, release=False)
            # within the tolerance plus the imposed stress-free bow, as cell/world.py judges it: a
            # stiff mock-up (default's EI 0.08) lies with that bow on the tray, its weight does not
            # flatten it
            tol = args.tol + abs(me.initial_bow)
            h = strip.nodes()[:strip.N + 1, 1] - strip.h
            before = float(np.mean(h <= tol))
            strip.release()
            r = {"job": job.name, "engine": e, "before": before, "plan": end["laid_fraction"],
                 "fingers_mm": end["finger_height_m"] * 1e3, "slip_held_mm": held * 1e3,
                 "tip_mm": strip.tip_offset(job.target.x) * 1e3, "flat": bool(strip.is_flat(tol)),
                 "folded": bool(strip.folded()), "after": float(np.mean(strip.nodes()[:strip.N + 1, 1] - strip.h
                                                                      <= tol)), "wall_s": wall}
            rows.append(r)
            print(f"   [{e}] on the tray before opening {before * 100:.0f} % of the free nodes, held slide "
                  f"{r['slip_held_mm']:.2f} mm; after: {r['after'] * 100:.0f} %, tip {r['tip_mm']:+.1f} mm, flat "
                  f"{r['flat']}, folded {r['folded']} (wall {wall:.0f} s)", flush=True)
    print("\njob            engine  plan %  before %  after %  fingers mm  slide mm  tip mm  flat  folded")
    for r in rows:
        print(f"{r['job']:14s} {r['engine']:7s} {r['plan'] * 100:6.1f} {r['before'] * 100:8.0f} {r['after'] * 100:8.0f} "
              f"{r['fingers_mm']:10.1f} {r['slip_held_mm']:9.2f} {r['tip_mm']:+7.1f}  {r['flat']!s:5s} {r['folded']}")
    return 0


def ceilings(args) -> int:
    import dataclasses
    from planning import release_reach
    from planning.job import load_job
    from planning.planner import Planner
    from planning.stages import Setup
    for path in args.jobs:
        job = load_job(path)
        pl = Planner(job)
        end = pl.plan().meta["end"]
        dlo = dataclasses.replace(job.dlo, max_contact_force=job.dlo.contact_force_limit * args.force_scale)
        job2 = dataclasses.replace(job, dlo=dlo, clearance=job.clearance if args.clearance is None else args.clearance)
        setup = Setup(job2, pl.geometry)
        for name, band in (("goal band", job2.clearance + pl.settings.goal_tol * job.dlo.length),
                           ("clearance + 5 mm", job2.clearance + 0.005)):
            r = release_reach.ceiling(setup, pl.settings.tol, pl.tcp_offset, band, step=0.005,
                                      start=end["laid_length_m"] - 0.04 * setup.L_f)
            print(f"{job.name:14s} clearance {job2.clearance * 1e3:4.1f} mm, force limit {dlo.contact_force_limit:7.1f} N, "
                  f"fingers <= {name}: ceiling {r.laid_fraction * 100:5.1f} % (plan {end['laid_fraction'] * 100:.1f} %), "
                  f"fingers {r.finger_height_m * 1e3:.1f} mm, tangent at the fingers {math.degrees(r.gripper_phi):.0f} deg; "
                  f"blocked at {r.blocked_at_m / setup.L_f * 100:.1f} % by {', '.join(r.binding) or '-'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
