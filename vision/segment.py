"""Strip segmentation with YOLOv8n-seg (ultralytics), fully offline.

``YoloSegmenter(weights).segment(bgr) -> SegResult``: the best strip
instance's full-resolution mask, its box and confidence, how many strips were
found, and a reason whenever the result must not be trusted as it is (no
strip, several strips, a mask cut by the image edge, a bad frame). It never
raises on a bad frame; a missing or corrupt weights file raises
:class:`ModelFileError` naming the command that rebuilds it.

``segment(bgr, roi=...)`` runs the network on a window of the frame only, at the
full frame's scale (the scale it was trained at), and looks at the whole frame when
a strip crosses the window's border or none is in it. The cell passes the corridor
around the planned shape and the fingers: the held strip hangs from the fingers, so
it lies in the window or crosses its border. bench/perception.py --yolo --baseline
prints the saving.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vision.yolo_offline import ultralytics_offline

REBUILD = "dlo-cell train segmenter"   # the command that rebuilds models/segmenter.pt
EDGE_MARGIN_PX = 1
# a mask of a strip the window cuts may stop this many network pixels short of the window's side
# (the 1/4-resolution prototypes fade at the input's border): that counts as touching it
INNER_MARGIN_NET_PX = 2


PRECISIONS = ("fp32", "int8", "auto")


class ModelFileError(RuntimeError):
    """The weights file is missing or unreadable."""


@dataclass
class SegResult:
    mask: np.ndarray                 # (H, W) bool, the chosen instance (all False when none)
    box: tuple[int, int, int, int] | None   # x0, y0, x1, y1 pixels (exclusive end), None when none
    confidence: float                # detection confidence of the chosen instance, 0 when none
    n_instances: int                 # strips detected above the confidence threshold
    reason: str = ""                 # empty when the mask can be used as it is
    all_confidences: list[float] = field(default_factory=list)
    roi: tuple[int, int, int, int] | None = None   # the window the network saw; None: the whole frame

    @property
    def ok(self) -> bool:
        return self.n_instances == 1 and not self.reason

    def crop(self, image: np.ndarray, pad: int = 8) -> tuple[np.ndarray, tuple[int, int]]:
        """The box padded by ``pad`` px, clipped to the image, and its top-left offset."""
        if self.box is None:
            return image[:0, :0], (0, 0)
        h, w = image.shape[:2]
        x0, y0, x1, y1 = self.box
        x0, y0 = max(0, x0 - pad), max(0, y0 - pad)
        x1, y1 = min(w, x1 + pad), min(h, y1 + pad)
        return image[y0:y1, x0:x1], (x0, y0)


def empty_result(shape: tuple[int, int], reason: str) -> SegResult:
    return SegResult(np.zeros(shape[:2], bool), None, 0.0, 0, reason)


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    import cv2

    m8 = np.ascontiguousarray(mask).view(np.uint8) if mask.dtype == bool else (np.asarray(mask) > 0).astype(np.uint8)
    x, y, w, h = cv2.boundingRect(m8)      # ~20x cheaper than nonzero on a frame-sized mask
    if w == 0 or h == 0:
        return None
    return int(x), int(y), int(x + w), int(y + h)


def touches_edge(mask: np.ndarray, margin: int = EDGE_MARGIN_PX) -> bool:
    m = margin
    return bool(mask[:m].any() or mask[-m:].any() or mask[:, :m].any() or mask[:, -m:].any())


def snap_roi(roi, frame_hw: tuple[int, int], scale: float, stride: int = 32) -> tuple[int, int, int, int] | None:
    """``roi`` (x0, y0, x1, y1) grown about its centre to sides the network takes at ``scale``
    without resampling (multiples of ``stride`` input pixels) and moved inside the frame;
    None when it is not smaller than the frame (the whole frame is no dearer)."""
    H, W = frame_hw
    x0, y0, x1, y1 = (float(v) for v in roi)
    if not all(np.isfinite([x0, y0, x1, y1])) or x1 <= x0 or y1 <= y0:
        return None
    step = stride / scale
    out = []
    for lo, hi, size in ((x0, x1, W), (y0, y1, H)):
        side = min(size, int(np.ceil(np.ceil((hi - lo) / step) * step)))
        c = 0.5 * (lo + hi)
        a = int(np.clip(round(c - 0.5 * side), 0, size - side))
        out += [a, a + side]
    x0, x1, y0, y1 = out
    if (x1 - x0) * (y1 - y0) >= 0.8 * W * H:
        return None
    return x0, y0, x1, y1


def inner_edge_touched(mask: np.ndarray, roi, frame_hw: tuple[int, int], margin: int = EDGE_MARGIN_PX) -> bool:
    """Whether a window's mask (window-sized) touches a side of the window that is not the frame's."""
    H, W = frame_hw
    x0, y0, x1, y1 = roi
    m = margin
    return bool((x0 > 0 and mask[:, :m].any()) or (x1 < W and mask[:, -m:].any())
                or (y0 > 0 and mask[:m].any()) or (y1 < H and mask[-m:].any()))


def refine_mask(bgr: np.ndarray, mask: np.ndarray, band: int = 3, ring: int = 3) -> tuple[np.ndarray, bool]:
    """Sharpen a coarse instance mask with the strip's own colour; returns (mask, refined?).

    YOLO's masks come from a prototype grid at 1/4 of the input size, so a
    strip a few pixels thick loses or gains a pixel on each side. Within
    ``band`` px of the mask, each pixel goes to the closer of two Gaussian
    colour models (CIELAB): the mask's eroded core and a ring just outside.
    The result is kept only when it stays consistent with the network's mask.
    """
    import cv2

    box = mask_box(mask)
    if box is None:
        return mask, False
    h, w = mask.shape
    pad = band + ring + 2
    x0, y0 = max(0, box[0] - pad), max(0, box[1] - pad)
    x1, y1 = min(w, box[2] + pad), min(h, box[3] + pad)
    m = np.ascontiguousarray(mask[y0:y1, x0:x1]).astype(np.uint8)
    k3 = np.ones((3, 3), np.uint8)
    outer = cv2.dilate(m, k3, iterations=band).astype(bool)
    bg = cv2.dilate(m, k3, iterations=band + ring).astype(bool) & ~outer
    core = cv2.erode(m, k3, iterations=1).astype(bool)
    if core.sum() < 12:
        core = m.astype(bool)
    if core.sum() < 12 or bg.sum() < 12:
        return mask, False
    lab = cv2.cvtColor(np.ascontiguousarray(bgr[y0:y1, x0:x1]), cv2.COLOR_BGR2LAB).astype(np.float32)

    def model(sel):
        x = lab[sel]
        C = np.cov(x.T) + np.eye(3) * 4.0      # regularised: flat renders have near-zero variance
        return x.mean(0), np.linalg.inv(C), float(np.log(np.linalg.det(C)))

    (mf, inv_f, ld_f), (mb, inv_b, ld_b) = model(core), model(bg)
    ys, xs = np.nonzero(outer)
    x = lab[ys, xs]
    df = np.einsum("ni,ij,nj->n", x - mf, inv_f, x - mf) + ld_f
    db = np.einsum("ni,ij,nj->n", x - mb, inv_b, x - mb) + ld_b
    new = np.zeros_like(outer)
    new[ys[df < db], xs[df < db]] = True
    # keep the pieces that overlap the network's mask (a look-alike patch nearby is not the strip)
    n, lab_cc = cv2.connectedComponents(new.astype(np.uint8))
    if n > 2:
        keep = np.unique(lab_cc[new & m.astype(bool)])
        new = np.isin(lab_cc, keep[keep > 0])
    a_old, a_new = int(m.sum()), int(new.sum())
    inter = int((new & m.astype(bool)).sum())
    if a_new < 0.5 * a_old or a_new > 2.0 * a_old or inter < 0.5 * a_old:
        return mask, False
    out = np.zeros_like(mask, dtype=bool)
    out[y0:y1, x0:x1] = new
    return out, True


def time_forward(sessions, shape=(1, 3, 256, 320), reps: int = 7) -> list[float]:
    """Median seconds of one forward pass of each of ``sessions`` on an input of the window's usual
    size (convolution time does not depend on the pixels), interleaved so that the load of a shared
    host hits each alike, after a warm-up pass."""
    import time

    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    names = [s.get_inputs()[0].name for s in sessions]
    t = [[] for _ in sessions]
    for r in range(reps + 1):
        for k, (s, name) in enumerate(zip(sessions, names)):
            t0 = time.perf_counter()
            s.run(None, {name: x})
            if r:
                t[k].append(time.perf_counter() - t0)
    return [float(np.median(v)) for v in t]


def dedupe_masks(masks: np.ndarray, confs: np.ndarray, candidates, max_overlap: float = 0.3) -> list[int]:
    """Mask-level NMS: box NMS keeps a second box on part of a bent strip; drop masks mostly inside a kept one."""
    kept: list[int] = []
    areas = masks.reshape(len(masks), -1).sum(1)
    for i in sorted(candidates, key=lambda j: -confs[j]):
        if all((masks[i] & masks[k]).sum() < max_overlap * min(areas[i], areas[k]) for k in kept):
            kept.append(i)
    return kept


def load_yolo(weights_path: str | Path):
    """Load trained YOLO weights offline, with a clear error when the file is missing or corrupt."""
    p = Path(weights_path)
    if not p.is_file():
        raise ModelFileError(f"{p}: segmenter weights missing (fix: run '{REBUILD}')")
    if p.stat().st_size < 1000:
        raise ModelFileError(f"{p}: segmenter weights truncated ({p.stat().st_size} bytes) (fix: run '{REBUILD}')")
    ul = ultralytics_offline()
    try:
        model = ul.YOLO(str(p), task="segment")
    except Exception as e:  # noqa: BLE001  torch.load/pickle/zip errors all mean a corrupt file
        raise ModelFileError(f"{p}: segmenter weights unreadable ({type(e).__name__}) (fix: run '{REBUILD}')") from None
    if getattr(model, "task", None) != "segment":
        raise ModelFileError(f"{p}: not a segmentation model (task {model.task!r}) (fix: run '{REBUILD}')")
    return model


class YoloSegmenter:
    """One strip class; ``segment`` takes a BGR uint8 frame of any size."""

    takes_roi = True     # segment(bgr, roi=...) (vision.pipeline passes the planned corridor)

    def __init__(self, weights_path: str | Path, imgsz: int = 320, conf: float = 0.25, iou: float = 0.5,
                 device: str = "cpu", min_area_px: int = 20, refine: bool = True, backend: str = "auto",
                 threads: int = 1, precision: str = "fp32"):
        self.weights_path = Path(weights_path)
        self.imgsz = int(imgsz)
        self.conf = float(conf)
        self.iou = float(iou)
        self.device = device
        self.min_area_px = int(min_area_px)
        self.refine = bool(refine)
        self.model = load_yolo(self.weights_path)
        self.precision = "fp32"          # the graph that runs (int8 only once checked on this CPU)
        self.precision_note = ""
        self.graph_check = None          # vision.yolo_int8.GraphCheck where an int8 graph was checked
        self.backend = self._backend(backend, threads, precision)

    def _backend(self, backend: str, threads: int, precision: str) -> str:
        """``auto``: the forward pass on ONNX Runtime where it is installed and the device is the CPU
        (vision.yolo_ort), else torch; ``torch`` / ``onnxruntime`` force one. ``precision="int8"``:
        ONNX Runtime runs the quantized graph (vision.yolo_int8) once it has given the fp32 graph's
        detections on the calibration frames on this CPU, else the fp32 graph with a warning;
        ``precision="auto"``: the int8 graph where it passes that check and is faster here (timed
        now), else fp32. torch always runs fp32. ``precision_note`` says what decided."""
        if backend not in ("auto", "torch", "onnxruntime"):
            raise ValueError(f"YoloSegmenter: backend {backend!r} (use auto | torch | onnxruntime)")
        if precision not in PRECISIONS:
            raise ValueError(f"YoloSegmenter: precision {precision!r} (use {' | '.join(PRECISIONS)})")
        if backend == "torch" and precision == "int8":
            raise ValueError("YoloSegmenter: precision int8 runs on ONNX Runtime only (use backend auto | onnxruntime)")
        from vision import yolo_ort
        if backend == "torch" or str(self.device) != "cpu" or (backend == "auto" and not yolo_ort.available()):
            return "torch"
        import warnings

        from vision.regressor import file_sha256
        sha = file_sha256(self.weights_path)
        blank = np.full((240, 320, 3), 127, np.uint8)
        session = session32 = None
        if precision in ("int8", "auto"):
            try:
                session = yolo_ort.ort_session(self.weights_path, sha, threads, "int8")
            except Exception as e:  # noqa: BLE001 - the quantizer's own errors: the fp32 graph still runs
                warnings.warn(f"segmenter: int8 graph not made ({type(e).__name__}: {str(e)[:80]}); "
                              f"running the fp32 graph", RuntimeWarning, stacklevel=3)
                self.precision_note = f"int8 graph not made ({type(e).__name__})"
            if session is not None:
                from vision import yolo_int8
                from vision.ort_runtime import cache_dir

                session32 = yolo_ort.ort_session(self.weights_path, sha, threads, "fp32")
                self.graph_check = yolo_int8.checked(cache_dir() / yolo_ort.graph_name(sha, "int8"),
                                                     session, session32, self.conf)
                if not self.graph_check.ok:
                    warnings.warn(f"segmenter: the int8 graph disagrees with the fp32 graph on this CPU "
                                  f"({self.graph_check.summary()}); running the fp32 graph",
                                  RuntimeWarning, stacklevel=3)
                    self.precision_note = f"int8 disagrees with fp32 on this CPU: {self.graph_check.summary()}"
                    session = None
                elif precision == "auto":
                    t8, t32 = time_forward([session, session32])
                    faster = t8 < 0.95 * t32
                    self.precision_note = (f"auto: int8 {t8 * 1e3:.1f} ms vs fp32 {t32 * 1e3:.1f} ms a forward "
                                           f"pass here; {'int8' if faster else 'fp32'} runs")
                    session = session if faster else None
                else:
                    self.precision_note = f"int8 checked: {self.graph_check.summary()}"
            precision = "int8" if session is not None else "fp32"
        if session is None:
            session = session32 or yolo_ort.ort_session(self.weights_path, sha, threads, "fp32")
        yolo_ort.install(self.model, lambda: self._predict(blank), session)
        self.precision = precision
        return "onnxruntime"

    def _predict(self, bgr: np.ndarray, imgsz=None):
        return self.model.predict(bgr, imgsz=imgsz or self.imgsz, conf=self.conf, iou=self.iou, device=self.device,
                                  retina_masks=True, verbose=False, max_det=10)[0]

    def _instances(self, img: np.ndarray, roi=None):
        """(masks (N, h, w) bool, confidences (N,)) of the network on the window ``roi`` of the frame
        (the whole frame when None), the masks at the window's size; None when a mask touches a side
        of the window that is not the frame's (a strip the window cuts)."""
        h, w = img.shape[:2]
        if roi is not None:
            scale = self.imgsz / max(h, w)
            x0, y0, x1, y1 = roi
            sub = np.ascontiguousarray(img[y0:y1, x0:x1])
            # the sides snap_roi chose are whole strides at this scale (a side clipped to the frame is
            # padded up by the letterbox, which keeps the other side's exact scale)
            imgsz = tuple(max(32, int(np.ceil(v * scale / 32 - 1e-6)) * 32) for v in (y1 - y0, x1 - x0))
            res = self._predict(sub, imgsz)
        else:
            sub = img
            res = self._predict(np.ascontiguousarray(img))
        sh, sw = sub.shape[:2]
        if res.masks is None or len(res.boxes) == 0:
            return np.zeros((0, sh, sw), bool), np.zeros(0)
        masks = res.masks.data.cpu().numpy() > 0.5
        confs = res.boxes.conf.cpu().numpy().astype(float)
        if masks.shape[1:] != (sh, sw):  # retina masks come at the input's size; guard other versions
            import cv2

            masks = np.stack([cv2.resize(m.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST) > 0
                              for m in masks])
        if roi is not None:
            margin = max(EDGE_MARGIN_PX, int(np.ceil(INNER_MARGIN_NET_PX / scale)))
            if any(inner_edge_touched(m, roi, (h, w), margin) for m in masks):
                return None
        return masks, confs

    def segment(self, bgr: np.ndarray, roi=None, whole_if_empty: bool = True) -> SegResult:
        """The strip in ``bgr``; with ``roi``, the network looks at that window first (see the module
        doc). ``whole_if_empty=False``: a window that shows no strip gives "no strip in the window"
        (``roi`` set) instead of a whole-frame pass, for a caller with a cheaper second opinion."""
        img = np.asarray(bgr) if bgr is not None else None
        if img is None or img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 8 or img.shape[1] < 8:
            shape = img.shape[:2] if img is not None and img.ndim >= 2 else (0, 0)
            return empty_result(shape, "bad frame: expected an HxWx3 BGR image")
        if img.dtype != np.uint8:
            if not np.all(np.isfinite(img)):
                return empty_result(img.shape, "bad frame: non-finite pixels")
            img = np.clip(img, 0, 255).astype(np.uint8)
        h, w = img.shape[:2]
        if int(img.max()) - int(img.min()) < 3:
            return empty_result(img.shape, "empty frame: no contrast")
        win = snap_roi(roi, (h, w), self.imgsz / max(h, w)) if roi is not None else None
        got = self._instances(img, win) if win is not None else None
        if got is not None and len(got[1]) == 0 and not whole_if_empty:
            r = empty_result(img.shape, "no strip in the window")
            r.roi = win
            return r
        if got is None or len(got[1]) == 0:
            # a strip the window cuts, or none in it: the network may miss a short stub of a strip
            # that swung away from the plan, so the whole frame decides
            win = None
            got = self._instances(img)
        masks, confs = got
        if len(confs) == 0:
            return empty_result(img.shape, "no strip in view")
        keep = [i for i in range(len(confs)) if masks[i].sum() >= self.min_area_px]
        if not keep:
            return empty_result(img.shape, "no strip in view (detections without a mask)")
        order = dedupe_masks(masks, confs, keep)
        best = order[0]
        mask = masks[best]
        x0, y0 = (win[0], win[1]) if win is not None else (0, 0)
        if self.refine:
            mask, _ = refine_mask(img[y0:y0 + mask.shape[0], x0:x0 + mask.shape[1]], mask)
        if win is not None:
            full = np.zeros((h, w), bool)
            full[y0:y0 + mask.shape[0], x0:x0 + mask.shape[1]] = mask
            mask = full
        reasons = []
        if len(order) > 1:
            reasons.append(f"{len(order)} strips in view")
        if touches_edge(mask):
            reasons.append("mask touches the image edge")
        return SegResult(mask=mask, box=mask_box(mask), confidence=float(confs[best]), n_instances=len(order),
                         reason="; ".join(reasons), all_confidences=[float(confs[i]) for i in order], roi=win)
