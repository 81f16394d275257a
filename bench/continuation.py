"""Does the strip take the planned bow? Every bundled job's stage II against rest curvatures.

    .venv/bin/python bench/continuation.py [--curls -0.3 -0.1 0 0.1 0.3] [--engine rod|mujoco]
                                          [--jobs config/jobs/*.yaml] [--mirror] [--turn] [--bow-mm 1.0] [--no-aim]
                                          [--handover-deg D]

Each job is planned as the cell plans it (LOAD's hanging length less the press margin, the
touch lift; a curled row aimed for its curl as the cell aims it, unless ``--no-aim``), then its
gripper poses are driven into a strip with each natural curl (gravity on, the nominal strip otherwise) by planning/continuation.py: the largest shape deviation from the
planned stage II shapes (mm) and the tip's slide while held (mm). ``--mirror``: as the cell does
with the curl LOAD measures (cell/curl.py): a curl that disagrees with the plan's bow is seen
mirrored (the wrist turned by pi). The curl 0 row has an initial bow of either sign (``--bow-mm``).
``--turn``: as the cell's recovery does with a strip that picks the other bow at the touch
(cell/runtime.py ``_unpress``): a case that bows the other way before its tip slides is run
again mirrored; ``turned`` says whether that kept the bow (planning/continuation.py ``turn``).
``--handover-deg``: plan with that extra friction margin at the stage II -> III hand-over
(planning/constraints.Tolerances.handover_friction_margin; 0 = the plans before it). The slide
columns are the held slip (the rod's slip_total, what the campaign grades) through stage II, or
II and III with ``--stage3``; ``to_wrong`` up to the node where the strip bowed the other way (where
the cell sees it and lifts; the turn is tried when that is within the non-slip tolerance). Printed figures only; the judge is the engine named.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def cell_plan(job, curl: float = 0.0, handover_deg: float | None = None):
    """(planned job, plan) as the cell's LOAD and PLAN make them for the nominal strip; for a strip
    of ``curl`` (rad, as LOAD measured it) aimed as the cell aims it: the job moved by the hanging
    tip's offset (cell/curl.touch_shifted) and the touch made for that tip (PlannerSettings.
    touch_offset, cell/runtime.py ``_touch_aim``), where the offset is one LOAD acts on."""
    import dataclasses

    from cell import curl as C
    from cell.config import RecoveryConfig
    from cell.runtime import planned_job_for_length
    from planning.planner import Planner, PlannerSettings
    rc = RecoveryConfig()
    pj, _ = planned_job_for_length(job, job.dlo.free_length, rc)
    settings = PlannerSettings(touch_lift=rc.touch_lift(pj.dlo.free_length))
    if handover_deg is not None:
        import math
        settings = dataclasses.replace(settings, tol=dataclasses.replace(
            settings.tol, handover_friction_margin=math.radians(handover_deg)))
    dx, dz = C.hang_offset(job.dlo, job.surface, curl) if curl else (0.0, 0.0)
    if abs(dx) >= C.TOUCH_SHIFT_MIN:
        pj = C.touch_shifted(pj, dx)
        settings = dataclasses.replace(settings, touch_offset=(dx, dz))
    return pj, Planner(pj, settings=settings).plan()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--curls", type=float, nargs="+", default=[-0.3, -0.1, 0.0, 0.1, 0.3])
    ap.add_argument("--engine", default="rod")
    ap.add_argument("--jobs", nargs="+", default=sorted(str(p) for p in (ROOT / "config" / "jobs").glob("*.yaml")))
    ap.add_argument("--mirror", action="store_true", help="mirror a curl that disagrees with the plan's bow")
    ap.add_argument("--stage3", action="store_true", help="compare the stage III shapes too")
    ap.add_argument("--turn", action="store_true", help="re-run a wrong bow mirrored (the cell's wrist turn)")
    ap.add_argument("--bow-mm", type=float, default=1.0, help="the straight rows' initial bow, mm")
    ap.add_argument("--no-aim", action="store_true",
                    help="plan every row as for a straight strip (the cell aims the touch for a measured curl)")
    ap.add_argument("--handover-deg", type=float, default=None,
                    help="extra friction margin at the stage II -> III hand-over (default: the planner's)")
    args = ap.parse_args(argv)
    from planning import continuation as cont
    from planning.job import load_job
    print(f"judge: {args.engine}; {'mirrored to agree' if args.mirror else 'as drawn'}")
    print(f"{'job':16s} {'bow':>3s} {'curl':>18s} {'touch_mm':>8s} {'err_mm':>7s} {'slide_mm':>8s} {'to_wrong':>8s} {'wrong_at':>8s} "
          f"{'bow_ok':>6s} {'turned':>6s} {'s':>5s}")
    for path in args.jobs:
        job = load_job(Path(path))
        pj0, plan0 = cell_plan(job, handover_deg=args.handover_deg)
        bow = cont.planned_bow(plan0)
        for curl in args.curls:
            b = args.bow_mm * 1e-3
            cases = [cont.Case(f"{curl:+.2f}", curl)] if curl else [cont.Case(f"bow {b * 1e3:+.2f} mm", 0.0, b),
                                                                    cont.Case(f"bow {-b * 1e3:+.2f} mm", 0.0, -b)]
            for c in cases:
                if args.mirror and c.rest_curvature * bow < 0:
                    c = cont.mirrored(c)
                t0 = time.perf_counter()
                # a curl LOAD measured (the cell then aims the touch for it) or, --no-aim, the plan as for a straight strip
                pj, plan = (cell_plan(job, c.rest_curvature, args.handover_deg) if c.rest_curvature and not args.no_aim else (pj0, plan0))
                r = cont.check(pj, plan, [c], turn=args.turn, engine=args.engine, true_job=job,
                               stage3=args.stage3).results[0]
                turned = "-" if r.after_turn is None else "y" if r.turn_ok else "n"
                print(f"{job.name:16s} {bow:+3d} {c.label:>18s} {r.touch_offset * 1e3:8.1f} {r.max_error * 1e3:7.1f} "
                      f"{r.slide * 1e3:8.1f} {r.slide_seen * 1e3:8.1f} {r.wrong_bow:8d} {'y' if r.branch_ok else 'n':>6s} {turned:>6s} "
                      f"{time.perf_counter() - t0:5.2f}")
                sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
