"""Segmenter figures on freshly rendered frames (not the training set): mask IoU per food and stage,
instance counting on two-strip and empty frames, and latency per frame with the forward pass on
ONNX Runtime (the default where installed) beside torch's on the same frames (the baseline).

    .venv/bin/python bench/segmenter.py [--n 120] [--weights models/segmenter.pt] [--threads 1]
                                        [--precision fp32|int8]

``--precision int8`` measures the quantized graph (vision.yolo_int8) and also runs the fp32
graph on the same frames: IoU of each against the render, their masks' agreement, latency.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from vision import frame_dataset as fd
from vision.segment import YoloSegmenter


def iou(a, b) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def pct(v, q):
    return float(np.percentile(v, q)) if len(v) else float("nan")


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=120, help="single-strip frames")
    p.add_argument("--n-two", type=int, default=20)
    p.add_argument("--n-empty", type=int, default=20)
    p.add_argument("--weights", default="models/segmenter.pt")
    p.add_argument("--threads", type=int, default=1, help="torch and ONNX Runtime threads (the cell uses 1)")
    p.add_argument("--seed", type=int, default=12345, help="differs from the training seeds")
    p.add_argument("--size", type=int, nargs=2, default=(320, 240))
    p.add_argument("--precision", choices=("fp32", "int8"), default="fp32",
                   help="the ONNX Runtime graph measured (int8: vision.yolo_int8, beside fp32)")
    a = p.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    seg = YoloSegmenter(a.weights, threads=a.threads, precision=a.precision)
    fp32 = YoloSegmenter(a.weights, threads=a.threads) if seg.precision == "int8" else None
    agree, iou32, missed32 = [], [], 0
    profiles = fd.food_profiles()
    seg.segment(np.full((a.size[1], a.size[0], 3), 100, np.uint8))   # warm-up

    by_food, by_stage, lat, missed = defaultdict(list), defaultdict(list), [], 0
    for i in range(a.n):
        fr = fd.render_frame(np.random.default_rng([a.seed, i]), profiles, size=tuple(a.size), n_strips=1)
        if not fr.masks:
            continue
        t0 = time.perf_counter()
        r = seg.segment(fr.image)
        lat.append(time.perf_counter() - t0)
        v = iou(r.mask, fr.masks[0]) if r.n_instances else 0.0
        missed += r.n_instances == 0
        by_food[fr.info["profile"]].append(v)
        by_stage[fr.info["stage"]].append(v)
        if fp32 is not None:
            r32 = fp32.segment(fr.image)
            iou32.append(iou(r32.mask, fr.masks[0]) if r32.n_instances else 0.0)
            missed32 += r32.n_instances == 0
            agree.append(iou(r.mask, r32.mask) if r.n_instances or r32.n_instances else 1.0)
    allv = [v for vs in by_food.values() for v in vs]
    print(f"segmenter {a.weights} ({seg.backend}, {seg.precision}) on {len(allv)} rendered single-strip frames "
          f"{a.size[0]}x{a.size[1]} (seed {a.seed}), threads {a.threads}")
    print(f"  mask IoU vs render: mean {np.mean(allv):.3f}  median {np.median(allv):.3f}  p10 {pct(allv, 10):.3f}"
          f"  frames IoU>0.8: {np.mean(np.array(allv) > 0.8) * 100:.0f}%  missed: {missed}")
    if fp32 is not None:
        print(f"  fp32 graph on the same frames: IoU vs render mean {np.mean(iou32):.3f}  median {np.median(iou32):.3f}"
              f"  missed: {missed32};  int8 vs fp32 masks: IoU mean {np.mean(agree):.3f}"
              f"  p10 {pct(agree, 10):.3f}  min {np.min(agree):.3f}")
    for k in sorted(by_food):
        print(f"    {k:<14} IoU mean {np.mean(by_food[k]):.3f} (n={len(by_food[k])})")
    for k in sorted(by_stage):
        print(f"    stage {k:<8} IoU mean {np.mean(by_stage[k]):.3f} (n={len(by_stage[k])})")

    counts = []
    for i in range(a.n_two):
        fr = fd.render_frame(np.random.default_rng([a.seed, 10_000 + i]), profiles, size=tuple(a.size), n_strips=2)
        if len(fr.masks) == 2:
            counts.append(seg.segment(fr.image).n_instances)
    print(f"  two-strip frames: n_instances == 2 in {sum(c == 2 for c in counts)}/{len(counts)} "
          f"(counts {dict(zip(*np.unique(counts, return_counts=True)))})")
    false_pos = 0
    for i in range(a.n_empty):
        fr = fd.render_frame(np.random.default_rng([a.seed, 20_000 + i]), profiles, size=tuple(a.size), n_strips=0)
        false_pos += seg.segment(fr.image).n_instances > 0
    print(f"  empty frames (gripper, no strip): detections in {false_pos}/{a.n_empty}")
    ms = np.array(lat) * 1e3
    print(f"  latency per frame ({seg.backend}): mean {ms.mean():.1f} ms  p50 {pct(ms, 50):.1f}  "
          f"p95 {pct(ms, 95):.1f}  ({1e3 / ms.mean():.1f} fps)")
    if seg.backend != "torch":
        # the baseline on the same frames in the same process, interleaved so load drifts hit both
        ref = YoloSegmenter(a.weights, backend="torch", threads=a.threads)
        imgs = [fd.render_frame(np.random.default_rng([a.seed, i]), profiles, size=tuple(a.size), n_strips=1).image
                for i in range(min(a.n, 60))]
        ref.segment(imgs[0])
        runs = {"torch": ref, f"{seg.backend} {seg.precision}": seg}
        if fp32 is not None:
            runs = {"torch": ref, "onnxruntime fp32": fp32, "onnxruntime int8": seg}
        t = {name: [] for name in runs}
        for img in imgs:
            for name, s in runs.items():
                t0 = time.perf_counter()
                s.segment(img)
                t[name].append((time.perf_counter() - t0) * 1e3)
        m_t = np.mean(t["torch"])
        print(f"  same {len(imgs)} frames, interleaved: " + "; ".join(
            f"{name} mean {np.mean(v):.1f} ms p95 {pct(v, 95):.1f} (x{m_t / np.mean(v):.2f})" for name, v in t.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
