"""Shared set-up for the cell's dry-run tests: a fast mock config and a run builder (real parts)."""
from __future__ import annotations

from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
JOBS = ROOT / "config" / "jobs"


def write_thresholds(path: Path, eps: float = 8.0, n_frames: int = 3) -> Path:
    """Thresholds for perception without learned models (the colour segmenter + refinement)."""
    doc = {"weights": {"shape": 1 / 0.002, "elastica": 1 / 0.6, "tangent": 1 / 0.2}, "eps": eps,
           "n_frames": n_frames, "model_sha256": "0" * 64}
    path.write_text(yaml.safe_dump(doc))
    return path


def write_config(tmp: Path, name: str = "test.yaml", **sections) -> Path:
    """config/mock.yaml at a low camera rate and without learned models, plus overrides."""
    thr = write_thresholds(tmp / "thresholds.yaml", **sections.pop("thresholds", {}))
    doc = {"base": str(ROOT / "config" / "mock.yaml"),
           "camera": {"type": "mock", "fps": 5, "width": 640, "height": 480},
           "perception": {"models_dir": None, "thresholds": str(thr)},
           "session": {"flush_s": 0.2},
           # 5 fps: 2 s without a usable estimate (perception without models rejects many frames)
           "recovery": {"stale_limit": 2.0}}
    for k, v in sections.items():
        doc[k] = {**doc.get(k, {}), **v} if isinstance(v, dict) else v
    p = tmp / name
    p.write_text(yaml.safe_dump(doc))
    return p


class PlanCache:
    """Memoises the real planner's first plan per job (it is deterministic), so tests plan once."""

    def __init__(self):
        self.plans = {}

    def wrap(self, factory):
        cache = self.plans

        def make(job):
            planner = factory(job)
            # the whole job and the planner's settings and geometry: a test that plans with another
            # touch offset, budget or tray must not be handed a plan made without it
            key = (repr(job), repr(getattr(planner, "settings", None)), repr(getattr(planner, "geometry", None)))
            orig = planner.plan

            def plan():
                if key not in cache:
                    cache[key] = orig()
                return cache[key]
            planner.plan = plan
            return planner
        return make


PLANS = PlanCache()


def make_run(job_path, cfg_path, session_path=None, faults=None, perception_wrap=None):
    from cell.build import build_parts
    from cell.config import load_config
    from cell.runtime import CellRun
    from cell.session import SessionWriter
    from planning.job import load_job
    job = load_job(job_path)
    cfg = load_config(cfg_path, dry_run=True)
    parts = build_parts(job, cfg)
    parts.planner_factory = PLANS.wrap(parts.planner_factory)
    if perception_wrap is not None:
        parts.perception = perception_wrap(parts.perception)
    session = None
    if session_path is not None:
        from planning.job import job_to_dict
        prov = {"job": job_to_dict(job), "config": cfg.raw, **parts.provenance}
        session = SessionWriter(session_path, prov, flush_s=0.2)
    run = CellRun(job, cfg, parts, session, faults=faults)
    return run, parts, session


def placing(run) -> bool:
    from cell.supervisor import PLACING
    return run.sup.state in PLACING


def after_placing(delay: float):
    """A fault trigger: `delay` s after the run first entered a placing state."""
    state = {"t": None}

    def when(run):
        if state["t"] is None and placing(run):
            state["t"] = run.clock.now()
        return state["t"] is not None and run.clock.now() >= state["t"] + delay
    return when


def record_until(tmp: Path, name: str, delay: float, job: str = "default.yaml"):
    """A dry run of ``job`` on write_config(tmp), stopped ``delay`` s into placing, recorded to
    tmp / name: (session path, result, run)."""
    path = tmp / name
    run, _parts, sess = make_run(JOBS / job, write_config(tmp), path,
                                 faults=[(after_placing(delay), lambda: run.request_stop("recorded enough"), "stop")])
    res = run.run()
    sess.close()
    return path, res, run
