"""`dlo-cell train segmenter`: YOLOv8n-seg from scratch on the camera-like frames, offline, resumable.

Builds the network from ``yolov8n-seg.yaml`` (no pretrained weights), trains on
the CPU (or the GPU when asked and present) with fixed seeds, deterministic
ops, AMP off and plots off, under ``runs/segmenter/<name>``; ``--resume``
continues from that run's ``last.pt``. Then it copies the best weights (fp16,
optimizer stripped) to ``models/segmenter.pt``, validates them (mask mAP50 and
mAP50-95 on the val split) and writes the model card ``models/segmenter.md``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import shutil
import sys
import time
from pathlib import Path

import yaml

from planning.validate import ConfigError
from vision.yolo_offline import OFFLINE_TRAIN_ARGS, REPO, ultralytics_offline

MAX_MODEL_BYTES = 8 * 1024 * 1024
DEFAULT_DATA = REPO / "runs" / "datasets" / "frames"
DEFAULT_OUT = REPO / "models" / "segmenter.pt"
DEFAULT_RUNS = REPO / "runs" / "segmenter"


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default=str(DEFAULT_DATA),
                        help="frame dataset folder with data.yaml (from 'dlo-cell dataset frames')")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--imgsz", type=int, default=320)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--nbs", type=int, default=0,
                        help="nominal batch for gradient accumulation (0: = --batch, one optimizer step per batch; "
                             "ultralytics' 64 would leave a CPU run with a quarter of the steps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="dataloader workers (keep small on 2 cores)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--device", default="cpu", help="cpu, or a CUDA index such as 0")
    parser.add_argument("--mask-ratio", type=int, default=4, help="training mask downsampling (thin strips: 2)")
    parser.add_argument("--cache", choices=("ram", "disk", "none"), default="ram")
    parser.add_argument("--time", type=float, default=0.0,
                        help="wall-clock budget in hours (overrides --epochs: ultralytics fits the epochs to it)")
    parser.add_argument("--mosaic", type=float, default=0.5, help="mosaic probability (it halves thin strips)")
    parser.add_argument("--scale", type=float, default=0.3, help="scale augmentation gain")
    parser.add_argument("--val-each-epoch", action="store_true",
                        help="validate every epoch (slower; otherwise only at the end)")
    parser.add_argument("--name", default="train", help="run name under --runs")
    parser.add_argument("--runs", default=str(DEFAULT_RUNS), help="ultralytics project folder (git-ignored)")
    parser.add_argument("--resume", action="store_true", help="continue the run's last.pt")
    parser.add_argument("--init", default=None,
                        help="start from these weights instead of from scratch (fine-tuning on real frames, "
                             "e.g. models/segmenter.pt after 'dlo-cell dataset frames --n 0 --real DIR')")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="where to export the weights (fp16)")
    parser.add_argument("--export-only", action="store_true",
                        help="skip training: export and validate the run's best.pt")


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_args(args) -> Path:
    data_yaml = Path(args.data) / "data.yaml" if Path(args.data).is_dir() else Path(args.data)
    if not data_yaml.is_file():
        raise ConfigError(f"--data: {data_yaml} not found (fix: run 'dlo-cell dataset frames --out {args.data}')")
    if args.time < 0:
        raise ConfigError(f"--time: must be >= 0 hours, got {args.time}")
    for key, lo in (("epochs", 1), ("imgsz", 32), ("batch", 1), ("workers", 0), ("threads", 1), ("mask_ratio", 1)):
        if getattr(args, key) < lo:
            raise ConfigError(f"--{key.replace('_', '-')}: must be >= {lo}, got {getattr(args, key)}")
    if args.imgsz % 32:
        raise ConfigError(f"--imgsz: must be a multiple of 32, got {args.imgsz}")
    return data_yaml


def train(args, data_yaml: Path) -> Path:
    """Run (or resume) the ultralytics training; returns the run folder."""
    import torch

    ul = ultralytics_offline()
    torch.set_num_threads(args.threads)
    run_dir = Path(args.runs).resolve() / args.name
    last = run_dir / "weights" / "last.pt"
    if args.resume:
        if not last.is_file():
            raise ConfigError(f"--resume: {last} not found (fix: start without --resume)")
        extra = {"time": args.time} if args.time > 0 else {}
        ul.YOLO(str(last)).train(resume=True, workers=args.workers, device=args.device, **extra)
        return run_dir
    if last.is_file():
        raise ConfigError(f"{run_dir}: a run exists (fix: --resume to continue it, or another --name)")
    if args.init:
        from vision.segment import load_yolo

        model = load_yolo(args.init)        # checks the file; its weights seed the run
    else:
        model = ul.YOLO("yolov8n-seg.yaml", task="segment")
    model.train(
        data=str(data_yaml.resolve()), epochs=args.epochs, imgsz=args.imgsz, batch=args.batch,
        seed=args.seed, deterministic=True, workers=args.workers, project=str(Path(args.runs).resolve()),
        name=args.name, exist_ok=True, cache=False if args.cache == "none" else args.cache,
        mask_ratio=args.mask_ratio, close_mosaic=max(1, args.epochs // 4), patience=max(10, args.epochs),
        mosaic=args.mosaic, scale=args.scale, nbs=args.nbs or args.batch, warmup_epochs=min(3.0, max(0.5, args.epochs / 10)),
        val=args.val_each_epoch, verbose=True, **({"time": args.time} if args.time > 0 else {}),
        **{**OFFLINE_TRAIN_ARGS, "device": args.device, "pretrained": bool(args.init)},
    )
    return run_dir


def validate(weights: Path, data_yaml: Path, imgsz: int, batch: int, device: str) -> dict:
    ul = ultralytics_offline()
    m = ul.YOLO(str(weights), task="segment")
    r = m.val(data=str(data_yaml.resolve()), imgsz=imgsz, batch=batch, device=device, plots=False,
              verbose=False, split="val", workers=0)
    return {"mask_mAP50": float(r.seg.map50), "mask_mAP50_95": float(r.seg.map),
            "box_mAP50": float(r.box.map50), "box_mAP50_95": float(r.box.map)}


def _dataset_summary(data_yaml: Path) -> dict:
    root = data_yaml.parent
    out = {"data": str(root)}
    meta = root / "meta.json"
    if meta.is_file():
        out.update(json.loads(meta.read_text()))
    for split in ("train", "val"):
        d = root / "images" / split
        out[f"n_{split}"] = sum(1 for _ in d.iterdir()) if d.is_dir() else 0
    return out


def _epoch_table(run_dir: Path) -> list[str]:
    csv = run_dir / "results.csv"
    if not csv.is_file():
        return []
    lines = csv.read_text().strip().splitlines()
    head = [h.strip() for h in lines[0].split(",")]
    want = ["epoch", "metrics/mAP50(M)", "metrics/mAP50-95(M)", "time"]
    idx = [head.index(w) for w in want if w in head]
    rows = ["| " + " | ".join(head[i] for i in idx) + " |", "|" + "---|" * len(idx)]
    for ln in lines[1:]:
        v = [c.strip() for c in ln.split(",")]
        if all(float(v[i]) == 0.0 for i in idx[1:3]) and len(idx) > 2:   # epochs not validated (val only at the end)
            v = [("-" if i in idx[1:3] else c) for i, c in enumerate(v)]
        rows.append("| " + " | ".join(v[i] for i in idx) + " |")
    return rows


def _epochs_run(run_dir: Path) -> int:
    csv = run_dir / "results.csv"
    return max(0, len(csv.read_text().strip().splitlines()) - 1) if csv.is_file() else 0


def write_card(path: Path, weights: Path, metrics: dict, data: dict, args, command: str, wall_s: float,
               run_dir: Path) -> None:
    digest = sha256(weights)
    ta = {}
    if (run_dir / "args.yaml").is_file():   # the settings the weights were trained with (not this call's)
        ta = yaml.safe_load((run_dir / "args.yaml").read_text()) or {}
    g = lambda k, d: ta.get(k, d)
    lines = [
        "# segmenter.pt — YOLOv8n-seg strip segmenter",
        "",
        "One class (`strip`): the food strip held by the gripper, seen from the side of the placement plane.",
        ("Fine-tuned from the weights named in the command below" if args.init else
         "Trained from scratch (built from yolov8n-seg.yaml, no pretrained weights)")
        + " with ultralytics, fully offline; weights stored in fp16.",
        "",
        f"- SHA-256: `{digest}`",
        f"- size: {weights.stat().st_size} bytes",
        f"- command: `{command}`",
        (f"- seed: {g('seed', args.seed)} (deterministic={g('deterministic', True)}), "
         f"epochs run: {_epochs_run(run_dir)}, imgsz: {g('imgsz', args.imgsz)}, "
         f"batch: {g('batch', args.batch)} (nbs {g('nbs', args.nbs or args.batch)}), "
         f"mask_ratio: {g('mask_ratio', args.mask_ratio)}, mosaic: {g('mosaic', args.mosaic)}, "
         f"scale: {g('scale', args.scale)}, time budget: {g('time', args.time) or '-'} h, "
         f"device: {g('device', args.device)}, amp: {g('amp', False)}"),
        f"- training wall time: {wall_s / 60:.1f} min on this machine's CPU (2 cores, shared)",
        "",
        "## Data",
        "",
        "```",
        yaml.safe_dump(data, sort_keys=False).strip(),
        "```",
        "",
        "## Metrics (val split)",
        "",
        f"- mask mAP50: {metrics['mask_mAP50']:.4f}",
        f"- mask mAP50-95: {metrics['mask_mAP50_95']:.4f}",
        f"- box mAP50: {metrics['box_mAP50']:.4f}, box mAP50-95: {metrics['box_mAP50_95']:.4f}",
        "",
        "## Per epoch",
        "",
        "Validation ran only after the last epoch (`-`: not validated), to spend the CPU on training.",
        "",
        *_epoch_table(run_dir),
        "",
        "Rebuild: `dlo-cell dataset frames` then `dlo-cell train segmenter` (see the command above).",
    ]
    path.write_text("\n".join(lines) + "\n")


def export(run_dir: Path, out: Path, prefer_best: bool = True) -> Path:
    """best.pt when validation ran every epoch (it picks the best), else the final epoch's EMA weights."""
    names = ("best.pt", "last.pt") if prefer_best else ("last.pt", "best.pt")
    best = run_dir / "weights" / names[0]
    if not best.is_file():
        best = run_dir / "weights" / names[1]
    if not best.is_file():
        raise ConfigError(f"{run_dir}: no best.pt or last.pt (fix: train first)")
    from ultralytics.utils.torch_utils import strip_optimizer

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.pt")
    shutil.copyfile(best, tmp)
    strip_optimizer(tmp)       # EMA weights in fp16, no optimizer state (idempotent on a stripped file)
    size = tmp.stat().st_size
    if size > MAX_MODEL_BYTES:
        tmp.unlink()
        raise ConfigError(f"{best}: exported weights are {size} bytes > {MAX_MODEL_BYTES} (fix: a smaller model)")
    tmp.replace(out)
    return out


def _training_seconds(run_dir: Path) -> float:
    """Training wall time summed over the legs of a (resumed) run: results.csv's clock restarts per leg."""
    csv = run_dir / "results.csv"
    if not csv.is_file():
        return 0.0
    rows = csv.read_text().strip().splitlines()
    head = [h.strip() for h in rows[0].split(",")]
    if "time" not in head:
        return 0.0
    times = [float(r.split(",")[head.index("time")]) for r in rows[1:]]
    total, prev = 0.0, 0.0
    for t in times:
        if t < prev:      # a new leg started
            total += prev
        prev = t
    return total + prev


def training_command(args) -> str:
    """The command line that reproduces this training (every option that shapes the weights)."""
    parts = ["dlo-cell train segmenter", f"--data {shlex.quote(str(args.data))}", f"--epochs {args.epochs}"]
    if args.time > 0:
        parts.append(f"--time {args.time:g}")
    parts += [f"--imgsz {args.imgsz}", f"--batch {args.batch}", f"--nbs {args.nbs or args.batch}", f"--seed {args.seed}", f"--workers {args.workers}",
              f"--mosaic {args.mosaic:g}", f"--scale {args.scale:g}", f"--mask-ratio {args.mask_ratio}",
              f"--device {args.device}"]
    if args.val_each_epoch:
        parts.append("--val-each-epoch")
    if args.init:
        parts.append(f"--init {shlex.quote(str(args.init))}")
    return " ".join(parts)


def run(args) -> int:
    data_yaml = _check_args(args)
    run_dir = Path(args.runs).resolve() / args.name
    record = run_dir / "dlo_cell_command.txt"
    t0 = time.time()
    if not args.export_only:
        if not args.resume:
            run_dir.mkdir(parents=True, exist_ok=True)
            if not (run_dir / "weights" / "last.pt").is_file():
                record.write_text(training_command(args) + "\n")
        elif record.is_file():   # the card lists every leg of a resumed run
            leg = f"dlo-cell train segmenter --name {args.name} --resume" + (f" --time {args.time:g}" if args.time else "")
            record.write_text(record.read_text().rstrip() + " ; then " + leg + "\n")
        run_dir = train(args, data_yaml)
    command = record.read_text().strip() if record.is_file() else training_command(args)
    wall = _training_seconds(run_dir) or (time.time() - t0)
    out = export(run_dir, Path(args.out), prefer_best=args.val_each_epoch)
    metrics = validate(out, data_yaml, args.imgsz, args.batch, args.device)
    write_card(out.with_suffix(".md"), out, metrics, _dataset_summary(data_yaml), args, command, wall, run_dir)
    print(f"segmenter: {out} ({out.stat().st_size / 1e6:.2f} MB) mask mAP50 {metrics['mask_mAP50']:.3f} "
          f"mAP50-95 {metrics['mask_mAP50_95']:.3f}; card {out.with_suffix('.md')}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="train_segmenter")
    configure_parser(p)
    try:
        return run(p.parse_args(argv))
    except ConfigError as e:
        print(f"train segmenter: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
