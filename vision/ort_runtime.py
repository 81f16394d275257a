"""ONNX Runtime for the perception networks: availability, the export cache, one-thread sessions.

Both networks are exported from their shipped torch files once, offline, into a cache folder
(``runs/cache``, or ``$DLO_CELL_CACHE``) under a name that carries the weights' SHA-256, so a
cached graph can never belong to other weights; the torch files stay the shipped artefacts.
Sessions take the thread count we give (ONNX Runtime's default, all cores, would starve the
500 Hz control process).
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def available() -> bool:
    try:
        import onnx  # noqa: F401  (the exports need it)
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def cache_dir() -> Path:
    base = Path(os.environ.get("DLO_CELL_CACHE", REPO / "runs" / "cache"))
    try:
        base.mkdir(parents=True, exist_ok=True)
        if os.access(base, os.W_OK):
            return base
    except OSError:
        pass
    d = Path(tempfile.gettempdir()) / f"dlo-cell-cache-{os.getuid()}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def cached(name: str, export) -> Path:
    """``cache_dir() / name``, made by ``export(tmp_path)`` when it is not there yet; written
    under a temporary name and renamed, so a parallel process never reads half a file."""
    out = cache_dir() / name
    if out.is_file() and out.stat().st_size > 1000:
        return out
    with tempfile.TemporaryDirectory() as tmp:
        made = Path(export(Path(tmp)))
        part = out.with_suffix(f".{os.getpid()}.part")
        shutil.copyfile(made, part)
        part.replace(out)
    return out


def session(onnx_path: Path, threads: int = 1, optimization=None):
    """An ONNX Runtime CPU session that runs on ``threads`` threads, sequentially; ``optimization``
    an ``onnxruntime.GraphOptimizationLevel`` (None: ONNX Runtime's default, all)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    if optimization is not None:
        so.graph_optimization_level = optimization
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])


def cached_session(name: str, export, threads: int = 1):
    """``session`` of the cached graph ``name``; a cached file ONNX Runtime cannot load (a disk
    that filled up mid-copy, another version's file) is exported again once."""
    path = cached(name, export)
    try:
        return session(path, threads)
    except Exception:  # noqa: BLE001 - onnxruntime raises its own types for a bad graph
        path.unlink(missing_ok=True)
        return session(cached(name, export), threads)
