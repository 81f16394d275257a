"""Whole-frame CPU A/B of perception code at another commit against this tree, in one process.

    .venv/bin/python bench/perception_ab_code.py --commit 9fe49c5~1 [--frames 150] [--session SESSION.mcap]

The modules named by ``--module`` (default: vision/refine.py and vision/medial_axis.py, with the
functions ``--swap`` lists) are loaded as they were at ``--commit`` (``git show``), and each frame is
perceived with their functions and with this tree's, alternating which goes first, by the same
Perception (YOLO int8, shipped models, one thread). Prints CPU (process time) and wall per frame and
whether the estimates are identical. Frames: clean renders of sampled planner nodes, or a dry-run
session's stage II/III frames.
"""
from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SWAP = ("vision.refine:fit", "vision.medial_axis:_extend_to_boundary")


def old_module(commit: str, dotted: str):
    path = dotted.replace(".", "/") + ".py"
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{commit}:{path}"], capture_output=True, text=True,
                         check=True).stdout
    f = Path(tempfile.mkdtemp()) / Path(path).name
    f.write_text(src)
    name = f"_old_{dotted.replace('.', '_')}"
    spec = importlib.util.spec_from_file_location(name, f)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commit", required=True)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--session", default=None)
    ap.add_argument("--swap", action="append", default=None, metavar="MODULE:FUNCTION")
    a = ap.parse_args(argv)
    import importlib

    from drivers.sim.render import RenderStyle
    from vision import regressor as rg
    from vision import shape_dataset as sd
    from vision.pipeline import Perception
    from vision.segment import YoloSegmenter

    swaps = []
    for s in a.swap or SWAP:
        mod, fn = s.split(":")
        swaps.append((importlib.import_module(mod), fn, getattr(old_module(a.commit, mod), fn)))
    new = [getattr(m, fn) for m, fn, _ in swaps]
    old = [o for _, _, o in swaps]

    def use(fns):
        for (m, fn, _), f in zip(swaps, fns):
            setattr(m, fn, f)

    if a.session:
        sys.path.append(str(REPO / "bench"))
        from perception import session_frames

        frames, nodes, cam, _ = session_frames(Path(a.session), a.frames)
    else:
        nodes = sd.sample_nodes(sd.default_jobs(), a.frames, np.random.default_rng(0))
        cam = sd.dataset_camera(nodes)
        frames = [sd.render(cam, j, n, np.random.default_rng(i), style=RenderStyle.clean())[0]
                  for i, (j, n) in enumerate(nodes)]
    models = REPO / "models"
    p = Perception(None, cam, YoloSegmenter(models / "segmenter.pt", threads=1, precision="int8"),
                   regressor=rg.load(models / "regressor.pt", threads=1, backend="auto"), threads=1)
    for i in range(3):
        p.process(frames[i], nodes[i][1], nodes[i][0])
    T = {"old": [], "new": []}
    W = {"old": [], "new": []}
    same = 0
    for k, (f, (j, n)) in enumerate(zip(frames, nodes)):
        res = {}
        for name, fns in ((("old", old), ("new", new)) if k % 2 else (("new", new), ("old", old))):
            use(fns)
            c, w = time.process_time(), time.perf_counter()
            res[name] = p.process(f, n, j)
            T[name].append((time.process_time() - c) * 1000)
            W[name].append((time.perf_counter() - w) * 1000)
        use(new)
        same += int(np.array_equal(res["old"].shape, res["new"].shape)
                    and res["old"].confidence == res["new"].confidence)
    for name in T:
        t, w = np.array(T[name]), np.array(W[name])
        print(f"{name} ({a.commit if name == 'old' else 'this tree'}): CPU mean {t.mean():.1f} p95 "
              f"{np.quantile(t, .95):.1f} ms; wall mean {w.mean():.1f} p95 {np.quantile(w, .95):.1f} ms")
    print(f"new/old CPU mean x{np.mean(T['new']) / np.mean(T['old']):.3f} p95 "
          f"x{np.quantile(T['new'], .95) / np.quantile(T['old'], .95):.3f}; identical estimates {same}/{len(frames)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
