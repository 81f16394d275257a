"""The segmenter's graph in 8-bit integers (ONNX Runtime static quantization), made offline.

On this CPU the int8 graph runs the YOLOv8n-seg forward pass about twice as fast as the fp32
one at one thread (bench/segmenter.py --precision int8 prints both on the same frames, with the
masks' agreement). It is derived from the fp32 export of the shipped .pt, never shipped itself:
made once into the cache of vision.ort_runtime under a name that carries the weights' SHA-256
and this recipe's version, so it cannot belong to other weights or an older recipe.

The recipe (onnxruntime.quantization, QDQ, weights int8 per channel, activations uint8 min-max):
the backbone, the neck and the head's hidden convolutions are quantized; the head's last 1x1
convolutions and everything after them stay in float. Those outputs share one tensor (box
coordinates in pixels beside class scores in [0, 1] and mask coefficients): one 8-bit scale for
them all rounds every score to 0. Calibration frames come from the segmenter's own training
renderer (vision.frame_dataset) with a fixed seed, as whole frames and as windows the cell
passes (vision.segment.snap_roi), so the same weights always give the same graph.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

RECIPE = "q8r1"           # bump when the recipe below changes: the cache name carries it
CALIB_SEED = 7_777        # differs from the training (0) and bench (12345) seeds
N_CALIB = 48


def float_nodes(graph_nodes) -> list[str]:
    """Names of the nodes left in float: the head module (the last ``/model.N/``) but its
    prototype branch and the hidden convolutions of its box, class and mask-coefficient towers."""
    idx = [int(m.group(1)) for n in graph_nodes if (m := re.match(r"/model\.(\d+)/", n.name))]
    if not idx:
        raise ValueError("segmenter graph: no /model.N/ nodes (not an ultralytics export)")
    head = f"/model.{max(idx)}/"

    def quantized(n) -> bool:
        return n.name.startswith(head + "proto/") or (
            n.op_type == "Conv" and re.search(r"/cv[234]\.\d+\.[01]/", n.name) is not None)

    return [n.name for n in graph_nodes if n.name.startswith(head) and not quantized(n)]


def letterbox(bgr: np.ndarray, imgsz: int, stride: int = 32) -> np.ndarray:
    """(1, 3, H, W) float32 RGB in [0, 1] as ultralytics' predictor feeds the network: its own
    rectangular LetterBox (the long side scaled to ``imgsz``, grey padding to whole strides)."""
    from vision.yolo_offline import ultralytics_offline

    ultralytics_offline()
    from ultralytics.data.augment import LetterBox

    im = LetterBox(new_shape=(imgsz, imgsz), auto=True, stride=stride)(image=bgr)
    return np.ascontiguousarray(im[..., ::-1].transpose(2, 0, 1)[None], dtype=np.float32) / 255.0


def calibration_inputs(imgsz: int = 320, n: int = N_CALIB, seed: int = CALIB_SEED) -> list[np.ndarray]:
    """Network inputs from rendered frames like the training set's: every other one whole, the
    rest a window of whole strides around the strip (what the cell passes)."""
    from vision import frame_dataset as fd
    from vision.segment import mask_box, snap_roi

    profiles = fd.food_profiles()
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        # rendered at the network's own scale, so a window keeps it at its own long side
        fr = fd.render_frame(rng, profiles, size=(imgsz, imgsz * 3 // 4), n_strips=(0, 1, 1, 1, 2)[i % 5])
        img = fr.image
        win = None
        box = mask_box(fr.masks[0]) if i % 2 and fr.masks else None
        if box is not None:
            g = rng.uniform(8, 48)
            win = snap_roi((box[0] - g, box[1] - g, box[2] + g, box[3] + g), img.shape[:2], 1.0)
        if win is not None:
            img = np.ascontiguousarray(img[win[1]:win[3], win[0]:win[2]])
        out.append(letterbox(img, max(img.shape[:2]) if win is not None else imgsz))
    return out


def quantize(fp32_onnx: Path, out_dir: Path, imgsz: int = 320) -> Path:
    """Write the int8 graph of ``fp32_onnx`` into ``out_dir``; returns its path."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = out_dir / "segmenter_pre.onnx"
    quant_pre_process(str(fp32_onnx), str(pre), skip_symbolic_shape=True)
    model = onnx.load(str(pre))
    name = model.graph.input[0].name
    inputs = calibration_inputs(imgsz)

    class Frames(CalibrationDataReader):
        def __init__(self):
            self._it = iter(inputs)

        def get_next(self):
            x = next(self._it, None)
            return None if x is None else {name: x}

    out = out_dir / "segmenter_int8.onnx"
    quantize_static(str(pre), str(out), Frames(), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    nodes_to_exclude=float_nodes(model.graph.node))
    return out
