"""`dlo-cell plan JOB.yaml [--json PLAN.json] [--plot PLAN.png]`: plan a placement job offline.

Prints a one-screen summary (nodes per stage, planning time, the smallest
constraint margins). Exit status: 0 planned, 1 no plan exists (the line names the
blocking constraint and where), 2 bad input.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

from planning.validate import ConfigError


def configure(parser) -> None:
    parser.add_argument("job", help="job YAML (config/jobs/*.yaml)")
    parser.add_argument("--json", metavar="PLAN.json", help="write the plan (DESIGN §6 schema)")
    parser.add_argument("--plot", metavar="PLAN.png", help="draw the planned frames and the gripper path")
    parser.add_argument("--weight", type=float, default=None,
                        help="weighted-A* factor (default 8; 1 = plain A*, slower, shorter paths)")
    parser.add_argument("--check-bow", type=float, nargs="?", const=0.3, default=None, metavar="CURL",
                        help="refuse a plan whose stage II bow a strip curled up to CURL rad (default 0.3; the "
                             "cell turns the tool to agree) or too straight to measure would not take "
                             "(planning/continuation.py)")


def _writable(path: str, what: str) -> Path:
    p = Path(path)
    if p.exists() and p.is_dir():
        raise ConfigError(f"--{what}: {p} is a directory (fix: give a file name)")
    if not p.parent.exists():
        raise ConfigError(f"--{what}: folder {p.parent} does not exist (fix: create it or choose another path)")
    return p


def summary(plan) -> str:
    m = plan.meta
    per = m.get("nodes_per_stage", {})
    mg = m.get("margins", {})
    last = plan.nodes[-1]
    lines = [
        f"job {plan.job.name}: {plan.job.dlo.name} (L = {plan.job.dlo.length:.3f} m, EI = {plan.job.dlo.EI:g} N m^2), "
        f"{plan.direction}ward, mu = {plan.job.surface.mu:g}",
        f"planned in {m.get('planning_time_s', float('nan')):.3f} s: {len(plan.nodes)} nodes "
        f"(I {per.get('1', 0)}, II {per.get('2', 0)}, III {per.get('3', 0)}), "
        f"{plan.nodes[-1].t:.1f} s of motion",
        f"search: expansions {m.get('search', {}).get('expansions')}, repairs {m.get('search', {}).get('repairs')}",
        f"end: l = {last.l:.3f} m laid of {plan.job.dlo.free_length:.3f} m, k = {last.k:.3f}, "
        f"L~ = {last.Ltilde:.3f} m, gripper ({last.gripper[0]:.3f}, {last.gripper[1]:.3f}) m "
        f"at {math.degrees(last.gripper[2]):.0f} deg",
        f"min margins: stability {mg.get('stability_m', float('nan')) * 1e3:.1f} mm, "
        f"friction {math.degrees(mg.get('friction_rad', float('nan'))):.1f} deg, "
        f"fingers {mg.get('finger_clearance_m', float('nan')) * 1e3:.1f} mm above the "
        f"{plan.job.clearance * 1e3:.0f} mm clearance, strip {mg.get('penetration_m', float('nan')) * 1e3:.2f} mm "
        f"above the tray (0 = in contact)",
    ]
    if m.get("goal"):
        lines.append(f"goal: {m['goal']}")
    end, b = m.get("end") or {}, m.get("stage_boundaries") or {}
    if "min_bend_radius_m" in end:
        lines.append(f"min bend radius {end['min_bend_radius_m'] * 1e3:.1f} mm; tip touch at node {b.get('touch')} "
                     f"(check contact before stage II starts at node {b.get('stage2_start')})")
    return "\n".join(lines)


def run(args) -> int:
    from planning.job import load_job
    from planning.planner import Planner, PlannerSettings, PlanningError

    job = load_job(args.job)
    json_path = _writable(args.json, "json") if args.json else None
    plot_path = _writable(args.plot, "plot") if args.plot else None
    settings = PlannerSettings() if args.weight is None else PlannerSettings(weight=args.weight)
    if settings.weight < 1.0 or not math.isfinite(settings.weight):
        raise ConfigError(f"--weight: must be >= 1, got {settings.weight:g}")
    try:
        plan = Planner(job, settings=settings).plan()
    except PlanningError as e:
        print(f"dlo-cell plan: no plan: {e}", file=sys.stderr)
        return 1
    print(summary(plan))
    if args.check_bow is not None:
        from cell import curl as C
        from planning import continuation as K
        if not 0.0 < args.check_bow <= 3.0 or not math.isfinite(args.check_bow):
            raise ConfigError(f"--check-bow: a curl in (0, 3] rad, got {args.check_bow:g}")
        cases = K.default_cases(bound=args.check_bow, agree=C.expected_bow(job.direction))
        try:
            rep = K.require(job, plan, cases, turn=True)     # the cell turns a strip that picks the other bow
        except PlanningError as e:
            print(f"dlo-cell plan: no plan: {e}", file=sys.stderr)
            return 1
        plan.meta["continuation"] = rep.to_json()
        print(f"bow checked in {rep.seconds:.2f} s: {rep.summary()}")
    if json_path:
        plan.save(json_path)
        print(f"wrote {json_path}")
    if plot_path:
        from planning.plot import plot_plan
        plot_plan(plan, plot_path)
        print(f"wrote {plot_path}")
    return 0
