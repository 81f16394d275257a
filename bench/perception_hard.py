"""Perception on frames made hard on purpose, with and without the checks that the estimate explains
the image (vision.explain): how many frames stay usable, and how many confident ones are wrong.

    .venv/bin/python bench/perception_hard.py DATASET_DIR [--n 60] [--seed 5] [--segmenter yolo|color]

Each frame of a shapes dataset (``dlo-cell dataset shapes`` or bench/vision_live_set.py) is
shown as it is and with one seeded fault, each a way the issue saw perception fail in scenes it
was not trained on: ``dim`` (low, coloured light and sensor noise), ``blur`` (defocus and JPEG),
``occluded`` (a patch of the background's colour over a stretch of the strip), ``lookalike`` (a
second strip-coloured band of the same shape, shifted, not held by the fingers), ``decoy`` (the
strip hidden and a look-alike of another shape beside the fingers). The same frames run through
the pipeline as it is and with the explain limits off (the build before them), interleaved.
The judge is the dataset's own labels (the rendered truth), never tuned on.
"""
from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FAULTS = ("none", "dim", "blur", "occluded", "lookalike", "decoy")


def _band(img: np.ndarray, px: np.ndarray, width: float, colour) -> None:
    import cv2

    cv2.polylines(img, [np.round(px).astype(np.int32).reshape(-1, 1, 2)], False,
                  tuple(int(c) for c in colour), thickness=max(1, int(round(width))), lineType=cv2.LINE_AA)


def perturb(img: np.ndarray, fault: str, shape_px: np.ndarray, width_px: float, colour, rng) -> np.ndarray:
    """``img`` with ``fault`` applied; ``shape_px`` the true strip in pixels (tip first)."""
    import cv2

    out = img.copy()
    if fault == "dim":
        tint = rng.uniform(0.6, 1.0, 3)
        out = np.clip(out * rng.uniform(0.25, 0.45) * tint + rng.normal(0, 4, out.shape), 0, 255).astype(np.uint8)
    elif fault == "blur":
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(1.2, 2.2))
        _, enc = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(15, 35))])
        out = cv2.imdecode(enc, cv2.IMREAD_COLOR)
    elif fault in ("occluded", "decoy"):
        n = len(shape_px)
        a, b = (0, int(0.8 * n)) if fault == "decoy" else sorted(rng.integers(0, int(0.85 * n), 2))
        b = max(b, a + n // 5)
        bg = np.median(out[:8].reshape(-1, 3), axis=0)          # the wall's colour
        _band(out, shape_px[a:b], 2.5 * width_px, bg)
        if fault == "decoy":
            # a strip-coloured curve of another shape from next to the fingers
            g = shape_px[-1]
            ang = rng.uniform(0, 2 * np.pi)
            t = np.linspace(0, 1, 40)[:, None]
            L = np.hypot(*np.diff(shape_px, axis=0).T).sum() * 0.8
            d = np.array([np.cos(ang), np.sin(ang)])
            nrm = np.array([-d[1], d[0]])
            pts = g + 1.5 * width_px * d + t * L * d + nrm * (0.15 * L * np.sin(3 * np.pi * t))
            _band(out, pts, width_px, colour)
    elif fault == "lookalike":
        off = rng.uniform(2.5, 5.0) * width_px * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
        _band(out, shape_px[: int(0.9 * len(shape_px))] + off, width_px, colour)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--segmenter", choices=("yolo", "color"), default="yolo")
    ap.add_argument("--precision", choices=("int8", "fp32", "auto"), default="int8")
    ap.add_argument("--faults", default=",".join(FAULTS), help="comma-separated subset of " + ", ".join(FAULTS))
    ap.add_argument("--models", default=str(Path(__file__).resolve().parents[1] / "models"))
    ap.add_argument("--checks-only", action="store_true", help="only the pipeline as it is (no 'no checks' run)")
    ap.add_argument("--worst", type=float, default=None, metavar="MM",
                    help="print every confident frame (with the checks) off by more than MM: frame, fault, checks")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    import cv2
    import torch

    from vision import pipeline as pl
    from vision import regressor as rg
    from vision import shape_dataset as sd
    from vision.eval import job_of, load_camera

    torch.set_num_threads(1)
    folder = Path(a.dataset)
    labels = sd.read_labels(folder)[: a.n]
    cam = load_camera(folder)
    seg = None
    if a.segmenter == "yolo":
        from vision.segment import YoloSegmenter

        seg = YoloSegmenter(Path(a.models) / "segmenter.pt", precision=a.precision)
    P = pl.Perception(None, cam, seg, regressor=rg.load(Path(a.models) / "regressor.pt", threads=1), threads=1)
    off = {"MASK_EXPLAINED_MIN": 0.0, "BAND_COVERED_MIN": 0.0, "GRIPPER_GAP_MAX_FRAC": math.inf, "END_GAP_MAX": math.inf,
           "END_GAP_SOFT": math.inf, "END_GAP_OFF_PLAN": math.inf,
           "END_ANGLE_OFF_PLAN": math.inf}
    limits = {k: getattr(pl, k) for k in off}
    faults = [f for f in a.faults.split(",") if f]
    if set(faults) - set(FAULTS):
        ap.error(f"--faults: unknown {sorted(set(faults) - set(FAULTS))} (use {', '.join(FAULTS)})")
    builds = ("checks",) if a.checks_only else ("checks", "no checks")
    res = {(f, b): [] for f in faults for b in builds}
    for i, d in enumerate(labels):
        img = cv2.imread(str(folder / d["image"]), cv2.IMREAD_COLOR)
        node, job = sd.LabelNode.from_label(d), job_of(d)
        shp = np.asarray(node.shape, float)
        px = cam.project(shp[:, :2])
        wpx = job.dlo.thickness / cam.metres_per_pixel(shp[50, :2])
        for f in faults:
            im = perturb(img, f, px, wpx, job.dlo.color_bgr, np.random.default_rng([a.seed, i, FAULTS.index(f)]))
            for name, lim in (("checks", limits), ("no checks", off))[: len(builds)]:
                for k, v in lim.items():
                    setattr(pl, k, v)
                e = P.process(im, node, job)
                res[(f, name)].append((e.ok, e.errors["shape"] * 1000 if e.ok else math.nan))
                if name == "checks" and a.worst is not None and e.ok and e.errors["shape"] * 1000 > a.worst:
                    print(f"  confident, {e.errors['shape'] * 1000:.1f} mm off: frame {i} ({d['image']}) {f}: "
                          f"conf {e.confidence:.2f} rms {e.rms * 1000:.2f} mm centreline {e.centreline_length:.3f} "
                          f"of {job.dlo.free_length:.3f} m, stage {e.stage} (plan {int(node.stage)}), "
                          f"explained {e.explained}", flush=True)
        for k, v in limits.items():
            setattr(pl, k, v)
    print(f"perception on {len(labels)} frames of {folder} x {len(faults)} faults (segmenter {a.segmenter}"
          f"{' ' + seg.precision if seg is not None else ''}); judge: the dataset's rendered labels")
    print(f"  {'fault':<10} {'build':<10} usable   shape error of confident frames (mean / p95 / max mm)  > 10 mm")
    tot = {b: [0, 0, 0] for b in builds}
    for f in faults:
        for b in builds:
            r = res[(f, b)]
            e = np.array([x for ok, x in r if ok])
            big = int((e > 10).sum())
            tot[b][0] += len(e)
            tot[b][1] += big
            tot[b][2] += len(r)
            stats = f"{e.mean():6.2f} / {np.percentile(e, 95):6.2f} / {e.max():7.2f}" if len(e) else "     -"
            print(f"  {f:<10} {b:<10} {len(e):3d}/{len(r):<3d}  {stats}{'':<22} {big}")
    for b, (n_ok, big, n) in tot.items():
        print(f"  all faults {b:<10} usable {n_ok}/{n}, confident frames off by > 10 mm: {big}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
