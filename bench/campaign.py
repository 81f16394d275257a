"""Campaign of randomised dry-run jobs: success rate, recoveries, job time, placement error.

    .venv/bin/python bench/campaign.py [--n 50] [--seed 0] [--fps 10] [--config config/mock.yaml]
                                       [--no-models] [--out runs/campaign.json] [--log-dir DIR] [--only I ...]

Each job: one of the four food profiles, a random placement plane on the tray (position, yaw),
a random target along it, a random rolling direction and start pose, and a random model error
of the simulated strip drawn within ``sim.bounds`` of the config. Success as the simulated
strip reports it: the run ends DONE and the tip lies within 5 mm of the target, the strip is
flat on the tray, slip <= 1 mm, no fold. Printed figures only; nothing is asserted.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

FOODS = ("steak", "salmon", "bass_fillet", "yellow_cheese")


def random_job(rng: np.random.Generator, i: int):
    from planning.job import job_from_dict, load_dlo_profile
    food = FOODS[i % len(FOODS)]
    dlo = load_dlo_profile(food)
    L_f = dlo.free_length
    direction = "right" if rng.random() < 0.5 else "left"
    s = 1.0 if direction == "right" else -1.0
    yaw = float(rng.uniform(-0.3, 0.3))
    px, py = float(rng.uniform(-0.04, 0.04)), float(rng.uniform(-0.05, 0.05))
    target = -s * 0.5 * L_f + float(rng.uniform(-0.02, 0.02))     # the laid strip centred on the plane origin
    c, sn = math.cos(yaw), math.sin(yaw)
    back = -s * float(rng.uniform(0.03, 0.09))                     # start behind the target, above the tray
    sx, sy = px + (target + back) * c, py + (target + back) * sn
    doc = {
        "name": f"campaign-{i:03d}-{food}-{direction}",
        "dlo": {"profile": food},
        "surface": {"height": 0.0, "mu_dlo_tray": float(rng.uniform(0.45, 0.8)), "mu_tray_table": 0.6},
        "plane": {"x": px, "y": py, "z": 0.0, "yaw": yaw},
        "start": {"x": sx, "y": sy + float(rng.uniform(-0.04, 0.04)), "z": L_f + float(rng.uniform(0.06, 0.12)),
                  "yaw": yaw + float(rng.uniform(-0.3, 0.3))},
        "target": {"x": target, "direction": direction},
        # release height as the bundled jobs set it: the strip cannot bend tighter than its
        # thickness (minimum bend radius), so thicker strips are released higher
        "clearance": round(max(0.01, 2.0 * float(dlo.thickness) + 0.001), 4),
    }
    return job_from_dict(doc, doc["name"])


def run_one(job, cfg, model_error_doc: dict, perception_none: bool, log: Path | None = None):
    from cell.build import build_parts
    from cell.runtime import CellRun
    sim = dataclasses.replace(cfg.sim, model_error=model_error_doc)
    c = dataclasses.replace(cfg, sim=sim)
    parts = build_parts(job, c)
    session = None
    if log is not None:
        from cell.session import SessionWriter
        from planning.job import job_to_dict
        session = SessionWriter(log, {"job": job_to_dict(job), "config": c.raw, "model_error": model_error_doc,
                                      **parts.provenance}, flush_s=c.session.flush_s)
    run = CellRun(job, c, parts, session)
    t0 = time.perf_counter()
    try:
        res = run.run()
    finally:
        if session is not None:
            session.close()
        parts.close()
    return res, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fps", type=float, default=10.0, help="mock camera rate (perception per frame)")
    ap.add_argument("--config", default=str(ROOT / "config" / "mock.yaml"))
    ap.add_argument("--no-models", action="store_true",
                    help="perception without learned models (colour segmenter + refinement), eps from --eps")
    ap.add_argument("--eps", type=float, default=8.0, help="with --no-models: accuracy threshold")
    ap.add_argument("--out", default=str(ROOT / "runs" / "campaign.json"))
    ap.add_argument("--log-dir", help="write each job's session MCAP here (replay or open in Foxglove)")
    ap.add_argument("--only", type=int, nargs="*", help="run only these job indices (same draws as the full run)")
    args = ap.parse_args(argv)

    import yaml

    from cell.config import load_config
    from drivers.sim.model_error import ModelErrorBounds
    cfg_path = Path(args.config)
    over = {"base": str(cfg_path.resolve()), "camera": {"type": "mock", "fps": args.fps}}
    tmp = Path(args.out).parent
    tmp.mkdir(parents=True, exist_ok=True)
    if args.no_models:
        thr = tmp / "campaign-thresholds.yaml"
        thr.write_text(yaml.safe_dump({"weights": {"shape": 500.0, "elastica": 1 / 0.6, "tangent": 5.0},
                                       "eps": args.eps, "n_frames": 3, "model_sha256": "0" * 64}))
        over["perception"] = {"models_dir": None, "thresholds": str(thr)}
        over["recovery"] = {"stale_limit": 2.0}
    merged = tmp / "campaign-config.yaml"
    merged.write_text(yaml.safe_dump(over))
    cfg = load_config(merged, dry_run=True)
    if cfg.sim is None:
        print("campaign: the config has no sim section (model error bounds)", file=sys.stderr)
        return 2
    bounds = ModelErrorBounds.from_config(cfg.sim.bounds, "sim.bounds")
    rng = np.random.default_rng(args.seed)
    rows = []
    print(f"{'job':34s} {'state':7s} {'ok':3s} {'rec':>3s} {'t_sim':>6s} {'tip_mm':>7s} {'flat':>4s} "
          f"{'slip_mm':>7s} {'fold':>4s} {'wall_s':>6s}  model error / reason")
    for i in range(args.n):
        job = random_job(rng, i)
        me = bounds.sample(rng)
        me_doc = dataclasses.asdict(me)
        if args.only and i not in args.only:
            continue
        log = None
        if args.log_dir:
            Path(args.log_dir).mkdir(parents=True, exist_ok=True)
            log = Path(args.log_dir) / f"{job.name}.mcap"
        try:
            res, wall = run_one(job, cfg, me_doc, args.no_models, log)
        except Exception as e:  # a crash is a failed job, reported with its reason
            rows.append({"job": job.name, "state": "CRASH", "success": False, "reason": f"{type(e).__name__}: {e}",
                         "recoveries": 0, "elapsed": math.nan, "tip_error": math.nan, "model_error": me_doc})
            print(f"{job.name:34s} CRASH   {type(e).__name__}: {e}")
            continue
        p = res.placement or {}
        row = {"job": job.name, "state": res.state.value, "success": bool(res.success), "reason": res.reason,
               "recoveries": res.recoveries, "elapsed": res.elapsed, "tip_error": p.get("tip_error", math.nan),
               "flat": p.get("flat"), "slip": p.get("slip"), "folded": p.get("folded"), "wall": wall,
               "model_error": me_doc}
        rows.append(row)
        me_s = f"EI x{me.stiffness_scale:.2f} L x{me.length_scale:.3f} g {me.grasp_offset * 1000:+.1f}mm " \
               f"mu x{me.friction_scale:.2f}"
        print(f"{job.name:34s} {row['state']:7s} {'yes' if row['success'] else 'no':3s} {res.recoveries:3d} "
              f"{res.elapsed:6.1f} {row['tip_error'] * 1000 if row['tip_error'] is not None else math.nan:7.1f} "
              f"{'y' if row['flat'] else 'n':>4s} {(row['slip'] or 0) * 1000:7.2f} {'y' if row['folded'] else 'n':>4s} "
              f"{wall:6.1f}  {me_s}" + ("" if res.state.value == "DONE" else f" | {res.reason[:70]}"))
        sys.stdout.flush()
    ok = [r for r in rows if r["success"]]
    done = [r for r in rows if r["state"] == "DONE"]
    tips = np.array([r["tip_error"] for r in done if r["tip_error"] is not None and math.isfinite(r["tip_error"])])
    times = np.array([r["elapsed"] for r in done])
    rec = np.array([r["recoveries"] for r in rows])
    states = {}
    for r in rows:
        states[r["state"]] = states.get(r["state"], 0) + 1
    print()
    print(f"jobs {len(rows)}: success {len(ok)}/{len(rows)} = {100 * len(ok) / max(1, len(rows)):.0f} % "
          f"(target >= 95 %); end states {states}")
    print(f"recoveries per job: mean {rec.mean():.2f}, max {rec.max() if rec.size else 0}")
    if times.size:
        print(f"job time (DONE, cell clock): {times.mean():.1f} +/- {times.std():.1f} s (paper: 55 +/- 5 s per placement)")
    if tips.size:
        print(f"placement error (DONE): median {np.median(tips) * 1000:.1f} mm, p95 "
              f"{np.percentile(tips, 95) * 1000:.1f} mm, within 5 mm {np.mean(tips <= 0.005) * 100:.0f} %")
    Path(args.out).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1, default=str))
    print(f"rows: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
