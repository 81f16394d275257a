"""The off-plan finger checks (vision.pipeline END_GAP_OFF_PLAN, END_ANGLE_OFF_PLAN) on and off, the
same frames in one process: usable share, confident shape error and confident frames > 10 mm.

    .venv/bin/python bench/perception_offplan.py runs/datasets/heldout3/cam0:60:none,lookalike,decoy \\
        runs/datasets/protocol_clean:120:none runs/yellow_cheese-....mcap [--out FRAMES.jsonl]

Each argument is a shapes folder ``FOLDER:N:FAULTS`` (its first N frames, each with every fault of
bench/perception_hard.py listed: none, dim, blur, occluded, lookalike, decoy) or a dry-run session
``.mcap`` (its first 150 stage II/III frames, judged against ``/sim/truth``). Each frame is perceived
twice, the two checks off ("before") and on ("after"), YOLO int8 and the shipped models. The judge is
the folder's rendered labels (our renderer) or the session's simulated strip.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
BAD_MM = 10.0


def frames(spec: str):
    """(tag, image, node, job, judge(estimate) -> m, camera) of one argument."""
    import cv2

    from vision import shape_dataset as sd
    from vision.errors import shape_error
    from vision.eval import job_of, load_camera

    if spec.endswith(".mcap"):
        sys.path.append(str(REPO / "bench"))
        from perception import session_frames

        fr, nodes, cam, truths = session_frames(Path(spec), 150)
        for k, (f, (job, node), tr) in enumerate(zip(fr, nodes, truths)):
            yield f"{Path(spec).name}:{k}", f, node, job, (lambda e, tr=tr: shape_error(np.asarray(e.shape, float), tr)), cam
        return
    from bench.perception_hard import FAULTS, perturb

    folder, n, faults = spec.split(":")
    folder = Path(folder)
    cam = load_camera(folder)
    for i, d in enumerate(sd.read_labels(folder)[: int(n)]):
        img = cv2.imread(str(folder / d["image"]), cv2.IMREAD_COLOR)
        node, job = sd.LabelNode.from_label(d), job_of(d)
        shp = np.asarray(node.shape, float)
        px, wpx = cam.project(shp[:, :2]), job.dlo.thickness / cam.metres_per_pixel(shp[50, :2])
        for f in faults.split(","):
            im = perturb(img, f, px, wpx, job.dlo.color_bgr, np.random.default_rng([5, i, FAULTS.index(f)]))
            yield f"{folder.parent.name}/{folder.name}:{f}:{i}", im, node, job, (lambda e: e.errors["shape"]), cam


def summary(recs: list[dict], when: str) -> str:
    c = [r for r in recs if r[f"ok_{when}"]]
    e = np.array([r[f"err_{when}"] for r in c])
    if not len(c):
        return f"0/{len(recs)} usable"
    return (f"{len(c)}/{len(recs)} usable ({100 * len(c) / len(recs):.1f} %), mean {e.mean():.2f} / p95 "
            f"{np.quantile(e, 0.95):.2f} mm, > {BAD_MM:.0f} mm: {int((e > BAD_MM).sum())}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("specs", nargs="+", help="FOLDER:N:FAULTS or SESSION.mcap")
    ap.add_argument("--out", default=None, help="write one JSON line per frame here")
    ap.add_argument("--models", default=str(REPO / "models"))
    a = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    from vision import pipeline as pl
    from vision import regressor as rg
    from vision.segment import YoloSegmenter

    seg = YoloSegmenter(Path(a.models) / "segmenter.pt", precision="int8")
    reg = rg.load(Path(a.models) / "regressor.pt", threads=1)
    out = open(a.out, "w") if a.out else None
    recs: list[dict] = []
    percs: dict = {}
    for spec in a.specs:
        for tag, im, node, job, judge, cam in frames(spec):
            P = percs.setdefault(id(cam), pl.Perception(None, cam, seg, regressor=reg, threads=1))
            keep = pl.END_GAP_OFF_PLAN, pl.END_ANGLE_OFF_PLAN
            pl.END_GAP_OFF_PLAN = pl.END_ANGLE_OFF_PLAN = math.inf
            b = P.process(im, node, job)
            pl.END_GAP_OFF_PLAN, pl.END_ANGLE_OFF_PLAN = keep
            e = P.process(im, node, job)
            r = {"set": tag, "ok_before": bool(b.ok), "err_before": float(judge(b)) * 1000, "ok_after": bool(e.ok),
                 "err_after": float(judge(e)) * 1000, "reason_after": e.reason, "stage": int(e.stage),
                 "plan_stage": int(node.stage), "explained": e.explained}
            recs.append(r)
            if out:
                out.write(json.dumps(r) + "\n")
                out.flush()
    groups: dict = {}
    for r in recs:
        parts = r["set"].split(":")
        groups.setdefault(":".join(parts[:2]) if len(parts) > 2 else parts[0], []).append(r)
    print("judge: the folders' rendered labels (our renderer) / the sessions' /sim/truth; YOLO int8")
    for k, rs in groups.items():
        print(f"{k:36s} before {summary(rs, 'before')}\n{'':36s} after  {summary(rs, 'after')}")
    lost = [r for r in recs if r["ok_before"] and not r["ok_after"]]
    print(f"turned unusable: {len(lost)} ({sum(r['err_before'] > BAD_MM for r in lost)} of them > {BAD_MM:.0f} mm)")
    for r in lost:
        print(f"  {r['set']}: {r['err_before']:.1f} mm; {r['reason_after']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
