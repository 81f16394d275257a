"""`dlo-cell adapt SESSION.mcap [--out FILE] [--models DIR] [--stage1] [--frames N]`.

Learns the job's appearance (vision/adapt.py) from the frames a session recorded at LOAD (the
strip hanging at the stage-I node) and, with ``--stage1``, the transport's stage-I frames whose
estimate was usable, and writes it as JSON: ``--out FILE``, else beside the models
(``models/appearance-<strip>.json``), where every later run's perception finds it for that strip
(its session records it at LOAD). Exit 0: written; 1: the model does not separate the strip from
the scene (nothing written, the reason printed); 2: the session or an argument is unusable.
"""
from __future__ import annotations

import sys
from pathlib import Path

from planning.validate import ConfigError


def configure(parser) -> None:
    parser.add_argument("session", help="session MCAP written by 'dlo-cell run'")
    parser.add_argument("--out", metavar="FILE", help="the JSON to write (default: MODELS/appearance-<strip>.json)")
    parser.add_argument("--models", metavar="DIR", default=str(Path(__file__).resolve().parents[2] / "models"),
                        help="the models folder the default --out goes into (default: the repository's models/)")
    parser.add_argument("--stage1", action="store_true",
                        help="also learn from the transport's stage-I frames with a usable estimate")
    parser.add_argument("--frames", type=int, default=8, help="at most this many frames (default 8)")


def run(args) -> int:
    from cell.replay import session_camera, session_job
    from cell.session import SessionUnreadable, read_session
    from vision.adapt import default_path, learn
    from vision.adapt_load import session_views

    if args.frames < 1:
        raise ConfigError(f"--frames: {args.frames} (fix: 1 or more)")
    p = Path(args.session)
    try:
        data = read_session(p)
    except SessionUnreadable as e:
        raise ConfigError(f"{e} (fix: give a session .mcap written by 'dlo-cell run')") from None
    try:
        job, camera = session_job(data), session_camera(data)
    except (KeyError, ValueError, TypeError) as e:
        raise ConfigError(f"{p}: provenance has no usable job or camera_model ({e}) (fix: a session written by "
                          f"'dlo-cell run')") from None
    images, shapes, grippers, index = session_views(data, stage1=args.stage1, max_frames=args.frames)
    if not images:
        raise ConfigError(f"{p}: no LOAD frames recorded (no stage-I estimate with its image before "
                          f"length_measured) (fix: a session that reached LOAD)")
    try:
        model = learn(images, shapes, camera, job.dlo, grippers=grippers, source=str(p))
    except ValueError as e:
        print(f"dlo-cell adapt: {p}: {e}", file=sys.stderr)
        return 1
    print(f"{job.dlo.name}: learned from {model.n_frames} of {len(images)} frames ({', '.join(map(str, index))}): "
          f"its mask against GrabCut's IoU {model.fit_iou:.2f}, scene taken for strip {100 * model.bg_false:.2f} %")
    if not model.ok:
        print(f"dlo-cell adapt: not written: {model.note}", file=sys.stderr)
        return 1
    out = Path(args.out) if args.out else default_path(args.models, job.dlo.name)
    if out.exists() and out.is_dir():
        raise ConfigError(f"--out: {out} is a folder (fix: a file name, e.g. {out / 'appearance.json'})")
    try:
        model.save(out)
    except OSError as e:
        raise ConfigError(f"--out: {out}: {e.strerror} (fix: a writable path)") from None
    print(f"wrote {out}")
    return 0
