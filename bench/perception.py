"""Perception latency per step and fps on rendered frames, alone or beside a 500 Hz loop.

    .venv/bin/python bench/perception.py [--frames 200] [--with-loop] [--threads 2] [--no-refine]
                                         [--yolo [--whole-frame] [--precision int8|fp32]] [--baseline]
                                         [--live DATASET_DIR]

Renders valid planner nodes with the mock camera's renderer (clean style, the
colour segmenter; ``--yolo`` uses models/segmenter.pt, its int8 graph by default), runs
Perception.process on each and prints mean / p95 per step. ``--live DIR`` takes the frames of a
shapes dataset instead (e.g. bench/vision_live_set.py's: the mock camera's cluttered default style). ``--with-loop`` runs a 500 Hz process
(sleep-until then spin, like the control loop) beside it and reports its
missed deadlines.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vision import regressor as rg
from vision import shape_dataset as sd
from vision.pipeline import Perception


def loop_500hz(stop, queue) -> None:
    """A stand-in 500 Hz control process: sleep until ~1 ms before the deadline, then spin."""
    stats: dict = {}
    _loop(stop, stats)
    queue.put(stats)


def _loop(stop, stats: dict) -> None:
    dt = 0.002
    t_next = time.perf_counter() + dt
    late = n = 0
    worst = 0.0
    while not stop.is_set():
        x = 0.0
        for i in range(200):  # a little work per cycle
            x += i * 1e-9
        now = time.perf_counter()
        if now > t_next + dt:
            late += 1
        worst = max(worst, now - t_next)
        while time.perf_counter() < t_next - 0.001:
            time.sleep(0.0005)
        while time.perf_counter() < t_next:
            pass
        t_next += dt
        n += 1
    stats.update(cycles=n, late=late, worst_ms=worst * 1000)


def live_frames(folder: Path, n: int):
    """(images, [(job, node)], camera) of the first ``n`` frames of a shapes dataset."""
    import cv2

    from vision.eval import job_of, load_camera

    labels = sd.read_labels(folder)[:n]
    images = [cv2.imread(str(folder / d["image"]), cv2.IMREAD_COLOR) for d in labels]
    return images, [(job_of(d), sd.LabelNode.from_label(d)) for d in labels], load_camera(folder)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--with-loop", action="store_true")
    ap.add_argument("--no-refine", action="store_true")
    ap.add_argument("--yolo", action="store_true")
    ap.add_argument("--backend", choices=("auto", "torch", "onnxruntime"), default="auto",
                    help="the networks' forward passes (auto: ONNX Runtime where installed)")
    ap.add_argument("--whole-frame", action="store_true",
                    help="with --yolo: the network sees the whole frame (no window around the plan)")
    ap.add_argument("--precision", choices=("int8", "fp32", "auto"), default="int8",
                    help="with --yolo: the segmenter's ONNX Runtime graph (vision.yolo_int8)")
    ap.add_argument("--baseline", action="store_true",
                    help="also run the configuration before the speed work (torch regressor; with --yolo "
                         "the fp32 graph on the whole frame) on the same frames, interleaved, and print the ratio")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=V,...",
                    help="with --yolo: also run this configuration on the same frames, interleaved "
                         "(keys: imgsz, precision, every (segment every N-th frame, a track between), "
                         "nfev, polish, window); e.g. --variant old:every=1 --variant track4:every=4")
    ap.add_argument("--live", metavar="DATASET_DIR",
                    help="the frames, plans and camera of a shapes dataset instead of clean renders")
    ap.add_argument("--models", default=str(Path(__file__).resolve().parents[1] / "models"))
    a = ap.parse_args()
    from drivers.sim.render import RenderStyle

    if a.live:
        frames, nodes, cam = live_frames(Path(a.live), a.frames)
    else:
        rng = np.random.default_rng(0)
        nodes = sd.sample_nodes(sd.default_jobs(), a.frames, rng)
        cam = sd.dataset_camera(nodes)
        frames = [sd.render(cam, j, n, np.random.default_rng(i), style=RenderStyle.clean())[0]
                  for i, (j, n) in enumerate(nodes)]
    seg = seg0 = None
    if a.yolo:
        from vision.segment import YoloSegmenter

        seg = YoloSegmenter(Path(a.models) / "segmenter.pt", backend=a.backend, threads=a.threads,
                            precision=a.precision if a.backend != "torch" else "fp32")
        seg0 = YoloSegmenter(Path(a.models) / "segmenter.pt", backend=a.backend, threads=a.threads) \
            if a.baseline and seg.precision != "fp32" else seg
    reg = rg.load(Path(a.models) / "regressor.pt", threads=a.threads,
                  backend="auto" if a.backend == "auto" else a.backend)
    runs = {"this build": Perception(None, cam, seg, regressor=reg, use_refine=not a.no_refine, threads=a.threads,
                                     segment_window=not a.whole_frame)}
    if a.baseline:
        reg0 = rg.load(Path(a.models) / "regressor.pt", threads=a.threads, backend="torch")
        runs["baseline"] = Perception(None, cam, seg0, regressor=reg0, use_refine=not a.no_refine,
                                      threads=a.threads, segment_window=False)
    for spec in a.variant:
        name, _, kv = spec.partition(":")
        opts = dict(x.split("=", 1) for x in kv.split(",") if x)
        bad = set(opts) - {"imgsz", "precision", "every", "nfev", "polish", "window"}
        if bad or not a.yolo:
            ap.error(f"--variant {spec}: unknown keys {sorted(bad)} (or no --yolo)")
        from vision.segment import YoloSegmenter

        sv = YoloSegmenter(Path(a.models) / "segmenter.pt", backend=a.backend, threads=a.threads,
                           precision=opts.get("precision", a.precision), imgsz=int(opts.get("imgsz", 320)))
        runs[name] = Perception(None, cam, sv, regressor=reg, use_refine=not a.no_refine, threads=a.threads,
                                segment_window=opts.get("window", "1") != "0",
                                segment_every=int(opts.get("every", 1)), refine_nfev=int(opts.get("nfev", 12)),
                                refine_polish=int(opts.get("polish", 3)))
    for p in runs.values():
        for i in range(3):   # warm-up
            p.process(frames[i], nodes[i][1], nodes[i][0])
    import multiprocessing as mp

    # its own process, as on the cell (DESIGN §3): a thread would fight perception for the GIL
    stop, queue = mp.Event(), mp.Queue()
    th = mp.Process(target=loop_500hz, args=(stop, queue), daemon=True) if a.with_loop else None
    if th:
        th.start()
        time.sleep(0.5)
    T: dict = {name: {} for name in runs}
    err: dict = {name: [] for name in runs}
    for img, (job, node) in zip(frames, nodes):
        for name, p in runs.items():     # interleaved: both see the same machine load
            e = p.process(img, node, job)
            for k, v in e.timings.items():
                T[name].setdefault(k, []).append(v * 1000)
            err[name].append(e.errors["shape"] if e.ok else math.nan)
    stats = {}
    if th:
        stop.set()
        stats = queue.get(timeout=10)
        th.join()
    seg_name = (f"yolo/{seg.backend} {seg.precision}{'' if a.whole_frame else ' in a window around the plan'}"
                if a.yolo else "color")
    print(f"perception on {len(frames)} {'frames of ' + a.live if a.live else 'clean renders'} ({a.threads} threads, refine={not a.no_refine}, segmenter={seg_name}, "
          f"regressor {reg.backend}{', beside a 500 Hz loop' if a.with_loop else ''})")
    for name in runs:
        if a.baseline or a.variant:
            print(f" {name}" + (f" (regressor torch{', fp32 segmenter on the whole frame' if a.yolo else ''})"
                                if name == "baseline" else ""))
        for k, v in T[name].items():
            v = np.asarray(v)
            print(f"  {k:14s} mean {v.mean():6.2f} ms   p95 {np.quantile(v, 0.95):6.2f} ms")
        tot = np.asarray(T[name]["total"])
        e = np.asarray(err[name]) * 1000
        print(f"  fps {1000.0 / tot.mean():.1f}; confident frames {int(np.isfinite(e).sum())}/{len(e)}, their shape "
              f"error mean {np.nanmean(e):.2f} mm, max {np.nanmax(e):.2f} mm")
    t1 = np.asarray(T["this build"]["total"])
    for name in runs:
        if name not in ("this build", "baseline"):
            tv = np.asarray(T[name]["total"])
            print(f"  {name} / this build: mean x{tv.mean() / t1.mean():.2f}, "
                  f"p95 x{np.quantile(tv, 0.95) / np.quantile(t1, 0.95):.2f}")
    if a.baseline:
        t1, t0 = np.asarray(T["this build"]["total"]), np.asarray(T["baseline"]["total"])
        print(f"  baseline / this build: mean x{t0.mean() / t1.mean():.2f}, "
              f"p95 x{np.quantile(t0, 0.95) / np.quantile(t1, 0.95):.2f}")
    if th:
        print(f"  500 Hz loop: {stats['cycles']} cycles, {stats['late']} late by > 1 period, "
              f"worst {stats['worst_ms']:.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
