"""The regressor's forward pass on ONNX Runtime: the torch network's outputs, a cache named by the
file's hash, the cell's default, and a clear error for a backend that cannot be had."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planning.validate import ConfigError
from vision import regressor as rg

REPO = Path(__file__).resolve().parent.parent
MODEL = REPO / "models" / "regressor.pt"
needs_model = pytest.mark.skipif(not MODEL.is_file(), reason="models/regressor.pt absent")


def _images(n: int, size: int) -> np.ndarray:
    """Skeleton-like images: a few random thick polylines on black."""
    import cv2

    rng = np.random.default_rng(0)
    out = np.zeros((n, size, size), np.float32)
    for i in range(n):
        pts = np.cumsum(rng.normal(0, size / 8, (6, 2)), 0) + size / 2
        cv2.polylines(out[i], [np.round(pts).astype(np.int32)], False, 1.0, 2)
    return out


@needs_model
def test_onnxruntime_gives_the_torch_outputs_and_caches_by_hash(tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime")
    monkeypatch.setenv("DLO_CELL_CACHE", str(tmp_path))
    ref = rg.load(MODEL, backend="torch")
    ort = rg.load(MODEL, backend="onnxruntime")
    assert (ref.backend, ort.backend) == ("torch", "onnxruntime")
    assert [p.name for p in tmp_path.glob("regressor-*.onnx")] == [f"regressor-{ort.sha256[:16]}.onnx"]
    x = _images(8, ref.img_size)
    a, b = ref.predict(x), ort.predict(x)
    assert a.shape == b.shape == (8, rg.N_OUT)
    assert np.abs(a - b).max() < 1e-4
    assert np.allclose(ort.predict(x[0]), a[:1], atol=1e-4)       # one (S, S) image, as characterize calls it
    again = rg.load(MODEL, backend="auto")                         # the cached graph, no second export
    assert again.backend == "onnxruntime" and len(list(tmp_path.glob("regressor-*.onnx"))) == 1


@needs_model
def test_the_cells_perception_runs_the_regressor_on_onnxruntime(tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime")
    monkeypatch.setenv("DLO_CELL_CACHE", str(tmp_path))
    from drivers.camera_model import looking_at_plane
    from vision.pipeline import Perception

    cam = looking_at_plane((-0.1, 0.2, -0.02, 0.2), width=320, height=240)
    p = Perception(REPO / "models", cam, segmenter=object(), threads=1)
    assert p.regressor.backend == "onnxruntime"


def test_an_unknown_or_missing_backend_is_a_config_error(monkeypatch):
    with pytest.raises(ConfigError, match="backend"):
        rg.load(MODEL, backend="tensorrt")
    if MODEL.is_file():
        from vision import ort_runtime

        monkeypatch.setattr(ort_runtime, "available", lambda: False)
        assert rg.load(MODEL, backend="auto").backend == "torch"
        with pytest.raises(ConfigError, match="onnxruntime"):
            rg.load(MODEL, backend="onnxruntime")


@needs_model
def test_a_damaged_cached_graph_is_exported_again(tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime")
    monkeypatch.setenv("DLO_CELL_CACHE", str(tmp_path))
    first = rg.load(MODEL, backend="onnxruntime")
    (cached,) = tmp_path.glob("regressor-*.onnx")
    cached.write_bytes(b"\x00not a graph" * 200)
    again = rg.load(MODEL, backend="onnxruntime")
    x = _images(2, first.img_size)
    assert np.abs(again.predict(x) - first.predict(x)).max() < 1e-6
    assert cached.stat().st_size > 10_000
