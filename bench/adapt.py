"""The adaptation's gain (vision/adapt.py) on scenes the models were not trained on.

    .venv/bin/python bench/adapt.py [--frames 40] [--scenes spinach,beet,grey] [--no-yolo] [--load-frames 3]

Each scene renders one job's strip in a colour, texture and light far from the four profiles
(SCENES below; the renderer is the mock camera's, drivers/sim/render.py, one static scene per
run), while perception is given the job as the profile describes it. LOAD's frames (the strip
hanging at the job's stage-I node, the pose the robot knows) teach the appearance; then the same
frames of stages I-III (not the learning ones) go through Perception without and with it,
interleaved. The judge is the rendered node (the shape the renderer drew). Reported: usable
frames (confident, no reason: the "never confidently wrong" checks of vision/explain.py stay on),
their shape error mean / p95, confident frames off by more than 10 mm, and the frames the
adapted model segmented.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim.render import RenderStyle, SceneRenderer
from vision import adapt as ad
from vision import regressor as rg
from vision import shape_dataset as sd
from vision.pipeline import Perception

# food colours and light none of the four profiles (salmon, steak, bass, cheese) has
SCENES = {
    "spinach": dict(job="salmon", color=(60, 125, 45), style=dict(texture=0.35, gain=(0.55, 0.7))),
    "beet": dict(job="steak", color=(110, 35, 120), style=dict(texture=0.25, gradient=0.45, blur_sigma=(0.5, 1.5))),
    "grey": dict(job="bass_fillet", color=(125, 128, 130), style=dict(texture=0.2, gain=(0.5, 0.6))),
    # the profile's own salmon under a blue light (every channel of the frame scaled: B, G, R)
    "bluelight": dict(job="salmon", color=None, tint=(1.45, 0.9, 0.5), style=dict(texture=0.2)),
    # the profile's cheese under a dim red light
    "dimred": dict(job="yellow_cheese", color=None, tint=(0.25, 0.35, 0.8), style=dict(texture=0.2)),
}


def scene_frames(name: str, n: int, n_load: int, seed: int):
    sc = SCENES[name]
    jobs = [j for j in sd.default_jobs() if j.dlo.name == sc["job"]] or sd.default_jobs()
    job = jobs[0]
    rng = np.random.default_rng(seed)
    load_node = sd.sample_nodes([job], 1, rng, stage_mix=(1.0, 0.0, 0.0))[0][1]
    nodes = [nd for _, nd in sd.sample_nodes([job], n, rng)]
    cam = sd.dataset_camera([(job, nd) for nd in nodes + [load_node]])
    seen = dataclasses.replace(job.dlo, color_bgr=tuple(sc["color"] or job.dlo.color_bgr))
    style = RenderStyle().with_(**sc["style"])
    r = SceneRenderer(cam, seen, tray=(job.surface.height, (-1.0, 1.0)), style=style, rng=np.random.default_rng(seed))
    tint = np.asarray(sc.get("tint", (1.0, 1.0, 1.0)), np.float32)

    def lit(img):
        return np.clip(img * tint, 0, 255).astype(np.uint8)

    load = [lit(r.render(load_node.shape, load_node.gripper, np.random.default_rng(1000 + i))[0]) for i in range(n_load)]
    test = [lit(r.render(nd.shape, nd.gripper, np.random.default_rng(i))[0]) for i, nd in enumerate(nodes)]
    return job, cam, load_node, load, nodes, test


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--load-frames", type=int, default=3)
    ap.add_argument("--no-yolo", action="store_true", help="the colour segmenter instead of models/segmenter.pt")
    ap.add_argument("--precision", choices=("int8", "fp32"), default="int8")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--models", default=str(Path(__file__).resolve().parents[1] / "models"))
    a = ap.parse_args()
    seg = None
    if not a.no_yolo:
        from vision.segment import YoloSegmenter
        seg = YoloSegmenter(Path(a.models) / "segmenter.pt", threads=1, precision=a.precision)
    reg = rg.load(Path(a.models) / "regressor.pt", threads=1, backend="auto")
    print(f"segmenter {'colour' if seg is None else f'yolo {seg.precision}'}; judge: the rendered node "
          f"(drivers/sim/render.py SceneRenderer)")
    tot = {k: [0, 0, 0, []] for k in ("before", "after")}
    for name in a.scenes.split(","):
        if name not in SCENES:
            ap.error(f"--scenes: unknown scene {name!r} (use {', '.join(SCENES)})")
        job, cam, load_node, load, nodes, test = scene_frames(name, a.frames, a.load_frames, a.seed)
        t0 = time.perf_counter()
        try:
            model = ad.learn(load, [load_node.shape] * len(load), cam, job.dlo,
                             grippers=[load_node.gripper] * len(load), source=f"bench scene {name}")
        except ValueError as e:
            print(f"{name}: {e}")
            continue
        t_learn = time.perf_counter() - t0
        runs = {"before": Perception(None, cam, seg, regressor=reg, appearance=[]),
                "after": Perception(None, cam, seg, regressor=reg, appearance=model)}
        res = {k: [] for k in runs}
        for img, nd in zip(test, nodes):
            for k, p in runs.items():     # interleaved: both see the same load of the host
                e = p.process(img, nd, job)
                res[k].append((e.ok, e.errors.get("shape", math.nan), e.timings.get("adapted", -1.0),
                               e.timings.get("total", math.nan)))
        print(f"{name}: strip {SCENES[name]['color'] or 'as profiled'}, light {SCENES[name].get('tint', 'white')}, as {job.dlo.name} {tuple(job.dlo.color_bgr)}; model "
              f"{'ok' if model.ok else 'NOT USED'} ({model.note}; IoU {model.fit_iou:.2f}, scene taken "
              f"{100 * model.bg_false:.2f} %, learned in {t_learn * 1000:.0f} ms)")
        for k, rows in res.items():
            ok = [r for r in rows if r[0]]
            e = np.array([r[1] for r in ok]) * 1000
            n_ad = sum(1 for r in rows if r[2] == 1.0)
            t = np.array([r[3] for r in rows]) * 1000
            big = int((e > 10).sum())
            tot[k][0] += len(ok)
            tot[k][1] += len(rows)
            tot[k][2] += big
            tot[k][3] += list(e)
            stats = f"mean {e.mean():.2f} mm, p95 {np.quantile(e, 0.95):.2f} mm" if len(e) else "-"
            print(f"  {k:6s} usable {len(ok)}/{len(rows)}; shape error {stats}; confident > 10 mm: {big}; "
                  f"segmented by the adapted model: {n_ad}; time/frame mean {t.mean():.0f} ms")
    for k, (ok, n, big, e) in tot.items():
        e = np.asarray(e)
        stats = f"mean {e.mean():.2f} mm, p95 {np.quantile(e, 0.95):.2f} mm" if len(e) else "-"
        print(f"all {k:6s} usable {ok}/{n} ({100 * ok / max(1, n):.0f} %); {stats}; confident > 10 mm: {big}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
