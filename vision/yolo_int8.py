"""The segmenter's graph in 8-bit integers (ONNX Runtime static quantization), made offline.

The int8 graph runs the YOLOv8n-seg forward pass faster than the fp32 one at one thread
(bench/segmenter.py --precision int8 prints both on the same frames, with the masks' agreement).
It is derived from the fp32 export of the shipped .pt, never shipped itself: made once into the
cache of vision.ort_runtime under a name that carries the weights' SHA-256 and this recipe's
version, so it cannot belong to other weights or an older recipe.

The recipe (onnxruntime.quantization, QDQ, weights int8 per channel in 7 bits, activations uint8
min-max): the backbone, the neck and the head's hidden convolutions are quantized; the head's last
1x1 convolutions and everything after them stay in float. Those outputs share one tensor (box
coordinates in pixels beside class scores in [0, 1] and mask coefficients): one 8-bit scale for
them all rounds every score to 0. Calibration frames come from the segmenter's own training
renderer (vision.frame_dataset) with a fixed seed, as whole frames and as windows the cell
passes (vision.segment.snap_roi), so the same weights always give the same graph.

Why 7-bit weights (``reduce_range``): without VNNI (AVX2 only) ONNX Runtime's u8 x s8 kernels
add pairs of products in int16 (vpmaddubsw), which saturates above 32767 = 2 x 255 x 64.25, so
full 8-bit weights gave other detections on such a CPU than on a VNNI one (a strip found in one
graph and not in the other). Weights in [-64, 64] keep every pair sum exact, so the integer
arithmetic is the same on every x86 kernel; ``fused_matches_reference`` checks it against the
graph's own float reference (its Q/DQ nodes run unfused). ``check`` compares the int8 graph with
the fp32 one on calibration frames: vision.segment runs it at start and falls back to fp32 when
they disagree, so perception never depends on the CPU silently.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

RECIPE = "q8r2"           # bump when the recipe below changes: the cache name carries it
CALIB_SEED = 7_777        # differs from the training (0) and bench (12345) seeds
N_CALIB = 48
N_CHECK = 12              # calibration frames the start-up check compares the graphs on
# the start-up check's tolerances: a detection's score, and its mask on the prototype grid
CHECK_SCORE_TOL = 0.10
CHECK_MASK_IOU = 0.80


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
    # reduce_range: 7-bit weights, exact on AVX2's saturating u8s8 kernels (the module doc)
    quantize_static(str(pre), str(out), Frames(), quant_format=QuantFormat.QDQ, per_channel=True,
                    reduce_range=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    nodes_to_exclude=float_nodes(model.graph.node))
    return out


@dataclass
class GraphCheck:
    """The int8 graph against the fp32 one on ``n`` network inputs."""
    ok: bool
    n: int
    bad: list[int]                 # inputs on which they disagree
    worst_score_diff: float        # the largest |top score int8 - top score fp32|
    worst_mask_iou: float          # the lowest IoU of the top detection's masks (1 when none)
    cpu: str = ""

    def summary(self) -> str:
        return (f"{self.n - len(self.bad)}/{self.n} calibration frames agree (score diff up to "
                f"{self.worst_score_diff:.3f}, mask IoU down to {self.worst_mask_iou:.3f})")


def top_detection(outputs, conf: float):
    """(score, mask) of the best-scoring anchor of one YOLOv8-seg forward pass (output0 (1, 4+1+32, A),
    output1 (1, 32, h, w) prototypes): the mask on the prototype grid inside the anchor's box;
    mask None when the score is below ``conf``."""
    pred, proto = np.asarray(outputs[0])[0], np.asarray(outputs[1])[0]
    scores = pred[4]
    i = int(np.argmax(scores))
    s = float(scores[i])
    if s < conf:
        return s, None
    c, h, w = proto.shape
    logit = (pred[5:5 + c, i] @ proto.reshape(c, -1)).reshape(h, w)
    cx, cy, bw, bh = pred[:4, i] / 4.0            # input pixels -> the 1/4-resolution prototype grid
    box = np.zeros((h, w), bool)
    box[max(0, int(cy - bh / 2)):max(0, int(np.ceil(cy + bh / 2))),
        max(0, int(cx - bw / 2)):max(0, int(np.ceil(cx + bw / 2)))] = True
    return s, (logit > 0) & box


def compare(out8, out32, conf: float) -> tuple[bool, float, float]:
    """(agree?, score difference, mask IoU) of one input's forward passes: the same top score to
    CHECK_SCORE_TOL and, where either finds a strip, masks with IoU >= CHECK_MASK_IOU."""
    s8, m8 = top_detection(out8, conf)
    s32, m32 = top_detection(out32, conf)
    ds = abs(s8 - s32)
    if m8 is None and m32 is None:
        return ds <= CHECK_SCORE_TOL, ds, 1.0
    if m8 is None or m32 is None:
        # one graph sees a strip, the other not: fine only right at the threshold
        return ds <= CHECK_SCORE_TOL, ds, 0.0 if ds > CHECK_SCORE_TOL else 1.0
    u = int((m8 | m32).sum())
    v = float((m8 & m32).sum() / u) if u else 1.0
    return ds <= CHECK_SCORE_TOL and v >= CHECK_MASK_IOU, ds, v


def check(session8, session32, inputs, conf: float = 0.25) -> GraphCheck:
    """The int8 graph ``session8`` against the fp32 one ``session32`` on network ``inputs``."""
    name8, name32 = session8.get_inputs()[0].name, session32.get_inputs()[0].name
    bad, dss, ious = [], [0.0], [1.0]
    for k, x in enumerate(inputs):
        ok, ds, v = compare(session8.run(None, {name8: x}), session32.run(None, {name32: x}), conf)
        dss.append(ds)
        ious.append(v)
        if not ok:
            bad.append(k)
    return GraphCheck(not bad, len(inputs), bad, float(max(dss)), float(min(ious)), cpu_signature())


def fused_matches_reference(int8_onnx: Path, inputs, conf: float = 0.25) -> GraphCheck:
    """The int8 graph as ONNX Runtime runs it (Q/DQ fused into integer kernels) against the same
    graph run in float (no graph optimisation: each DequantizeLinear, then a float Conv): on a CPU
    whose integer kernels are exact they agree to rounding, whatever its instruction set."""
    import onnxruntime as ort

    from vision.ort_runtime import session
    ref = session(int8_onnx, 1, optimization=ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    return check(session(int8_onnx, 1), ref, inputs, conf)


def cpu_signature() -> str:
    """What decides which integer kernels ONNX Runtime picks: the instruction set (the CPU's
    flags), the machine and ONNX Runtime's version; a check made on one holds for all alike."""
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = line.split(":", 1)[1].strip()
                break
    except OSError:
        flags = platform.processor()
    try:
        import onnxruntime
        ver = onnxruntime.__version__
    except ImportError:
        ver = "none"
    return hashlib.sha256(f"{platform.machine()}|{flags}|{ver}".encode()).hexdigest()[:16]


def checked(int8_path: Path, session8, session32, conf: float = 0.25) -> GraphCheck:
    """``check`` on the first N_CHECK calibration frames, its verdict cached beside the graph per
    CPU signature (a cache folder copied to another CPU is checked again there)."""
    note = int8_path.with_name(f"{int8_path.stem}.check-{cpu_signature()}-{conf:g}.json")
    try:
        d = json.loads(note.read_text())
        return GraphCheck(**d)
    except (OSError, ValueError, TypeError):
        pass
    res = check(session8, session32, calibration_inputs(n=N_CHECK), conf)
    try:
        part = note.with_suffix(f".{os.getpid()}.part")   # two processes never share a part file
        part.write_text(json.dumps(asdict(res)))
        part.replace(note)
    except OSError:
        pass                      # a read-only cache: checked again next start
    return res
