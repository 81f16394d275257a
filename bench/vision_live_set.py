"""Shapes dataset as the cell sees it: planned paths of one job, rendered through the mock
camera of cell.build (its pose and framing) in the mock camera's default render style (clutter,
lighting, texture, noise). For `dlo-cell eval-vision` and the live-style models/thresholds.yaml.

    .venv/bin/python -m bench.vision_live_set runs/datasets/live_default --paths 8 --n 300
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from cell.build import mock_camera_model
from cell.config import load_config
from planning.job import load_job
from vision import shape_dataset as sd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--job", default="config/jobs/default.yaml")
    ap.add_argument("--config", default="config/mock.yaml")
    ap.add_argument("--paths", type=int, default=8)
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--seed", type=int, default=11)
    a = ap.parse_args()
    out = Path(a.out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    job = load_job(a.job)
    cam = mock_camera_model(job, load_config(a.config))
    cam.to_yaml(out / "camera.yaml")
    rng = np.random.default_rng(a.seed)
    t0 = time.perf_counter()
    triples = sd.sample_paths([job], a.paths, a.n, rng, log=None)
    labels = []
    for i, (j, node, path) in enumerate(triples):
        img, _ = sd.render(cam, j, node, np.random.default_rng(a.seed * 1_000_003 + i), style=None)
        name = f"images/{i:06d}.png"
        cv2.imwrite(str(out / name), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        d = sd.label_of(j, node, name)
        d["path"] = int(path)
        labels.append(d)
    sd._write_labels(out / "labels.jsonl", labels)
    meta = {"kind": "shapes", "n": len(labels), "seed": a.seed, "paths": a.paths, "clean": False,
            "source": f"planning.planner paths of {a.job}, camera of cell.build.mock_camera_model ({a.config})",
            "seconds": round(time.perf_counter() - t0, 1)}
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
