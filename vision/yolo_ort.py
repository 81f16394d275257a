"""The segmenter's forward pass on ONNX Runtime, everything else ultralytics' own.

On this 2-core CPU the YOLOv8n-seg forward pass is most of a frame's perception time
(~40 of ~50 ms in torch at one thread); ONNX Runtime runs the same graph ~1.7x faster, the
whole segment call ~1.4x (bench/segmenter.py prints the ratio).
ultralytics can load an .onnx file itself, but then it picks ONNX Runtime's thread
count (all cores, which would starve the 500 Hz control process) and loses the
rectangular letterbox of the .pt path. So the network inside ultralytics' predictor is
swapped for :class:`OrtNet`: the letterbox, NMS, mask assembly and Results are
unchanged, only the convolution graph runs in ONNX Runtime with our session options.

The .onnx file is exported from the shipped .pt once (ultralytics export, offline, ~2 s)
into the cache of vision.ort_runtime, keyed by the weights' SHA-256; the .pt stays the
shipped artefact (fine-tuning starts from it).
"""
from __future__ import annotations

from pathlib import Path

from vision.ort_runtime import available, cached, cached_session

__all__ = ["OrtNet", "available", "graph_name", "install", "ort_session"]


def ort_session(weights_path: Path, sha256: str, threads: int = 1, precision: str = "fp32"):
    """An ONNX Runtime session of the YOLO weights at ``weights_path``, from the cached export their
    SHA-256 names (exported now when it is missing or damaged); ``precision="int8"``: the graph
    quantized by vision.yolo_int8 (made from that export, cached beside it)."""
    if precision not in ("fp32", "int8"):
        raise ValueError(f"segmenter precision {precision!r} (use fp32 | int8)")

    def export(tmp: Path) -> Path:
        # from a private copy: ultralytics writes the .onnx beside its input
        import shutil

        from vision.yolo_offline import ultralytics_offline
        src = tmp / "segmenter.pt"
        shutil.copyfile(weights_path, src)
        return Path(ultralytics_offline().YOLO(str(src), task="segment").export(
            format="onnx", dynamic=True, simplify=False, opset=17, half=False, device="cpu", verbose=False))

    name = graph_name(sha256, "fp32")
    if precision == "fp32":
        return cached_session(name, export, threads)
    from vision import yolo_int8

    def export_int8(tmp: Path) -> Path:
        return yolo_int8.quantize(cached(name, export), tmp)

    return cached_session(graph_name(sha256, "int8"), export_int8, threads)


def graph_name(sha256: str, precision: str) -> str:
    """The cache name of the weights' graph: their hash, and for int8 the quantizer recipe's version."""
    if precision == "fp32":
        return f"segmenter-{sha256[:16]}.onnx"
    from vision import yolo_int8

    return f"segmenter-{sha256[:16]}-{yolo_int8.RECIPE}.onnx"


class OrtNet:
    """Stands in for the torch network inside ultralytics' PyTorch backend: same input (B, 3, H, W)
    float tensor in [0, 1], same (predictions, prototypes) output, computed by ONNX Runtime."""

    def __init__(self, session):
        self.session = session
        self.input_name = session.get_inputs()[0].name
        self.output_names = [o.name for o in session.get_outputs()]

    def __call__(self, im, *args, **kwargs):
        import torch

        outs = self.session.run(self.output_names, {self.input_name: im.detach().cpu().float().numpy()})
        return tuple(torch.from_numpy(o) for o in outs)


def install(yolo_model, predict_once, session) -> OrtNet:
    """Swap the forward pass of ``yolo_model``'s predictor for ONNX Runtime ``session``.
    ``predict_once`` runs one prediction so that ultralytics has built its predictor and backend."""
    predict_once()
    backend = yolo_model.predictor.model.backend
    net = OrtNet(session)
    backend.model = net
    backend.base_model = False       # a foreign module: the backend calls it with the image only
    return net
