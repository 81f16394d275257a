"""Perception on held-out randomised scenes, and on the old protocol set, for one or two model pairs.

    python bench/perception_heldout.py --make runs/datasets/heldout --cameras 4 --n 60 --seed 900
    python bench/perception_heldout.py --sets runs/datasets/heldout/cam* --protocol runs/datasets/protocol_clean \\
        --models models --models runs/models/dr --json runs/eval/heldout.json

``--make`` writes ``--cameras`` shapes folders (DESIGN §6 format, ``dlo-cell dataset shapes
--randomize holdout``), one webcam each (``vision.randomize``: 0.3-1.0 m, fx 500-1000 px, tilts
to +-15 deg, distortion), every frame a held-out food texture family, colour band, background
and tray family, with blur, noise and compression. The judge is still our renderer
(``drivers.sim.render``) with settings never drawn in training, not real frames.

Each ``--models`` folder (regressor.pt, segmenter.pt) goes through ``vision.eval`` on every set
(whole pipeline ``vision.pipeline.Perception`` with the YOLO segmenter as the cell runs it);
the figures are the issue's: usable share (confidence >= 0.5), confident shape error mean and
p95, tangent mean, and the count of confident frames off by more than 10 mm.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

BAD_MM = 10.0


def make_sets(root: Path, cameras: int, n: int, seed: int, paths: int = 0) -> list[Path]:
    from vision import shape_dataset as sd

    out = []
    for k in range(cameras):
        folder = root / f"cam{k}"
        sd.generate_shapes(folder, n, seed=seed + k, quiet=True, randomize="holdout", paths=paths)
        out.append(folder)
    return out


def figures(records: list[dict]) -> dict:
    """The issue's figures from vision.eval records (errors in m)."""
    conf = [r for r in records if r["confidence"] >= 0.5]
    sh = np.array([r["refined"]["shape"] for r in conf], float) * 1000.0
    tg = np.array([r["refined"]["tangent"] for r in conf], float)
    sh, tg = sh[np.isfinite(sh)], tg[np.isfinite(tg)]
    return {"frames": len(records), "usable": len(conf),
            "usable_pct": round(100.0 * len(conf) / max(1, len(records)), 1),
            "shape_mm_mean": round(float(sh.mean()), 3) if sh.size else None,
            "shape_mm_p95": round(float(np.quantile(sh, 0.95)), 3) if sh.size else None,
            "tangent_rad_mean": round(float(tg.mean()), 4) if tg.size else None,
            "confident_over_10mm": int((sh > BAD_MM).sum()), "reasons": _reasons(records)}


def worst(records: list[dict], over_mm: float) -> list[dict]:
    """The confident frames off by more than ``over_mm`` (what the checks let through), worst first."""
    bad = [r for r in records if r["confidence"] >= 0.5 and r["refined"]["shape"] * 1000.0 > over_mm]
    return [{"image": r["image"], "shape_mm": round(r["refined"]["shape"] * 1000.0, 2),
             "confidence": round(r["confidence"], 3), "rms_mm": round(r["rms"] * 1000.0, 3),
             "explained": r.get("explained"), "centreline_length": r.get("centreline_length")}
            for r in sorted(bad, key=lambda r: -r["refined"]["shape"])]


def _reasons(records: list[dict], top: int = 6) -> dict:
    """The commonest reasons a frame was not confident (the text before any number)."""
    import re

    counts: dict = {}
    for r in records:
        if r["confidence"] < 0.5 and r.get("reason"):
            for part in r["reason"].split(";"):
                key = re.split(r"[0-9]", part.strip(), maxsplit=1)[0].strip() or part.strip()[:30]
                counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1])[:top])


def perception_for(models: Path, folder: Path, segmenter: str, precision: str, threads: int):
    from vision import eval as ev
    from vision import regressor as rg
    from vision.pipeline import Perception

    reg = rg.load(models / "regressor.pt", threads=threads, backend="auto")
    seg = None
    if segmenter == "yolo":
        from vision.segment import YoloSegmenter

        seg = YoloSegmenter(models / "segmenter.pt", precision=precision)
    return Perception(None, ev.load_camera(folder), seg, regressor=reg, thresholds=None, threads=threads)


def evaluate(models: Path, sets: list[Path], segmenter: str, precision: str, threads: int, limit: int | None,
             worst_mm: float | None = None):
    from vision import eval as ev

    rows, allrec = {}, []
    for folder in sets:
        run = ev.run_dataset(folder, perception_for(models, folder, segmenter, precision, threads), limit,
                             progress=False)
        rows[folder.name] = figures(run["records"])
        allrec += run["records"]
        print(f"  {models} {folder.name}: {rows[folder.name]}", flush=True)
        if worst_mm is not None:
            for w in worst(run["records"], worst_mm):
                print(f"    confident, {w['shape_mm']} mm off: {folder.name}/{w['image']} {w}", flush=True)
    return {"sets": rows, "all": figures(allrec)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--make", default=None, help="write held-out sets into this folder first")
    p.add_argument("--cameras", type=int, default=4)
    p.add_argument("--n", type=int, default=60, help="frames per held-out set")
    p.add_argument("--seed", type=int, default=900)
    p.add_argument("--paths", type=int, default=0, help="held-out shapes along N planned paths (0: grid nodes)")
    p.add_argument("--sets", nargs="*", default=[], help="held-out shapes folders to evaluate")
    p.add_argument("--protocol", nargs="*", default=[], help="old protocol folders (no regression check)")
    p.add_argument("--models", action="append", default=None, help="folder with regressor.pt, segmenter.pt")
    p.add_argument("--segmenter", default="yolo", choices=("yolo", "color"))
    p.add_argument("--protocol-segmenter", default=None, choices=("yolo", "color"),
                   help="segmenter for the protocol sets (default: --segmenter)")
    p.add_argument("--precision", default="int8", choices=("int8", "fp32", "auto"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--json", default=None)
    p.add_argument("--worst", type=float, default=None, metavar="MM",
                   help="list every confident frame off by more than MM (image, error, the explain checks)")
    a = p.parse_args(argv)
    sets = [Path(s) for s in a.sets]
    if a.make:
        sets += make_sets(Path(a.make), a.cameras, a.n, a.seed, a.paths)
        print(f"held-out sets: {', '.join(str(s) for s in sets)}")
    models = [Path(m) for m in (a.models or [str(REPO / "models")])]
    result = {"judge": "drivers.sim.render with vision.randomize holdout settings (our renderer)",
              "segmenter": a.segmenter, "precision": a.precision, "models": {}}
    for m in models:
        r = {}
        if sets:
            r["heldout"] = evaluate(m, sets, a.segmenter, a.precision, a.threads, a.limit, a.worst)
            print(f"{m} held-out: {r['heldout']['all']}", flush=True)
        if a.protocol:
            r["protocol"] = evaluate(m, [Path(s) for s in a.protocol], a.protocol_segmenter or a.segmenter,
                                     a.precision, a.threads, a.limit, a.worst)
            print(f"{m} protocol: {r['protocol']['all']}", flush=True)
        result["models"][str(m)] = r
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
