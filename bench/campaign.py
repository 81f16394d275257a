"""Campaign of randomised dry-run jobs: success rate, recoveries by cause, job time, placement error.

    .venv/bin/python bench/campaign.py [--n 50] [--seed 0] [--fps 10] [--config config/mock.yaml]
        [--no-models] [--engine rod|mujoco] [--rest-curvature A] [--friction-scale LO HI]
        [--workers N | --address HOST:PORT] [--out runs/campaign.jsonl] [--resume] [--compare]
        [--log-dir DIR] [--only I ...] [--draws per-job|sequential]
        [--ei LO HI] [--planner heavy|gravity-free] [--measure-stiffness]

Each job: one of the four food profiles, a random placement plane on the tray (position, yaw),
a random target along it, a random rolling direction and start pose, and a random model error
of the simulated strip drawn within ``sim.bounds`` of the config (``--rest-curvature`` and
``--friction-scale`` override two of them). ``--ei LO HI`` draws each job's EI log-uniformly in
[LO, HI] N m^2 (its own stream of (seed, index): the other draws stay as they were) in place of
the food's mock-up EI: the job plans with the drawn EI and its contact force bound follows it,
and the true strip is that EI times the model error's ``stiffness_scale`` (or the cell measures
it at LOAD with ``--measure-stiffness``, recovery.measure_stiffness). ``--planner gravity-free``
keeps the closed-form planner past the load ratio where the planner hands over to the heavy
elastica (PlannerSettings.gravity_model; the baseline of issue 17's campaign); rows record the
EI, the load ratio and the model that planned, and the summary splits success by load-ratio band. Success as the simulated strip reports it: the run
ends DONE and the tip lies within 5 mm of the target, the strip is flat on the tray, slip <= 1 mm,
no fold. Per job also: each recovery with its kind (accuracy, no_estimate, grasp_slip, ...) and
the stage it left, and the fraction of the free length laid down when the fingers open (the
true strip from its tip to its last node on the tray, i.e. behind the lift-off line; the part
actually touching the tray beside it, less where a curl lifts the tip; the last plan's own figure). The jobs run as Ray tasks
(bench/campaign_runner.py): a 1000-job campaign on a cluster is
``bench/campaign.py --n 1000 --address HEAD:6379``. Printed figures only; nothing is asserted.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from planning.validate import ConfigError  # noqa: E402

FOODS = ("steak", "salmon", "bass_fillet", "yellow_cheese")
# EI (N m^2) the campaign plans, per food: the silicone mock-ups' that the bundled jobs state inline
# (config/jobs/*.yaml). The food profiles now carry the foods' own EI (issue 17), 100-1000x softer,
# past the gravity-free planner (planning/heavy.py); a campaign over those would grade the planner
# outside its regime, not the placement
MOCKUP_EI = {"steak": 0.08, "salmon": 0.05, "bass_fillet": 0.015, "yellow_cheese": 0.010}
ENTRY = "bench.campaign:run_cell_job"
# job_rng stream of the --ei draw (campaign_runner's STREAM_JOB 0 and STREAM_MODEL_ERROR 1 are the others)
STREAM_EI = 2
PLANNERS = ("heavy", "gravity-free")     # --planner: the planner's own choice (heavy past the threshold) / closed form
LOAD_RATIO_BANDS = (3.0, 30.0, 100.0)    # the summary's band edges of rho A g L_f^3 / EI (30: the hand-over)


def ei_range(values) -> tuple[float, float] | None:
    """--ei LO HI validated: 0 < LO <= HI, finite (N m^2)."""
    if values is None:
        return None
    try:
        lo, hi = (float(v) for v in values)
    except ValueError:
        lo = hi = math.nan
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= hi):
        raise ConfigError(f"--ei: needs 0 < LO <= HI in N m^2, got {values[0]} {values[1]} "
                          "(fix: e.g. --ei 1e-3 1e-1)")
    return lo, hi


def draw_ei(seed: int, index: int, lo: float, hi: float) -> float:
    """Job ``index``'s EI, log-uniform in [lo, hi], from its own stream of (seed, index)."""
    from bench.campaign_runner import job_rng
    u = float(job_rng(seed, index, STREAM_EI).random())
    return float(math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))))


def load_ratio_band(lr: float) -> str:
    """The summary's band of a load ratio: '<3', '3-30', '30-100', '>100' (edges LOAD_RATIO_BANDS)."""
    e = LOAD_RATIO_BANDS
    if not math.isfinite(lr):
        return "?"
    if lr < e[0]:
        return f"<{e[0]:g}"
    for a, b in zip(e, e[1:]):
        if lr < b:
            return f"{a:g}-{b:g}"
    return f">{e[-1]:g}"


def random_job_doc(rng: np.random.Generator, i: int, EI: float | None = None) -> dict:
    """The job document (planning.job.job_from_dict) of campaign job ``i``, drawn from ``rng``;
    ``EI`` (N m^2) in place of the food's mock-up EI (the draws from ``rng`` are the same)."""
    from planning.job import load_dlo_profile
    food = FOODS[i % len(FOODS)]
    dlo = dataclasses.replace(load_dlo_profile(food), EI=MOCKUP_EI[food] if EI is None else float(EI))
    L_f = dlo.free_length
    direction = "right" if rng.random() < 0.5 else "left"
    s = 1.0 if direction == "right" else -1.0
    yaw = float(rng.uniform(-0.3, 0.3))
    px, py = float(rng.uniform(-0.04, 0.04)), float(rng.uniform(-0.05, 0.05))
    target = -s * 0.5 * L_f + float(rng.uniform(-0.02, 0.02))     # the laid strip centred on the plane origin
    c, sn = math.cos(yaw), math.sin(yaw)
    back = -s * float(rng.uniform(0.03, 0.09))                     # start behind the target, above the tray
    sx, sy = px + (target + back) * c, py + (target + back) * sn
    from planning.job import FORCE_FACTOR
    return {
        "name": f"campaign-{i:03d}-{food}-{direction}",
        # the contact force as the bundled jobs state it: the profiles' EI is a stiff mock-up's
        # (issue 17) and at that EI no plan keeps under the food's crush force, so the jobs take the
        # force the mock-up takes (FORCE_FACTOR EI / L_f^2, config/jobs/default.yaml says why)
        "dlo": {"profile": food, "EI": dlo.EI, "max_contact_force": round(FORCE_FACTOR * dlo.EI / L_f ** 2, 1)},
        "surface": {"height": 0.0, "mu_dlo_tray": float(rng.uniform(0.45, 0.8)), "mu_tray_table": 0.6},
        "plane": {"x": px, "y": py, "z": 0.0, "yaw": yaw},
        "start": {"x": sx, "y": sy + float(rng.uniform(-0.04, 0.04)), "z": L_f + float(rng.uniform(0.06, 0.12)),
                  "yaw": yaw + float(rng.uniform(-0.3, 0.3))},
        "target": {"x": target, "direction": direction},
        # release height as the bundled jobs set it: the strip cannot bend tighter than its
        # thickness (minimum bend radius), so thicker strips are released higher
        "clearance": round(max(0.01, 2.0 * float(dlo.thickness) + 0.001), 4),
    }


def random_job(rng: np.random.Generator, i: int):
    from planning.job import job_from_dict
    doc = random_job_doc(rng, i)
    return job_from_dict(doc, doc["name"])


def job_specs(seed: int, n: int, bounds, draws: str = "per-job", only=None, ei=None) -> list[dict]:
    """Campaign jobs 0..n-1 (or ``only`` of them) as specs: the job document and the model error.

    ``per-job``: job i's geometry from ``job_rng(seed, i, STREAM_JOB)`` and its model error from
    ``job_rng(seed, i, STREAM_MODEL_ERROR)``, so a job is the same whatever else is run or drawn.
    ``sequential``: one generator of ``seed`` through the jobs, job then model error, as this
    bench drew before the runner (the older figures' jobs, for the same bounds). ``ei`` = (lo, hi):
    each job's EI drawn by ``draw_ei`` (its own stream in both modes)."""
    from bench.campaign_runner import STREAM_JOB, STREAM_MODEL_ERROR, job_rng
    seq = np.random.default_rng(seed) if draws == "sequential" else None
    keep = None if only is None else set(only)
    specs = []
    for i in range(n):
        EI = None if ei is None else draw_ei(seed, i, *ei)
        if seq is not None:
            doc, me = random_job_doc(seq, i, EI), bounds.sample(seq)
        else:
            doc, me = (random_job_doc(job_rng(seed, i, STREAM_JOB), i, EI),
                       bounds.sample(job_rng(seed, i, STREAM_MODEL_ERROR)))
        if keep is None or i in keep:
            specs.append({"index": i, "name": doc["name"], "job": doc, "model_error": dataclasses.asdict(me)})
    return specs


class ReleaseWatch:
    """Supervisor listener: the true strip's laid fraction when the run enters RELEASE (the fingers
    still closed), and the plan's own end figures."""

    def __init__(self, run):
        self.run = run
        self.laid = self.touching = math.nan
        self.plan_end: dict = {}
        self.planned_Lf = math.nan
        self.gravity: dict = {}
        self.tip_at_release = math.nan      # signed true tip offset from the target as the fingers open (m)

    def __call__(self, tr) -> None:
        from bench.campaign_runner import laid_fraction, touching_fraction
        from cell.supervisor import State
        if tr.dst is not State.RELEASE:
            return
        world = self.run.p.world
        if world is not None:
            world.sync()                    # the strip where the arm is now
            self.laid, self.touching = laid_fraction(world.strip), touching_fraction(world.strip)
            # with the tip after release (the row's tip_error_signed): how far the release moved it, where
            # the engines part (the rod lays the strip down in an overdamped flow, MuJoCo springs it back)
            self.tip_at_release = world.placement_report(self.run.job).get("tip_error_signed", math.nan)
        plan = self.run.plan
        if plan is not None:
            self.plan_end = dict(plan.meta.get("end", {}))
            self.gravity = dict(plan.meta.get("gravity", {}))
        self.planned_Lf = float(self.run.job.dlo.free_length)


def forced_model(factory, gravity_model: str):
    """The cell's planner factory with PlannerSettings.gravity_model set (the cell's wrappers,
    cell/curl.py and the low-arc fallback, copy the settings they are given)."""
    if gravity_model in (None, "auto", "heavy"):
        return factory

    def make(job):
        p = factory(job)
        return type(p)(job, p.geometry, p.kin, settings=dataclasses.replace(p.settings, gravity_model=gravity_model))
    return make


def run_one(job, cfg, model_error_doc: dict, log: Path | None = None, planner: str = "heavy"):
    """(RunResult, wall seconds, ReleaseWatch) of one dry-run job with this model error."""
    import time

    from cell.build import build_parts
    from cell.runtime import CellRun
    sim = dataclasses.replace(cfg.sim, model_error=model_error_doc)
    c = dataclasses.replace(cfg, sim=sim)
    parts = build_parts(job, c)
    parts.planner_factory = forced_model(parts.planner_factory, planner)
    session = None
    if log is not None:
        from cell.session import SessionWriter
        from planning.job import job_to_dict
        session = SessionWriter(log, {"job": job_to_dict(job), "config": c.raw, "model_error": model_error_doc,
                                      **parts.provenance}, flush_s=c.session.flush_s)
    run = CellRun(job, c, parts, session)
    watch = ReleaseWatch(run)
    run.sup.subscribe(watch)
    t0 = time.perf_counter()
    try:
        res = run.run()
    finally:
        if session is not None:
            session.close()
        parts.close()
    return res, time.perf_counter() - t0, watch


def cell_config(context: dict, workdir: Path):
    """The campaign's cell config from the context (the merged document; the --no-models
    thresholds written into ``workdir``, so a worker on another machine needs no file of ours)."""
    from cell.config import config_from_dict
    doc = copy.deepcopy(context["config_doc"])
    if context.get("thresholds") is not None:
        import yaml
        thr = workdir / "campaign-thresholds.yaml"
        thr.write_text(yaml.safe_dump(context["thresholds"]))
        doc.setdefault("perception", {})["thresholds"] = str(thr)
    cfg = config_from_dict(doc, context["source"], ROOT)
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, engine=context["engine"]))


def run_cell_job(context: dict, spec: dict) -> dict:
    """The runner's entry: one campaign job, its row."""
    from bench.campaign_runner import recoveries
    from planning.job import job_from_dict
    job = job_from_dict(spec["job"], spec["name"])
    log = None
    if context.get("log_dir"):
        Path(context["log_dir"]).mkdir(parents=True, exist_ok=True)
        log = Path(context["log_dir"]) / f"{job.name}.mcap"
    with tempfile.TemporaryDirectory(prefix="dlo-campaign-") as tmp:
        cfg = cell_config(context, Path(tmp))
        res, _, watch = run_one(job, cfg, spec["model_error"], log, context.get("planner", "heavy"))
    p = res.placement or {}
    recs = recoveries(res.transitions)
    by_cause: dict[str, int] = {}
    for r in recs:
        by_cause[r["kind"]] = by_cause.get(r["kind"], 0) + 1
    end = watch.plan_end
    planned_laid = end.get("laid_length_m", math.nan) / watch.planned_Lf if end else math.nan
    return {"state": res.state.value, "success": bool(res.success), "reason": res.reason,
            "recoveries": res.recoveries, "recoveries_by_cause": by_cause, "recovery_list": recs,
            "elapsed": res.elapsed, "tip_error": p.get("tip_error", math.nan), "flat": p.get("flat"),
            "slip": p.get("slip"), "folded": p.get("folded"), "released": p.get("released"),
            "tip_error_signed": p.get("tip_error_signed"), "tip_at_release": watch.tip_at_release,
            "release_shift": (p["tip_error_signed"] - watch.tip_at_release
                              if p.get("released") and p.get("tip_error_signed") is not None else math.nan),
            "release_slip": p.get("release_slip"),
            "laid_fraction": watch.laid, "touching_fraction": watch.touching, "planned_laid_fraction": planned_laid,
            "planned_finger_height": end.get("finger_height_m"), "goal_reached": end.get("goal_reached"),
            "engine": context["engine"], "model_error": spec["model_error"], **gravity_columns(job, spec, watch)}


def gravity_columns(job, spec: dict, watch) -> dict:
    """The row's EI and load ratio: planned (the job's EI), true (times the model error's
    stiffness_scale), the EI the last plan used (a LOAD measurement's where the cell measured)
    and the model that planned it."""
    from planning import heavy as hv
    EI = float(job.dlo.EI)
    scale = float(spec["model_error"].get("stiffness_scale", 1.0))
    lr = hv.load_ratio(job.dlo)
    plan = getattr(watch.run, "plan", None)          # a run that never reached RELEASE: its last plan
    g = watch.gravity or (dict((plan.meta or {}).get("gravity", {})) if plan is not None else {})
    return {"EI": EI, "EI_true": EI * scale, "load_ratio": lr, "load_ratio_true": lr / scale,
            "EI_planned": g.get("EI"), "load_ratio_planned": g.get("load_ratio"),
            "planned_model": g.get("model"), "planner_option": g.get("planner_option")}


HEADER = (f"{'#':>4s} {'job':34s} {'state':7s} {'ok':3s} {'rec':>3s} {'t_sim':>6s} {'tip_mm':>7s} {'flat':>4s} "
          f"{'slip_mm':>7s} {'fold':>4s} {'laid':>5s} {'wall_s':>6s}  model error / reason")


def _f(v, scale=1.0) -> float:
    return float(v) * scale if v is not None and isinstance(v, (int, float)) and math.isfinite(v) else math.nan


def print_row(r: dict) -> None:
    if r.get("state") == "CRASH":
        print(f"{r['index']:4d} {r['job']:34s} CRASH   {r.get('infra_error') or r.get('reason')}")
    else:
        me = r["model_error"]
        me_s = (f"EI x{me['stiffness_scale']:.2f} L x{me['length_scale']:.3f} g {me['grasp_offset'] * 1000:+.1f}mm "
                f"mu x{me['friction_scale']:.2f} k0 {me.get('rest_curvature', 0.0):+.2f}"
                + (f" EI {r['EI']:.2g} lr {r['load_ratio']:.0f} {r.get('planned_model') or '?'}" if "EI" in r else ""))
        rec = "".join(f" {k}:{v}" for k, v in r["recoveries_by_cause"].items())
        print(f"{r['index']:4d} {r['job']:34s} {r['state']:7s} {'yes' if r['success'] else 'no':3s} "
              f"{r['recoveries']:3d} {_f(r['elapsed']):6.1f} {_f(r['tip_error'], 1000):7.1f} "
              f"{'y' if r['flat'] else 'n':>4s} {_f(r['slip'] or 0, 1000):7.2f} {'y' if r['folded'] else 'n':>4s} "
              f"{_f(r['laid_fraction']):5.2f} {r['wall']:6.1f}  {me_s}{rec}"
              + ("" if r["state"] == "DONE" else f" | {str(r['reason'])[:70]}"))
    sys.stdout.flush()


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if r.get("success")]
    done = [r for r in rows if r.get("state") == "DONE"]
    tips = np.array([_f(r.get("tip_error")) for r in done])
    tips = tips[np.isfinite(tips)]
    times = np.array([_f(r.get("elapsed")) for r in done])
    rec = np.array([r.get("recoveries", 0) for r in rows])
    laid = np.array([_f(r.get("laid_fraction")) for r in rows if r.get("state") != "CRASH"])
    laid = laid[np.isfinite(laid)]
    states: dict[str, int] = {}
    causes: dict[str, int] = {}
    for r in rows:
        states[r.get("state")] = states.get(r.get("state"), 0) + 1
        for k, v in (r.get("recoveries_by_cause") or {}).items():
            causes[k] = causes.get(k, 0) + v
    return {"jobs": len(rows), "success": len(ok), "states": states,
            "recoveries_mean": float(rec.mean()) if rec.size else 0.0, "recoveries_max": int(rec.max()) if rec.size else 0,
            "recoveries_by_cause": causes,
            "job_time_mean": float(times.mean()) if times.size else None,
            "job_time_std": float(times.std()) if times.size else None,
            "tip_median_mm": float(np.median(tips) * 1000) if tips.size else None,
            "tip_p95_mm": float(np.percentile(tips, 95) * 1000) if tips.size else None,
            "tip_within_5mm": float(np.mean(tips <= 0.005)) if tips.size else None,
            "laid_fraction_median": float(np.median(laid)) if laid.size else None,
            "laid_fraction_min": float(laid.min()) if laid.size else None,
            "laid_fraction_ge_90": int(np.sum(laid >= 0.9)), "laid_fraction_n": int(laid.size),
            "by_load_ratio": by_band(rows)}


def by_band(rows: list[dict]) -> dict:
    """{band: {"jobs", "success", "heavy"}} of the rows with a load ratio (the job's planned EI)."""
    out: dict[str, dict] = {}
    for r in rows:
        lr = r.get("load_ratio")
        if lr is None:
            continue
        b = out.setdefault(load_ratio_band(float(lr)), {"jobs": 0, "success": 0, "heavy": 0})
        b["jobs"] += 1
        b["success"] += int(bool(r.get("success")))
        b["heavy"] += int(r.get("planned_model") == "heavy")
    order = [load_ratio_band(v) for v in (0.0, *LOAD_RATIO_BANDS)]
    return {k: out[k] for k in sorted(out, key=lambda k: order.index(k) if k in order else len(order))}


def print_summary(s: dict) -> None:
    n = max(1, s["jobs"])
    print(f"jobs {s['jobs']}: success {s['success']}/{s['jobs']} = {100 * s['success'] / n:.0f} % "
          f"(target >= 95 %); end states {s['states']}")
    print(f"recoveries per job: mean {s['recoveries_mean']:.2f}, max {s['recoveries_max']}; "
          f"by cause {s['recoveries_by_cause'] or '{}'}")
    if s["job_time_mean"] is not None:
        print(f"job time (DONE, cell clock): {s['job_time_mean']:.1f} +/- {s['job_time_std']:.1f} s "
              "(paper: 55 +/- 5 s per placement)")
    if s["tip_median_mm"] is not None:
        print(f"placement error (DONE): median {s['tip_median_mm']:.1f} mm, p95 {s['tip_p95_mm']:.1f} mm, "
              f"within 5 mm {s['tip_within_5mm'] * 100:.0f} %")
    if s["laid_fraction_n"]:
        print(f"laid fraction at release (true strip): median {s['laid_fraction_median']:.2f}, "
              f"min {s['laid_fraction_min']:.2f}, >= 0.9 in {s['laid_fraction_ge_90']}/{s['laid_fraction_n']}")
    if s.get("by_load_ratio"):
        print("success by load ratio rho A g L_f^3 / EI (the job's EI): " + ", ".join(
            f"{k}: {v['success']}/{v['jobs']} ({v['heavy']} heavy plans)" for k, v in s["by_load_ratio"].items()))


def main(argv=None) -> int:
    from bench import campaign_runner as cr
    from planning.validate import ConfigError
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fps", type=float, default=10.0, help="mock camera rate (perception per frame)")
    ap.add_argument("--config", default=str(ROOT / "config" / "mock.yaml"))
    ap.add_argument("--no-models", action="store_true",
                    help="perception without learned models (colour segmenter + refinement), eps from --eps")
    ap.add_argument("--eps", type=float, default=8.0, help="with --no-models: accuracy threshold")
    ap.add_argument("--ei", nargs=2, metavar=("LO", "HI"),
                    help="draw each job's EI log-uniformly in [LO, HI] N m^2 (in place of the mock-up EI)")
    ap.add_argument("--planner", default="heavy",
                    help="heavy: the planner's choice (the heavy elastica past load ratio 30); gravity-free: "
                         "the closed form at any load ratio (the baseline)")
    ap.add_argument("--measure-stiffness", action="store_true",
                    help="LOAD measures EI from the cantilever sag and plans with it (recovery.measure_stiffness)")
    ap.add_argument("--log-dir", help="write each job's session MCAP here (replay or open in Foxglove); "
                                      "on a cluster, on the node that ran the job")
    cr.add_arguments(ap, str(ROOT / "runs" / "campaign.jsonl"))
    args = ap.parse_args(argv)
    try:
        return _main(args, cr)
    except ConfigError as e:
        print(f"campaign: error: {e}", file=sys.stderr)
        return 2


def _main(args, cr) -> int:
    from cell.config import load_config
    from drivers.sim.model_error import ModelErrorBounds
    from planning.validate import ConfigError
    cr.validate_run_options(args)
    ei = ei_range(args.ei)
    if args.planner not in PLANNERS:
        raise ConfigError(f"--planner: must be one of {', '.join(PLANNERS)}, got {args.planner!r} "
                          "(fix: --planner gravity-free for the baseline)")
    workers, note = cr.resolve_workers(args)
    cfg_path = Path(args.config)
    over = {"base": str(cfg_path.resolve()), "camera": {"type": "mock", "fps": args.fps}}
    thresholds = None
    if args.no_models:
        thresholds = {"weights": {"shape": 500.0, "elastica": 1 / 0.6, "tangent": 5.0},
                      "eps": args.eps, "n_frames": 3, "model_sha256": "0" * 64}
        over["perception"] = {"models_dir": None}
        over["recovery"] = {"stale_limit": 2.0}
    if args.measure_stiffness:
        over.setdefault("recovery", {})["measure_stiffness"] = True
    import yaml
    with tempfile.TemporaryDirectory(prefix="dlo-campaign-") as tmp:
        merged = Path(tmp) / "campaign-config.yaml"
        merged.write_text(yaml.safe_dump(over))
        cfg = load_config(merged, dry_run=True)
    if cfg.sim is None:
        raise ConfigError(f"{cfg_path.name}: sim: the config has no sim section (model error bounds) "
                          "(fix: a mock config with sim.bounds, e.g. config/mock.yaml)")
    bdoc = cr.bounds_doc(cfg.sim.bounds, args)
    bounds = ModelErrorBounds.from_config(bdoc, "sim.bounds")
    context = {"config_doc": cfg.raw, "source": str(cfg_path), "thresholds": thresholds, "engine": args.engine,
               "log_dir": str(Path(args.log_dir).resolve()) if args.log_dir else None, "planner": args.planner}
    identity = {"script": "campaign", "seed": args.seed, "draws": args.draws, "bounds": bdoc,
                "engine": args.engine, "fps": args.fps, "no_models": args.no_models,
                "eps": args.eps if args.no_models else None, "config": cfg.raw,
                **({"ei": list(ei), "planner": args.planner} if ei is not None or args.planner != "heavy" else {})}
    specs = job_specs(args.seed, args.n, bounds, args.draws, args.only, ei)
    out = Path(args.out)
    if note:
        print(f"campaign: {note}", file=sys.stderr)
    print(HEADER)
    if args.compare:
        runs = cr.compare(ENTRY, context, specs, out, identity, on_row=print_row)
        stats = runs[0]
    else:
        print(f"--- {len(specs)} jobs, " + (f"Ray cluster {args.address}" if args.address else
                                           f"{workers} local Ray workers" if workers else "sequential"))
        stats = cr.run_jobs(ENTRY, context, specs, workers=workers, address=args.address, out=out,
                            identity=identity, resume=args.resume, on_row=print_row)
        if stats.ran < len(specs):
            print(f"(resumed: {len(specs) - stats.ran} jobs from {out})")
    s = summarise(stats.rows)
    print()
    print_summary(s)
    print(f"wall: {stats.total_s:.1f} s ({stats.mode}, {stats.ran} jobs run; Ray start-up {stats.startup_s:.1f} s)")
    p = cr.write_summary(out, args, identity, s, stats)
    print(f"rows: {out if not args.compare else out.with_name(out.name.rsplit('.', 1)[0] + '.seq.jsonl')}; "
          f"summary: {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
