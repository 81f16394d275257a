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


def session_frames(path: Path, n: int, stages=(2, 3)):
    """(frames, [(job, node)], camera, truths) of the first ``n`` frames of stages ``stages`` of a
    dry-run session, in the order the cell saw them: the camera frames (with their times, so a
    track between frames sees the camera's gaps), the planned nodes and jobs perception was given
    (LOAD's measured length included), and the simulated strip's shape at each (``/sim/truth``)."""
    import dataclasses

    from cell.replay import decode_image, session_camera, session_job
    from cell.session import read_session
    from drivers.camera import Frame
    from planning.stages import PlanNode

    data = read_session(path)
    truth = {int(m["frame"]): m for _, m in data.topic("/sim/truth") if m}
    if not truth:
        raise SystemExit(f"{path}: no /sim/truth (not a dry run?)")
    images = {round(t, 6): m for t, m in data.topic("/camera/image") if m}
    job0 = job = session_job(data)
    lengths = sorted((t, float(m["planned_now"])) for t, m in data.topic("/cell/events")
                     if m and m.get("kind") == "length_measured" and m.get("planned_now") is not None)
    frames, nodes, truths = [], [], []
    for t, est in data.topic("/vision/estimate"):
        while lengths and lengths[0][0] < t:
            L_f = lengths.pop(0)[1]
            job = dataclasses.replace(job0, dlo=dataclasses.replace(job0.dlo, length=L_f + job0.dlo.grasp_length))
        if not est or est.get("planned_node") is None:
            continue
        f = int(est.get("frame", -1))
        node = PlanNode.from_json(est["planned_node"])
        img = images.get(round(t, 6))
        if int(node.stage) not in stages or f not in truth or img is None:
            continue
        frames.append(Frame(image=decode_image(img), t=t, index=f))
        nodes.append((job, node))
        truths.append(np.asarray(truth[f]["shape"], float))
        if len(frames) >= n:
            break
    return frames, nodes, session_camera(data), truths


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
                         "nfev, polish, window, margin (the window's, a fraction of the free length), trackw (the carried "
                         "seed's width, a fraction of the strip's)); e.g. --variant old:every=1 --variant track4:every=4")
    ap.add_argument("--live", metavar="DATASET_DIR",
                    help="the frames, plans and camera of a shapes dataset instead of clean renders")
    ap.add_argument("--session", metavar="SESSION.mcap",
                    help="the stage II/III frames of a dry-run session, in order, judged against /sim/truth")
    ap.add_argument("--models", default=str(Path(__file__).resolve().parents[1] / "models"))
    a = ap.parse_args()
    from drivers.sim.render import RenderStyle

    truths = None
    if a.session:
        frames, nodes, cam, truths = session_frames(Path(a.session), a.frames)
    elif a.live:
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
        bad = set(opts) - {"imgsz", "precision", "every", "nfev", "polish", "window", "margin", "trackw"}
        if bad or not a.yolo:
            ap.error(f"--variant {spec}: unknown keys {sorted(bad)} (or no --yolo)")
        from vision.segment import YoloSegmenter

        sv = YoloSegmenter(Path(a.models) / "segmenter.pt", backend=a.backend, threads=a.threads,
                           precision=opts.get("precision", a.precision), imgsz=int(opts.get("imgsz", 320)))
        runs[name] = Perception(None, cam, sv, regressor=reg, use_refine=not a.no_refine, threads=a.threads,
                                segment_window=opts.get("window", "1") != "0",
                                segment_every=int(opts.get("every", 1)), refine_nfev=int(opts.get("nfev", 12)),
                                refine_polish=int(opts.get("polish", 3)),
                                window_margin=float(opts.get("margin", 0.15)),
                                track_width=float(opts.get("trackw", 1.0)))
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
    from vision.errors import shape_error

    for i, (img, (job, node)) in enumerate(zip(frames, nodes)):
        for name, p in runs.items():     # interleaved: both see the same machine load
            c0 = time.process_time()
            e = p.process(img, node, job)
            # this process's CPU time for the frame: on a loaded host the wall clock also counts
            # the other jobs' turns (ONNX Runtime runs on this thread: --threads 1)
            T[name].setdefault("cpu", []).append((time.process_time() - c0) * 1000)
            for k, v in e.timings.items():
                T[name].setdefault(k, []).append(v * 1000)
            # the judge: the simulated strip for a session's frames, else the rendered label (the node)
            shape_err = e.errors["shape"] if truths is None else shape_error(np.asarray(e.shape, float), truths[i])
            err[name].append(shape_err if e.ok else math.nan)
    stats = {}
    if th:
        stop.set()
        stats = queue.get(timeout=10)
        th.join()
    seg_name = (f"yolo/{seg.backend} {seg.precision}{'' if a.whole_frame else ' in a window around the plan'}"
                if a.yolo else "color")
    what = f"frames of {a.session} (judge: /sim/truth)" if a.session else \
        f"frames of {a.live}" if a.live else "clean renders"
    print(f"perception on {len(frames)} {what} ({a.threads} threads, refine={not a.no_refine}, segmenter={seg_name}, "
          f"regressor {reg.backend}{', beside a 500 Hz loop' if a.with_loop else ''})")
    for name in runs:
        if a.baseline or a.variant:
            print(f" {name}" + (f" (regressor torch{', fp32 segmenter on the whole frame' if a.yolo else ''})"
                                if name == "baseline" else ""))
        for k, v in T[name].items():
            if k in ("tracked", "track_lost"):     # flags, not times: how many frames
                print(f"  {k:14s} {len(v)} frames")
                continue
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
            cv, c1 = np.asarray(T[name]["cpu"]), np.asarray(T["this build"]["cpu"])
            print(f"  {name} / this build: mean x{tv.mean() / t1.mean():.2f}, "
                  f"p95 x{np.quantile(tv, 0.95) / np.quantile(t1, 0.95):.2f}; CPU mean x{cv.mean() / c1.mean():.2f}, "
                  f"p95 x{np.quantile(cv, 0.95) / np.quantile(c1, 0.95):.2f}")
            # equal? frame by frame, on the frames both are confident on
            ev, eb = np.asarray(err[name]) * 1000, np.asarray(err["this build"]) * 1000
            both = np.isfinite(ev) & np.isfinite(eb)
            d = ev[both] - eb[both]
            if len(d):
                print(f"  {name} - this build, shape error frame by frame on {int(both.sum())} frames: mean "
                      f"{d.mean():+.3f} mm, |d| p95 {np.quantile(np.abs(d), 0.95):.3f} mm, max {d.max():+.3f} mm; "
                      f"confident only here {int((np.isfinite(ev) & ~np.isfinite(eb)).sum())}, only in this build "
                      f"{int((~np.isfinite(ev) & np.isfinite(eb)).sum())}")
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
