"""Cross-validation of the two strip engines: each bundled plan driven open loop into the rod and the
MuJoCo cable, node by node.

    .venv/bin/python bench/cross_validate.py [--jobs config/jobs/default.yaml ...] [--every 1]
        [--substeps 2] [--rest-curvature 0.0 | --curl-agree A] [--bow-agree B] [--gravity 1.0] [--json OUT.json]
        [--mj-timestep DT] [--mj-contact K B] [--nodes N]

Each job is planned as bench/plan_follow.py plans it (planning.planner.Planner with the cell's touch
lift), then, in each engine, the strip hangs straight below the transport's last pose, the gripper
poses of the stage II/III nodes move its clamp (``--substeps`` per node) and the fingers open. Per
node it prints the shape distance between the engines and from each engine to the plan (max over
the free part, mm, shapes compared at equal arclength), the tip's slide since the touch (mm: its
contact point's, so MuJoCo's contact sphere rolling as the tip turns is not counted), and at
stage II nodes the bow: the signed distance of the mid-strip from the tip-gripper chord (mm, + to
the chord's left). After the release: tip error, flat, folded. Nothing is tuned to agree and
nothing is asserted: a disagreement is a finding (DESIGN §5: the touch is a pitchfork).

``--curl-agree A`` gives each job's strip a rest curvature of magnitude A with the sign that bows it
the plan's way (a positive curl bows a hanging strip right of its chord), as the cell leaves it
after LOAD measured the curl and turned the wrist where it opposed (cell/curl.py): the bow is then
decided by the strip, not by sub-millimetre imperfections at the touch. ``--bow-agree B`` (m)
instead gives it a stress-free out-of-straightness (model_error.initial_bow) of B the plan's way:
the same imperfection for both engines with hardly any change of the shapes. Without it (a perfectly
straight strip) the bow at the first pressed node is a pitchfork that each engine resolves by its
own imperfections (mujoco_strip's module doc).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ENGINES = ("rod", "mujoco")


def plan_job(job):
    from cell.config import RecoveryConfig
    from planning.planner import Planner, PlannerSettings
    settings = PlannerSettings(touch_lift=RecoveryConfig().touch_lift(job.dlo.free_length))
    return Planner(job, settings=settings).plan()


def resample(shape_xy, s, s_new):
    """(len(s_new), 2) positions of a polyline sampled at arclengths ``s``, at ``s_new``."""
    p = np.asarray(shape_xy, dtype=float)
    return np.column_stack([np.interp(s_new, s, p[:, 0]), np.interp(s_new, s, p[:, 1])])


def bow(xy) -> float:
    """Signed distance (m) of the middle sample from the first-to-last chord, + to its left."""
    a, b, m = xy[0], xy[-1], xy[len(xy) // 2]
    c = b - a
    n = math.hypot(*c)
    return float((c[0] * (m[1] - a[1]) - c[1] * (m[0] - a[0])) / max(n, 1e-12))


def drive(engine, job, plan, model_error, substeps, every=1, max_nodes=None, engine_kw=None, release=True):
    """Drive the plan into a strip of ``engine``: per recorded node (index, stage, free-part shape
    at 101 arclengths, tip x), the strip after release and the wall seconds."""
    from drivers.sim.engine import make_strip
    strip = make_strip(engine, job.dlo, job.surface, model_error, **((engine_kw or {}).get(engine, {})))
    nodes = [n for n in plan.nodes if n.stage >= 2][:max_nodes]
    touch = [n for n in plan.nodes if n.stage == 1]
    g0 = np.asarray((touch[-1] if touch else nodes[0]).gripper, dtype=float)
    t0 = time.perf_counter()
    strip.reset(g0)
    s101 = np.linspace(0.0, strip.Lf, 101)
    out, prev = [], g0
    for i, n in enumerate(nodes):
        g = np.asarray(n.gripper, dtype=float)
        for f in np.linspace(0.0, 1.0, substeps + 1)[1:]:
            strip.update(prev + f * (g - prev))
        prev = g
        if i % every == 0 or i == len(nodes) - 1:
            sh = strip.shape()
            # the tip's slide is its contact point's: the MuJoCo node is a contact sphere's centre,
            # which rolls r da as the tip turns on the tray without slipping (mujoco_strip's doc)
            cx = float(strip.contact_x()[0]) if hasattr(strip, "contact_x") else float(sh[0, 0])
            out.append({"node": i, "stage": int(n.stage), "xy": resample(sh[:, :2], strip.s, s101),
                        "tip_x": float(sh[0, 0]), "tip_contact_x": cx, "slip": float(strip.slip_total)})
    held_slip = float(strip.slip_total)
    cm = np.asarray(strip.contact_mask[: strip.N + 1], dtype=bool)
    # what the fingers let go of: the bending energy stored in the strip and how much of it lies on the tray
    strip.pre_release = {"bending_energy_mJ": float(strip.bending_energy()) * 1e3,
                         "on_tray_fraction": float(np.mean(cm))}
    if release:
        strip.release()
    return out, strip, held_slip, time.perf_counter() - t0


def cross_validate(job, model_error, substeps=2, every=1, engines=ENGINES, max_nodes=None, plan=None,
                   engine_kw=None, release=True):
    """(plan, per-node rows, after-release summary per engine); ``max_nodes``: only the first stage
    II/III nodes (then the release outcome is that of a strip let go mid-plan); ``release`` False:
    the fingers stay closed and the summary is of the held strip."""
    plan = plan_job(job) if plan is None else plan
    nodes = [n for n in plan.nodes if n.stage >= 2]
    runs = {e: drive(e, job, plan, model_error, substeps, every, max_nodes, engine_kw, release) for e in engines}
    rows = []
    first = {e: runs[e][0][0]["tip_contact_x"] for e in engines}
    for k, rec in enumerate(runs[engines[0]][0]):
        i = rec["node"]
        planned = np.asarray(nodes[i].shape, dtype=float)[:, :2]
        row = {"node": i, "stage": rec["stage"], "bow_plan_mm": bow(planned) * 1e3}
        xy = {e: runs[e][0][k]["xy"] for e in engines}
        for e in engines:
            row[f"to_plan_{e}_mm"] = float(np.max(np.linalg.norm(xy[e] - planned, axis=1))) * 1e3
            row[f"slide_{e}_mm"] = abs(runs[e][0][k]["tip_contact_x"] - first[e]) * 1e3
            row[f"bow_{e}_mm"] = bow(xy[e]) * 1e3
        if len(engines) == 2:
            row["between_mm"] = float(np.max(np.linalg.norm(xy[engines[0]] - xy[engines[1]], axis=1))) * 1e3
        rows.append(row)
    after = {}
    for e in engines:
        _, strip, held, wall = runs[e]
        after[e] = {"tip_error_mm": strip.tip_offset(job.target.x) * 1e3, "flat": bool(strip.is_flat()),
                    "folded": bool(strip.folded()), "slip_held_mm": held * 1e3, "wall_s": wall,
                    "release_slip_mm": float(strip.release_slip) * 1e3, **strip.pre_release}
        if hasattr(strip, "cost"):
            c = strip.cost
            sim_s = c.steps * strip.timestep
            after[e].update(steps=c.steps, sim_s=sim_s, wall_per_sim_s=c.wall / max(sim_s, 1e-9),
                            cpu_per_sim_s=getattr(c, "cpu", float("nan")) / max(sim_s, 1e-9), unsettled=c.unsettled)
    return plan, rows, after


def planned_bow_sign(plan) -> float:
    """+1 where the plan bows its stage II strip left of the tip-gripper chord, -1 right (last stage II node)."""
    st2 = [n for n in plan.nodes if n.stage == 2]
    return float(np.sign(bow(np.asarray(st2[-1].shape, dtype=float)[:, :2])))


def agreeing_curl(plan, magnitude: float) -> float:
    """Rest curvature (rad) of ``magnitude`` whose sign bows the strip the plan's way: a positive curl
    turns the strip counter-clockwise from tip to end, so it hangs bowed right of its chord."""
    return -planned_bow_sign(plan) * abs(float(magnitude))


def summary(rows, after) -> dict:
    """One line of the cross-validation table: worst shape distances and slides, bow agreement."""
    st2 = [r for r in rows if r["stage"] == 2]
    out = {"nodes": len(rows), "between_max_mm": max(r["between_mm"] for r in rows),
           "between_st2_max_mm": max((r["between_mm"] for r in st2), default=float("nan")),
           "bow_agree_st2": int(sum(np.sign(r["bow_rod_mm"]) == np.sign(r["bow_mujoco_mm"]) for r in st2)),
           "bow_plan_st2": int(sum(np.sign(r["bow_mujoco_mm"]) == np.sign(r["bow_plan_mm"]) for r in st2)),
           "n_st2": len(st2)}
    for e in ENGINES:
        out[f"to_plan_{e}_max_mm"] = max(r[f"to_plan_{e}_mm"] for r in rows)
        out[f"slide_{e}_max_mm"] = max(r[f"slide_{e}_mm"] for r in rows)
        a = after[e]
        out[f"after_{e}"] = (f"tip {a['tip_error_mm']:+.1f} mm {'flat' if a['flat'] else 'NOT flat'}"
                             f"{' FOLDED' if a['folded'] else ''}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", nargs="*", default=sorted(str(p) for p in (ROOT / "config" / "jobs").glob("*.yaml")))
    ap.add_argument("--every", type=int, default=1, help="record every n-th stage II/III node")
    ap.add_argument("--substeps", type=int, default=2)
    ap.add_argument("--nodes", type=int, default=None, help="only the first n stage II/III nodes")
    ap.add_argument("--rest-curvature", type=float, default=0.0, help="rad over the length (model_error)")
    ap.add_argument("--curl-agree", type=float, default=None, metavar="A",
                    help="rad: each job's rest curvature of magnitude A, signed to bow the plan's way")
    ap.add_argument("--bow-agree", type=float, default=0.0, metavar="B",
                    help="m: each job's initial bow (stress-free out-of-straightness) of B, signed the plan's way")
    ap.add_argument("--gravity", type=float, default=1.0, help="gravity_scale (model_error)")
    ap.add_argument("--damping-ratio", type=float, default=None, help="MujocoStrip damping_ratio (its default if unset)")
    ap.add_argument("--mj-timestep", type=float, default=None, help="s: MujocoStrip timestep (its default if unset)")
    ap.add_argument("--mj-contact", type=float, nargs=2, default=None, metavar=("K", "B"),
                    help="the MuJoCo tray's stiffness (1/s^2) and damping (1/s) (its default if unset)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from drivers.sim.model_error import ModelError
    from planning.job import load_job
    report, table = [], []
    for path in args.jobs:
        job = load_job(path)
        plan = plan_job(job)
        curl = args.rest_curvature if args.curl_agree is None else agreeing_curl(plan, args.curl_agree)
        b = planned_bow_sign(plan) * abs(args.bow_agree)     # initial_bow > 0 bows left of the chord
        me = ModelError(gravity_scale=args.gravity, rest_curvature=curl, initial_bow=b)
        mj = {} if args.damping_ratio is None else {"damping_ratio": args.damping_ratio}
        if args.mj_timestep is not None:
            mj["timestep"] = args.mj_timestep
        if args.mj_contact is not None:
            mj["contact_stiffness"], mj["contact_damping"] = args.mj_contact
        kw = {"mujoco": mj}
        _, rows, after = cross_validate(job, me, args.substeps, args.every, max_nodes=args.nodes, engine_kw=kw,
                                        plan=plan)
        print(f"\n== {job.name}  (gravity {args.gravity:g}, rest curvature {curl:+g} rad, initial bow {b * 1e3:+g} mm; "
              f"mm; bow + = left of the tip-gripper chord)")
        print(f"{'node':>4s} {'st':>2s} {'between':>7s} {'rod-plan':>8s} {'mj-plan':>7s} {'slide_rod':>9s} "
              f"{'slide_mj':>8s} {'bow_plan':>8s} {'bow_rod':>7s} {'bow_mj':>7s}")
        for r in rows:
            print(f"{r['node']:4d} {r['stage']:2d} {r['between_mm']:7.1f} {r['to_plan_rod_mm']:8.1f} "
                  f"{r['to_plan_mujoco_mm']:7.1f} {r['slide_rod_mm']:9.2f} {r['slide_mujoco_mm']:8.2f} "
                  f"{r['bow_plan_mm']:8.1f} {r['bow_rod_mm']:7.1f} {r['bow_mujoco_mm']:7.1f}")
        st2 = [r for r in rows if r["stage"] == 2]
        same = sum(np.sign(r["bow_rod_mm"]) == np.sign(r["bow_mujoco_mm"]) for r in st2)
        print(f"stage II bow sign agrees at {same}/{len(st2)} nodes; max between {max(r['between_mm'] for r in rows):.1f} mm")
        for e, a in after.items():
            extra = (f", {a['sim_s']:.1f} s simulated in {a['steps']} steps, {a['wall_per_sim_s']:.2f} s wall per "
                     f"simulated s ({a['cpu_per_sim_s']:.2f} s of CPU), {a['unsettled']} unsettled updates" if "steps" in a else "")
            print(f"after release [{e}]: tip {a['tip_error_mm']:+.1f} mm, flat {a['flat']}, folded {a['folded']}, "
                  f"slip while held {a['slip_held_mm']:.2f} mm, in release {a['release_slip_mm']:.2f} mm "
                  f"(let go with {a['bending_energy_mJ']:.1f} mJ bent, {a['on_tray_fraction']:.2f} of the nodes "
                  f"on the tray), wall {a['wall_s']:.1f} s{extra}")
        sm = summary(rows, after)
        table.append((job.name, curl, sm))
        report.append({"job": job.name, "rest_curvature": curl, "rows": rows, "after": after, "summary": sm})
        sys.stdout.flush()
    print("\njob            curl  between(II/all)  rod-plan  mj-plan  slide rod/mj   bow II rod=mj  mj=plan  "
          "after release rod | mujoco   (mm)")
    for name, curl, sm in table:
        print(f"{name:14s} {curl:+5.2f} {sm['between_st2_max_mm']:6.1f}/{sm['between_max_mm']:<6.1f} "
              f"{sm['to_plan_rod_max_mm']:8.1f} {sm['to_plan_mujoco_max_mm']:8.1f} "
              f"{sm['slide_rod_max_mm']:6.2f}/{sm['slide_mujoco_max_mm']:<6.2f} "
              f"{sm['bow_agree_st2']:5d}/{sm['n_st2']:<3d} {sm['bow_plan_st2']:5d}/{sm['n_st2']:<3d} "
              f"{sm['after_rod']} | {sm['after_mujoco']}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
