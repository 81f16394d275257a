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
into a cache folder keyed by the weights' SHA-256, so it can never belong to other weights;
the .pt stays the shipped artefact (fine-tuning starts from it).
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def available() -> bool:
    try:
        import onnx  # noqa: F401  (the export needs it)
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


def onnx_for(weights_path: Path, sha256: str) -> Path:
    """The cached ONNX export of the YOLO weights at ``weights_path`` (their SHA-256 names it)."""
    out = cache_dir() / f"segmenter-{sha256[:16]}.onnx"
    if out.is_file() and out.stat().st_size > 1000:
        return out
    # export from a private copy: ultralytics writes the .onnx beside its input
    with tempfile.TemporaryDirectory() as tmp:
        import shutil

        from vision.yolo_offline import ultralytics_offline
        ul = ultralytics_offline()
        src = Path(tmp) / "segmenter.pt"
        shutil.copyfile(weights_path, src)
        made = Path(ul.YOLO(str(src), task="segment").export(format="onnx", dynamic=True, simplify=False,
                                                              opset=17, half=False, device="cpu", verbose=False))
        part = out.with_suffix(".part")
        shutil.copyfile(made, part)
        part.replace(out)            # atomic: a parallel process never reads half a file
    return out


class OrtNet:
    """Stands in for the torch network inside ultralytics' PyTorch backend: same input (B, 3, H, W)
    float tensor in [0, 1], same (predictions, prototypes) output, computed by ONNX Runtime."""

    def __init__(self, onnx_path: Path, threads: int = 1):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = max(1, int(threads))
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name
        self.output_names = [o.name for o in self.session.get_outputs()]

    def __call__(self, im, *args, **kwargs):
        import torch

        outs = self.session.run(self.output_names, {self.input_name: im.detach().cpu().float().numpy()})
        return tuple(torch.from_numpy(o) for o in outs)


def install(yolo_model, predict_once, onnx_path: Path, threads: int = 1) -> OrtNet:
    """Swap the forward pass of ``yolo_model``'s predictor for ONNX Runtime. ``predict_once``
    runs one prediction so that ultralytics has built its predictor and backend."""
    predict_once()
    backend = yolo_model.predictor.model.backend
    net = OrtNet(onnx_path, threads=threads)
    backend.model = net
    backend.base_model = False       # a foreign module: the backend calls it with the image only
    return net
