"""`dlo-cell train regressor DATA ...` and `dlo-cell train segmenter ...`."""
from __future__ import annotations

import shlex
import sys
from pathlib import Path

from planning.validate import ConfigError

REPO = Path(__file__).resolve().parents[2]


def configure(parser) -> None:
    sub = parser.add_subparsers(dest="what", required=True, metavar="{regressor,segmenter}")
    p = sub.add_parser("regressor", help="the elastica ResNet on a skeleton dataset (dataset 2)")
    p.add_argument("data", nargs="+", help="skeleton dataset folder(s) (dlo-cell dataset skeleton)")
    p.add_argument("--val", default=None, help="validation skeleton dataset (default: 10%% of DATA)")
    p.add_argument("--out", default=str(REPO / "models" / "regressor.pt"))
    p.add_argument("--arch", default="resnet18s", choices=("resnet18s", "resnet18", "resnet50"),
                   help="resnet18s: resnet18 without layer4 (the shipped CPU model); resnet50: the paper's")
    p.add_argument("--loss", default="huber", choices=("l1", "mse", "huber"))
    p.add_argument("--huber-delta", type=float, default=0.1)
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"))
    p.add_argument("--limit", type=int, default=None, help="use only the first N training images")
    p.add_argument("--val-limit", type=int, default=None)
    p.add_argument("--max-minutes", type=float, default=None, help="stop at the first epoch end past this")
    p.add_argument("--work", default=None, help="checkpoint folder (default runs/train/<out name>)")
    p.add_argument("--resume", action="store_true", help="continue from the work folder's last.pt")
    p.add_argument("--init", default=None, help="start from this regressor file's weights (fine-tuning)")
    p.add_argument("--export-checkpoint", action="store_true",
                   help="only write --out (and its card) from the work folder's last.pt")
    p.add_argument("--quiet", action="store_true")
    try:
        from vision import train_segmenter
    except ImportError:
        return
    s = sub.add_parser("segmenter", help="YOLOv8n-seg on a frames dataset (dataset 3)")
    hook = getattr(train_segmenter, "configure_parser", None) or getattr(train_segmenter, "configure", None)
    if hook is not None:
        hook(s)


def run(args) -> int:
    if args.what == "segmenter":
        from vision import train_segmenter

        # its command entry point is run(args) (train(args, data_yaml) is the inner step)
        return int(train_segmenter.run(args) or 0)
    from vision import train_regressor

    for key in ("epochs", "batch", "threads"):
        if getattr(args, key) < 1:
            raise ConfigError(f"--{key}: must be >= 1, got {getattr(args, key)}")
    if not args.lr > 0:
        raise ConfigError(f"--lr: must be > 0, got {args.lr}")
    if args.work is None:
        args.work = str(REPO / "runs" / "train" / Path(args.out).stem)
    args.command_line = "dlo-cell train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) \
        if sys.argv and sys.argv[0].endswith("dlo-cell") else "dlo-cell train regressor " + " ".join(args.data)
    m = train_regressor.export_checkpoint(args) if args.export_checkpoint else train_regressor.train(args)
    print(f"regressor: val shape error {m['shape_err_mm_mean']:.2f} mm mean, "
          f"{m['shape_err_mm_p95']:.2f} mm p95 -> {args.out} (sha256 {m['sha256'][:12]})")
    return 0
