"""Evaluation of the whole perception pipeline on a shapes dataset (the paper's §V).

Every frame of the dataset goes through ``Perception.process`` with its label as
the planned node, so the errors between S^ and S are the perception errors: the
shape error (m), the elastica error and the tangent error (rad), for the
refined estimate and for the ResNet alone (the paper's method), each as mean +-
std, median and p95, the paper's box plots (log scale, median and mean marked),
latency per step and frames per second. ``thresholds.yaml`` is derived from the
refined errors (weights 1/sigma, eps a quantile of the weighted error, N) and
stamped with the regressor's SHA-256.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from drivers.camera_model import PinholeCamera
from vision import thresholds as th
from vision.shape_dataset import LabelNode, dataset_kind, read_labels

NAMES = ("shape", "elastica", "tangent")


def job_of(label: dict):
    """The few job fields Perception reads, from a dataset label."""
    dlo = SimpleNamespace(free_length=float(label["L"]), thickness=float(label.get("thickness", 0.01)),
                          color_bgr=tuple(label.get("color_bgr", (60, 60, 200))), name=label.get("dlo", "strip"))
    return SimpleNamespace(dlo=dlo, surface=SimpleNamespace(height=float(label.get("surface_h", 0.0))),
                           direction=label.get("direction", "right"))


def summary(values) -> dict:
    v = np.asarray(values, float)
    ok = v[np.isfinite(v)]
    if ok.size == 0:
        return {"mean": math.nan, "std": math.nan, "median": math.nan, "p95": math.nan, "n": 0}
    return {"mean": float(ok.mean()), "std": float(ok.std()), "median": float(np.median(ok)),
            "p95": float(np.quantile(ok, 0.95)), "n": int(ok.size)}


def run_dataset(folder: str | Path, perception, limit: int | None = None, progress: bool = True) -> dict:
    """Per-frame records of a dataset run: errors (refined, resnet), timings, confidence, reason."""
    folder = Path(folder)
    if dataset_kind(folder) != "shapes":
        from planning.validate import ConfigError

        raise ConfigError(f"{folder}: eval-vision needs a shapes dataset of camera frames (fix: "
                          f"`dlo-cell dataset shapes {folder}`)")
    labels = read_labels(folder)[:limit]
    recs = []
    it = labels
    if progress:
        from tqdm import tqdm

        it = tqdm(labels, desc="eval", unit="frame", mininterval=1.0)
    for d in it:
        img = cv2.imread(str(folder / d["image"]), cv2.IMREAD_COLOR)
        node = LabelNode.from_label(d)
        est = perception.process(img, node, job_of(d))
        r = {"image": d["image"], "stage": int(d["stage"]), "observed_stage": int(est.stage),
             "path": d.get("path"), "confidence": float(est.confidence), "reason": est.reason,
             "timings": dict(est.timings), "refined": {n: float(est.errors[n]) for n in NAMES},
             "resnet": {n: float(est.resnet.get("errors", {}).get(n, math.nan)) for n in NAMES},
             "rms": float(est.rms), "explained": dict(getattr(est, "explained", None) or {}),
             "centreline_length": float(getattr(est, "centreline_length", math.nan) or math.nan)}
        recs.append(r)
    return {"records": recs, "n": len(recs)}


def report(run: dict, model_sha: str, quantile: float = 0.95, n_frames: int = 3) -> dict:
    recs = run["records"]
    out = {"frames": len(recs), "model_sha256": model_sha}
    conf = [r for r in recs if r["confidence"] >= 0.5]
    for mode in ("refined", "resnet"):
        out[mode] = {n: summary([r[mode][n] for r in recs]) for n in NAMES}
        # what the cell acts on: frames at or above its default min_confidence
        out[mode + "_confident"] = {n: summary([r[mode][n] for r in conf]) for n in NAMES}
    out["confident_frames"] = len(conf)
    steps = sorted({k for r in recs for k in r["timings"]})
    lat = {}
    for k in steps:
        v = np.array([r["timings"].get(k, math.nan) for r in recs], float) * 1000
        lat[k] = {"mean_ms": float(np.nanmean(v)), "p95_ms": float(np.nanquantile(v, 0.95))}
    out["latency"] = lat
    tot = np.array([r["timings"]["total"] for r in recs])
    out["fps"] = float(1.0 / tot.mean()) if len(tot) else math.nan
    out["low_confidence"] = int(sum(r["confidence"] < 0.5 for r in recs))
    reasons: dict = {}
    for r in recs:
        if r["reason"]:
            reasons[r["reason"].split(":")[0]] = reasons.get(r["reason"].split(":")[0], 0) + 1
    out["reasons"] = reasons
    out["stage_agreement"] = float(np.mean([r["stage"] == r["observed_stage"] for r in recs])) if recs else math.nan
    return out


def boxplots(run: dict, path: str | Path, title: str = "") -> Path:
    """The paper's 'three error distributions' (log scale; orange median, green mean triangle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = run["records"]
    fig, axes = plt.subplots(1, 3, figsize=(11, 4))
    units = {"shape": "m", "elastica": "", "tangent": "rad"}
    for ax, n in zip(axes, NAMES):
        data = []
        for mode in ("resnet", "refined"):
            v = np.array([r[mode][n] for r in recs], float)
            v = v[np.isfinite(v) & (v > 0)]
            data.append(v if v.size else np.array([np.nan]))
        # whiskers at the 5th/95th percentiles: exact zeros (a straight strip from the planned
        # base) would otherwise stretch the log axis over ten decades
        ax.boxplot(data, showmeans=True, whis=(5, 95), tick_labels=["ResNet", "ResNet+refine"],
                   meanprops={"marker": "^", "markerfacecolor": "green", "markeredgecolor": "green"})
        ax.set_yscale("log")
        ax.set_title(f"{n} error" + (f" [{units[n]}]" if units[n] else ""))
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(title or f"{len(recs)} frames")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def evaluate(folder: str | Path, perception, out_dir: str | Path, limit: int | None = None,
             quantile: float = 0.95, n_frames: int = 3, progress: bool = True,
             thresholds_path: str | Path | None = None) -> dict:
    """Run, summarise, plot and write thresholds.yaml; returns the report."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run = run_dataset(folder, perception, limit, progress)
    sha = perception.regressor.sha256 if perception.regressor is not None else "0" * 64
    rep = report(run, sha, quantile, n_frames)
    rep["dataset"] = str(folder)
    rep["segmenter"] = segmenter_provenance(perception)
    rep["wall_s"] = round(time.perf_counter() - t0, 1)
    good = [r for r in run["records"] if r["confidence"] >= 0.5]
    errs = {n: [r["refined"][n] for r in good] for n in NAMES}
    thr = th.derive(errs, sha, quantile=quantile, n_frames=n_frames,
                    stats={"dataset": str(folder), "frames_total": len(run["records"]),
                           "segmenter": rep["segmenter"]})
    tpath = Path(thresholds_path) if thresholds_path else out_dir / "thresholds.yaml"
    thr.save(tpath)
    rep["thresholds"] = {"path": str(tpath), **thr.to_dict()}
    boxplots(run, out_dir / "errors_boxplot.png", f"{Path(folder).name}: {len(run['records'])} frames")
    (out_dir / "report.json").write_text(json.dumps(rep, indent=1))
    with open(out_dir / "frames.jsonl", "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in run["records"])
    return rep


def segmenter_provenance(perception) -> dict:
    """Which segmenter made the frames' masks, as thresholds.yaml's stats record it."""
    seg = getattr(perception, "_segmenter", None)
    if seg is None or not hasattr(seg, "weights_path"):
        return {"kind": "color"}
    from vision.regressor import file_sha256

    return {"kind": "yolo", "sha256": file_sha256(seg.weights_path), "backend": seg.backend,
            "precision": getattr(seg, "precision", "fp32"), "window": bool(getattr(perception, "segment_window", False)),
            "precision_note": getattr(seg, "precision_note", "")}


def format_report(rep: dict) -> str:
    lines = [f"frames: {rep['frames']}  (low confidence: {rep['low_confidence']}, reasons: {rep['reasons']})"]
    for mode, label in (("resnet", "ResNet only (paper)"), ("refined", "ResNet + refinement")):
        lines.append(f"{label}:")
        for n, unit, sc in (("shape", "mm", 1000.0), ("elastica", "", 1.0), ("tangent", "rad", 1.0)):
            s = rep[mode][n]
            lines.append(f"  {n:8s} {s['mean'] * sc:8.4f} +- {s['std'] * sc:8.4f} {unit:3s} median "
                         f"{s['median'] * sc:8.4f}  p95 {s['p95'] * sc:8.4f}")
    if rep.get("confident_frames", rep["frames"]) < rep["frames"]:
        lines.append(f"frames with confidence >= 0.5 (what the cell acts on): {rep['confident_frames']}")
        for mode, label in (("resnet_confident", "  ResNet only"), ("refined_confident", "  ResNet + refinement")):
            s = rep[mode]
            lines.append(f"{label}: shape {s['shape']['mean'] * 1000:.3f} +- {s['shape']['std'] * 1000:.3f} mm "
                         f"(p95 {s['shape']['p95'] * 1000:.3f}), elastica {s['elastica']['mean']:.4f}, "
                         f"tangent {s['tangent']['mean']:.4f} rad (p95 {s['tangent']['p95']:.4f})")
    lat = rep["latency"]
    lines.append("latency (ms, mean / p95): " + ", ".join(f"{k} {v['mean_ms']:.1f}/{v['p95_ms']:.1f}"
                                                          for k, v in lat.items()))
    lines.append(f"fps: {rep['fps']:.1f}")
    if "thresholds" in rep:
        t = rep["thresholds"]
        lines.append(f"thresholds: eps {t['eps']:.3f}, N {t['n_frames']}, weights "
                     + ", ".join(f"{k} {v:.4g}" for k, v in t["weights"].items()) + f" -> {t['path']}")
    return "\n".join(lines)


def load_camera(folder: str | Path) -> PinholeCamera:
    p = Path(folder) / "camera.yaml"
    return PinholeCamera.from_yaml(p)
