"""`dlo-cell dataset shapes|skeleton|frames ...`: the paper's datasets 1, 2 and 3.

shapes    dataset 1: camera frames of valid planner nodes (DESIGN §6 folder format)
skeleton  dataset 2: the same nodes as noise-reduced skeleton images (the regressor's input)
frames    dataset 3: camera-like frames for the segmenter (vision.frame_dataset)
"""
from __future__ import annotations

import shutil
from pathlib import Path

from planning.validate import ConfigError


def configure(parser) -> None:
    sub = parser.add_subparsers(dest="kind", required=True, metavar="{shapes,skeleton,frames}")
    for name, help_ in (("shapes", "dataset 1: rendered frames of valid planner nodes"),
                        ("skeleton", "dataset 2: skeleton images of valid planner nodes (regressor training)")):
        p = sub.add_parser(name, help=help_)
        p.add_argument("out", help="dataset folder to write")
        p.add_argument("--n", type=int, default=2000 if name == "shapes" else 20000, help="images")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--job", action="append", default=None,
                       help="job YAML to sample from (repeatable; default: every bundled job, both directions)")
        p.add_argument("--width", type=int, default=640)
        p.add_argument("--height", type=int, default=480)
        if name == "skeleton":
            p.add_argument("--size", type=int, default=64, help="skeleton image side (px)")
            p.add_argument("--source", default="render", choices=("render", "analytic"),
                           help="render: renderer + medial axis; analytic: from the node shapes with noise")
        else:
            p.add_argument("--paths", type=int, default=0,
                           help="the paper's protocol: N planned paths (planning.planner), --n shapes along them")
            p.add_argument("--clean", action="store_true", help="render without clutter, lighting or noise")
        p.add_argument("--randomize", default=None, choices=("train", "holdout"),
                       help="domain-randomised scenes (vision.randomize): the training families, or the "
                            "held-out ones never drawn in training")
        p.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
        p.add_argument("--quiet", action="store_true")
    try:
        from vision import frame_dataset
    except ImportError:
        return
    p = sub.add_parser("frames", help="dataset 3: camera-like frames for the segmenter (YOLO-seg layout)")
    frame_dataset.configure_parser(p)


def run(args) -> int:
    if args.kind == "frames":
        from vision import frame_dataset

        return int(frame_dataset.run(args) or 0)
    from planning.job import load_job
    from vision import shape_dataset as sd

    if args.n < 1:
        raise ConfigError(f"--n: must be >= 1, got {args.n}")
    if args.width < 64 or args.height < 64:
        raise ConfigError(f"--width/--height: must be >= 64 px, got {args.width}x{args.height}")
    out = Path(args.out)
    if (out / "labels.jsonl").exists():
        if not args.overwrite:
            raise ConfigError(f"out: {out} already holds a dataset (fix: --overwrite or another folder)")
        shutil.rmtree(out / "images", ignore_errors=True)
    jobs = None
    if args.job:
        import dataclasses

        from planning.job import Target

        jobs = []
        for p in args.job:
            j = load_job(p)
            jobs.append(j)
            jobs.append(dataclasses.replace(j, target=Target(j.target.x, "left" if j.direction == "right"
                                                             else "right")))
    if args.kind == "shapes":
        if args.paths < 0:
            raise ConfigError(f"--paths: must be >= 0, got {args.paths}")
        meta = sd.generate_shapes(out, args.n, seed=args.seed, jobs=jobs, width=args.width, height=args.height,
                                  quiet=args.quiet, paths=args.paths, clean=args.clean, randomize=args.randomize)
    else:
        if not 16 <= args.size <= 256:
            raise ConfigError(f"--size: must be in [16, 256] px, got {args.size}")
        meta = sd.generate_skeleton(out, args.n, seed=args.seed, jobs=jobs, size=args.size, width=args.width,
                                    height=args.height, quiet=args.quiet, source=args.source,
                                    randomize=args.randomize)
    print(f"dataset {args.kind}: {meta['n']} images in {meta['seconds']} s -> {out}")
    return 0
