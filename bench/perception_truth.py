"""Perception against the simulated strip's truth, on logged dry-run sessions.

    .venv/bin/python bench/perception_truth.py SESSION.mcap [SESSION.mcap ...] [--models models]
                                               [--stages 2 3] [--logged-only]

A dry run logs, beside each camera frame, the strip the camera rendered (``/sim/truth``). For
every frame of the chosen stages that has its truth: the shape error (vision.errors.shape_error,
mean point distance) of the estimate the cell acted on (as logged), and, unless --logged-only,
of the same frame re-run through the current pipeline with the models in --models (the job
perception saw, LOAD's measured length included, as ``dlo-cell replay`` does). Figures per
session and over all: mean / p95 / max in mm, and how many frames perception called usable
(confidence >= the session's min_confidence; errors are over the usable ones). Printed only.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def frames_against_truth(data, stages, perception=None):
    """[(frame, stage, logged error m, logged usable, rerun error m, rerun usable)] of one session."""
    from cell.replay import apply_rest_curvature, decode_image, rest_curvatures, session_job, session_loop_params
    from drivers.camera import Frame
    from planning.stages import PlanNode
    from vision.errors import shape_error

    truth = {int(m["frame"]): m for _, m in data.topic("/sim/truth") if m}
    images = {round(t, 6): m for t, m in data.topic("/camera/image") if m}
    min_conf = session_loop_params(data).min_confidence
    job0 = job = session_job(data)
    lengths = sorted((t, float(m["planned_now"])) for t, m in data.topic("/cell/events")
                     if m and m.get("kind") == "length_measured" and m.get("planned_now") is not None)
    curls = rest_curvatures(data)
    rows = []
    for t, est in data.topic("/vision/estimate"):
        if est:
            apply_rest_curvature(curls, perception, int(est.get("frame", -1)))
        while lengths and lengths[0][0] < t:      # LOAD perceives its frames, then re-plans
            L_f = lengths.pop(0)[1]
            job = dataclasses.replace(job0, dlo=dataclasses.replace(job0.dlo, length=L_f + job0.dlo.grasp_length))
        if not est or est.get("planned_node") is None:
            continue
        f = int(est.get("frame", -1))
        node = PlanNode.from_json(est["planned_node"])
        if int(node.stage) not in stages or f not in truth or est.get("shape") is None:
            continue
        S = np.asarray(truth[f]["shape"], float)
        logged = shape_error(np.asarray(est["shape"], float), S)
        logged_ok = float(est.get("confidence") or 0.0) >= min_conf
        rerun, rerun_ok = np.nan, False
        img = images.get(round(t, 6))
        if perception is not None and img is not None:
            e = perception.process(Frame(image=decode_image(img), t=t, index=f), node, job)
            rerun, rerun_ok = shape_error(np.asarray(e.shape, float), S), e.confidence >= min_conf
        rows.append((f, int(node.stage), logged, logged_ok, rerun, rerun_ok))
    return rows


def _figures(errors_m, usable) -> str:
    e = np.asarray([v for v, ok in zip(errors_m, usable) if ok and np.isfinite(v)]) * 1e3
    a = np.asarray([v for v in errors_m if np.isfinite(v)]) * 1e3
    n = len(errors_m)
    every = f"; all frames, usable or not: mean {a.mean():.2f} mm, max {a.max():.2f} mm" if a.size else ""
    if not e.size:
        return f"0/{n} usable" + every
    return (f"{e.size}/{n} usable; shape error mean {e.mean():.2f} mm, p95 {np.percentile(e, 95):.2f} mm, "
            f"max {e.max():.2f} mm" + every)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--models", type=Path, default=ROOT / "models")
    ap.add_argument("--stages", type=int, nargs="+", default=[2, 3], choices=[1, 2, 3])
    ap.add_argument("--logged-only", action="store_true", help="the logged estimates only (no re-run)")
    args = ap.parse_args(argv)

    from cell.replay import session_camera
    from cell.session import read_session
    from vision.pipeline import Perception

    every = []
    for path in args.sessions:
        data = read_session(path)
        if not data.topic("/sim/truth"):
            print(f"{path}: no /sim/truth (not a dry run?): skipped")
            continue
        perception = None if args.logged_only else Perception(args.models, session_camera(data), threads=1)
        rows = frames_against_truth(data, set(args.stages), perception)
        every += rows
        print(f"{path} ({len(rows)} frames of stages {args.stages})")
        print(f"  logged : {_figures([r[2] for r in rows], [r[3] for r in rows])}")
        if perception is not None:
            print(f"  re-run : {_figures([r[4] for r in rows], [r[5] for r in rows])}")
    if len(args.sessions) > 1 and every:
        print(f"all ({len(every)} frames)")
        print(f"  logged : {_figures([r[2] for r in every], [r[3] for r in every])}")
        if not args.logged_only:
            print(f"  re-run : {_figures([r[4] for r in every], [r[5] for r in every])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
