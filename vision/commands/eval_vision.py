"""`dlo-cell eval-vision DATASET_DIR`: the paper's three error distributions, latency, thresholds.yaml."""
from __future__ import annotations

from pathlib import Path

from planning.validate import ConfigError

REPO = Path(__file__).resolve().parents[2]


def configure(parser) -> None:
    parser.add_argument("dataset", help="shapes dataset folder (dlo-cell dataset shapes)")
    parser.add_argument("--models", default=str(REPO / "models"), help="folder with regressor.pt (and segmenter.pt)")
    parser.add_argument("--regressor", default=None, help="regressor file (default MODELS/regressor.pt)")
    parser.add_argument("--segmenter", default="auto", choices=("auto", "yolo", "color"),
                        help="auto: MODELS/segmenter.pt when present, else the colour threshold")
    parser.add_argument("--precision", default="int8", choices=("int8", "fp32", "auto"),
                        help="the YOLO segmenter's ONNX Runtime graph (int8: as the cell runs it)")
    parser.add_argument("--out", default=None, help="report folder (default runs/eval/<dataset name>)")
    parser.add_argument("--thresholds", default=None,
                        help="where to write thresholds.yaml (default OUT/thresholds.yaml)")
    parser.add_argument("--limit", type=int, default=None, help="evaluate only the first N frames")
    parser.add_argument("--quantile", type=float, default=0.95, help="eps = this quantile of the accuracy error")
    parser.add_argument("--n-frames", type=int, default=3, help="N: frames above eps that ask for a recovery")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--quiet", action="store_true")


def run(args) -> int:
    from vision import eval as ev
    from vision import regressor as rg
    from vision.pipeline import Perception

    folder = Path(args.dataset)
    if not (folder / "labels.jsonl").is_file():
        raise ConfigError(f"dataset: {folder} has no labels.jsonl (fix: `dlo-cell dataset shapes {folder}`)")
    if not 0.5 <= args.quantile < 1.0:
        raise ConfigError(f"--quantile: must be in [0.5, 1), got {args.quantile}")
    if args.n_frames < 1:
        raise ConfigError(f"--n-frames: must be >= 1, got {args.n_frames}")
    models = Path(args.models)
    reg = rg.load(args.regressor or models / "regressor.pt", threads=args.threads, backend="auto")
    seg = None
    if args.segmenter == "yolo" or (args.segmenter == "auto" and (models / "segmenter.pt").is_file()):
        from vision.segment import YoloSegmenter

        seg = YoloSegmenter(models / "segmenter.pt", precision=args.precision)
    cam = ev.load_camera(folder)
    perc = Perception(None, cam, seg, regressor=reg, thresholds=None, threads=args.threads)
    out = Path(args.out) if args.out else REPO / "runs" / "eval" / folder.name
    rep = ev.evaluate(folder, perc, out, limit=args.limit, quantile=args.quantile, n_frames=args.n_frames,
                      progress=not args.quiet, thresholds_path=args.thresholds)
    print(ev.format_report(rep))
    print(f"segmenter: {'yolo (' + seg.backend + ' ' + seg.precision + ')' if seg is not None else 'color'}; report {out / 'report.json'}, box plots {out / 'errors_boxplot.png'}")
    return 0
