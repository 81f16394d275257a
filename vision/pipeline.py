"""Algorithm 1, one call per frame: ``Perception(models_dir, camera).process(frame, node, job)``.

crop (the segmenter; its mask redrawn with the strip's colour: ends the detection box cut
off and a hook's lost arm regrown, a look-alike it took in dropped, complete_cut_mask)
-> medial axis -> pixels to plane metres (the camera model) -> rotate by phi(0)
and draw the skeleton image -> characterize (ResNet candidates + least-squares
refinement) -> S^ -> shape, elastica and tangent
errors against the planned S -> weighted accuracy error vs eps -> continue /
recover. Every step is timed. Bad input (an empty frame, no strip, two strips,
a mask cut by the image edge, a non-finite network output) gives an Estimate
with confidence 0 and the reason; the call itself never raises on a frame.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vision import characterize as ch
from vision import errors as er
from vision import medial_axis
from vision import regressor as rg
from vision import thresholds as th
from vision.explain import Explained, explain

CONF_OK = 0.5   # the cell ignores frames below this (cell.config min_confidence default)
SEG_FOUND = 0.25  # detection score at which a strip counts as found (vision.segment.YoloSegmenter conf)
# a mask this many times thicker than the strip holds something else too (clutter of its colour
# joined to it): its medial axis is no centreline. Clean masks measure 0.7-1.05x (live renders)
THICK_MAX = 2.5
# the segmenter's window: the planned shape and the fingers grown by this fraction of the free length
# (a strip farther off the plan crosses the window's border, and the whole frame is looked at)
WINDOW_MARGIN = 0.15
# the estimate must explain the image (vision.explain): the band may miss the mask by this much
# (a fraction of the strip's width plus the mask's own blur) ...
EXPLAIN_TOL_FRAC, EXPLAIN_TOL_M = 0.25, 0.001
MASK_EXPLAINED_MIN = 0.85     # ... of the mask inside the band
BAND_COVERED_MIN = 0.85       # ... of the estimated centreline (outside the fingers) on the mask
# the mask must reach the fingers (a look-alike elsewhere does not), though a shadow or the fingers
# themselves may hide the last stretch: within this fraction of the free length plus the thickness
GRIPPER_GAP_MAX_FRAC = 0.15
# the estimate's gripper end at the planned fingers: within 3.8 mm on every confident frame of the
# clean and live-style renders, but up to 17 mm in a dry run's loop (the robot is not exactly at
# the planned node); a fit pulled onto a look-alike leaves them by 7-25 mm. So: never beyond
# END_GAP_MAX, and not beyond END_GAP_SOFT where the mask does not reach the fingers either (more
# than FINGER_GAP_SOFT beyond the thickness; the loop's masks reach them within 1.5 mm)
END_GAP_MAX = 0.015           # m
END_GAP_SOFT = 0.005          # m
FINGER_GAP_SOFT = 0.004       # m
# a shape that is not the plan's (another stage than the plan's, or a centreline shorter than
# SHORT_FRAC of the strip) whose gripper end misses the fingers by more than END_GAP_OFF_PLAN is
# not the held strip: a look-alike (a strip-coloured band beside the strip, a decoy) fitted with
# the anchor pulling its end part of the way to the fingers. On 318 confident frames (a dry run's
# loop, protocol and held-out renders with blur, dim light, look-alikes and decoys) the off-plan
# ones that were right (<= 5 mm) ended <= 2.3 mm from the fingers; the 9 off by 11-19 mm, 6-13 mm
# (the dry run's loop, plan or not: <= 3.5 mm)
END_GAP_OFF_PLAN = 0.004      # m
SHORT_FRAC = 0.95
# the fingers clamp the strip: its tangent at the gripper end is the fingers' angle. Off the plan's
# shape (as above) the right estimates (<= 5 mm; 25 of them: protocol, held-out, a dry run's loop)
# left the fingers within 0.045 rad of it, look-alikes the fit bent to reach them (> 10 mm off)
# mostly 0.1-2.2 rad off (one confident, 14.5 mm off, ended 2.2 mm from them at 0.77 rad). On the
# plan's shape the loop's own frames at the touch reach 0.29 rad: no limit there
END_ANGLE_OFF_PLAN = 0.15     # rad


# the longest camera time a mask is carried to the next frame without the segmenter, and the
# least overlap of the carried mask with the one the strip's colour redraws from it
TRACK_MAX_GAP_S = 0.2
TRACK_MIN_IOU = 0.4


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    import cv2

    a8, b8 = np.ascontiguousarray(a).view(np.uint8), np.ascontiguousarray(b).view(np.uint8)
    return cv2.countNonZero(a8 & b8) / max(1, cv2.countNonZero(a8 | b8))


def _job_key(job) -> tuple:
    return (job.dlo.name if hasattr(job.dlo, "name") else id(job.dlo), tuple(job.dlo.color_bgr),
            float(job.dlo.free_length), getattr(job, "direction", ""))


def unexplained(xp: Explained, thickness: float, free_length: float, off_plan: str = "") -> list[str]:
    """The reasons a frame's estimate does not explain its image (none: it does). ``off_plan``: how
    the estimated shape is not the plan's (another stage, a short centreline; empty: it is)."""
    out = []
    if xp.mask_explained < MASK_EXPLAINED_MIN:
        out.append(f"the estimate explains {xp.mask_explained * 100:.0f} % of the mask (another shape or "
                   f"something else in it)")
    if xp.band_covered < BAND_COVERED_MIN:
        out.append(f"{(1 - xp.band_covered) * 100:.0f} % of the estimated strip is not in the mask "
                   f"(hidden or wrong)")
    if xp.gripper_gap > GRIPPER_GAP_MAX_FRAC * free_length + thickness:
        out.append(f"the mask ends {xp.gripper_gap * 1000:.0f} mm from the fingers")
    if xp.end_gap > END_GAP_MAX:
        out.append(f"the estimate's gripper end {xp.end_gap * 1000:.0f} mm from the fingers")
    elif xp.end_gap > END_GAP_SOFT and xp.gripper_gap > FINGER_GAP_SOFT + thickness:
        out.append(f"the estimate's gripper end {xp.end_gap * 1000:.0f} mm from the fingers and the mask "
                   f"{xp.gripper_gap * 1000:.0f} mm (not the held strip?)")
    elif off_plan and xp.end_gap > END_GAP_OFF_PLAN:
        out.append(f"the estimate's gripper end {xp.end_gap * 1000:.1f} mm from the fingers on {off_plan} "
                   f"(not the held strip?)")
    if off_plan and xp.end_angle > END_ANGLE_OFF_PLAN:
        out.append(f"the estimate leaves the fingers {xp.end_angle:.2f} rad off their angle on {off_plan} "
                   f"(not the held strip?)")
    return out


def off_plan(stage: int, planned_stage: int, centreline_length: float, free_length: float) -> str:
    """How an estimate's shape is not the plan's, in words (empty: it is the plan's)."""
    out = []
    if int(stage) != int(planned_stage):
        out.append(f"stage {int(stage)} where the plan has {int(planned_stage)}")
    if centreline_length < SHORT_FRAC * free_length:
        out.append(f"a centreline {centreline_length / free_length * 100:.0f} % of the strip")
    return " and ".join(out)


@dataclass
class SegResult:
    """Same fields as vision.segment.SegResult (the fallback segmenter returns this)."""

    mask: np.ndarray
    box: tuple | None
    confidence: float
    n_instances: int
    reason: str = ""
    n_tracked: int = 0           # frames this mask has been carried without the segmenter (Perception)


@dataclass
class ColorSegmenter:
    """Colour-threshold fallback segmenter: pixels near the strip's BGR colour.

    For tests and for frames with a plain background; the cell uses the
    YOLOv8-seg model (vision.segment.YoloSegmenter) when it is there.
    """

    color_bgr: tuple
    tol: float = 40.0          # max per-channel BGR difference from the strip colour
    min_area_px: int = 30
    edge_margin: int = 1

    def classify_window(self, image: np.ndarray, box) -> np.ndarray:
        """``classify`` of the window ``box`` (x0, y0, x1, y1) of ``image``."""
        x0, y0, x1, y1 = box
        return self.classify(image[y0:y1, x0:x1])

    def classify(self, img: np.ndarray) -> np.ndarray:
        """(H, W) uint8, 1 where a pixel of the BGR image ``img`` is strip-coloured."""
        import cv2

        c = np.asarray(self.color_bgr, float)
        return (cv2.inRange(img, np.clip(c - self.tol, 0, 255), np.clip(c + self.tol, 0, 255)) > 0).astype(np.uint8)

    def segment(self, image: np.ndarray, hint_px: np.ndarray | None = None, hint_radius: float = 0.0) -> SegResult:
        """``hint_px``: where the strip is expected (the planned shape in pixels); components
        farther than ``hint_radius`` from it are background of the strip's colour (clutter)."""
        import cv2

        img = np.asarray(image) if image is not None else None
        if img is None or img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 8:
            shp = img.shape[:2] if img is not None and img.ndim >= 2 else (0, 0)
            return SegResult(np.zeros(shp, bool), None, 0.0, 0, "bad frame: expected an HxWx3 BGR image")
        if int(img.max()) - int(img.min()) < 3:
            return SegResult(np.zeros(img.shape[:2], bool), None, 0.0, 0, "empty frame: no contrast")
        H, W = img.shape[:2]
        ox = oy = 0
        x1, y1 = W, H
        full = img
        if hint_px is not None and hint_radius > 0:
            # only the corridor around the plan is searched: cheaper, and clutter elsewhere is ignored
            hp = np.asarray(hint_px, float)
            pad = hint_radius + 2
            ox, oy = int(max(0, np.floor(hp[:, 0].min() - pad))), int(max(0, np.floor(hp[:, 1].min() - pad)))
            x1, y1 = int(min(W, np.ceil(hp[:, 0].max() + pad))), int(min(H, np.ceil(hp[:, 1].max() + pad)))
            if x1 - ox < 8 or y1 - oy < 8:
                return SegResult(np.zeros((H, W), bool), None, 0.0, 0, "no strip in view (the plan is out of view)")
            img = img[oy:y1, ox:x1]
            hint_px = hp - (ox, oy)
        m = cv2.morphologyEx(self.classify_window(full, (ox, oy, x1, y1)), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        # texture and shaded edges break one strip into pieces a few pixels apart: join them
        # for the labelling only (the mask keeps the thresholded pixels)
        joined = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=8)
        lab = np.where(m > 0, lab, 0)
        big = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= self.min_area_px]
        if hint_px is not None and big and hint_radius > 0:
            near = np.zeros(m.shape, np.uint8)
            cv2.polylines(near, [np.round(np.asarray(hint_px)).astype(np.int32)], False, 1,
                          thickness=max(1, int(round(2 * hint_radius))))
            hit = np.bincount(lab[near > 0].ravel(), minlength=n)
            big = [i for i in big if hit[i] > 0]
        if not big:
            return SegResult(np.zeros((H, W), bool), None, 0.0, 0, "no strip in view")
        big.sort(key=lambda i: -stats[i, cv2.CC_STAT_AREA])
        a0 = stats[big[0], cv2.CC_STAT_AREA]
        # a broken strip gives small extra pieces; a second strip is about as big as the first
        strips = [i for i in big if stats[i, cv2.CC_STAT_AREA] >= 0.3 * a0]
        keep = np.zeros(n, bool)
        keep[[i for i in big if stats[i, cv2.CC_STAT_AREA] >= 0.05 * a0] if len(strips) == 1 else [big[0]]] = True
        sub = keep[lab]
        ys, xs = np.nonzero(sub)
        box = (int(xs.min()) + ox, int(ys.min()) + oy, int(xs.max()) + 1 + ox, int(ys.max()) + 1 + oy)
        mask = np.zeros((H, W), bool)
        mask[oy:oy + sub.shape[0], ox:ox + sub.shape[1]] = sub
        reasons = []
        if len(strips) > 1:
            reasons.append(f"{len(strips)} strips in view")
        e = self.edge_margin
        if mask[:e].any() or mask[-e:].any() or mask[:, :e].any() or mask[:, -e:].any():
            reasons.append("mask touches the image edge")
        return SegResult(mask, box, 1.0, len(strips), "; ".join(reasons))


def _maha(v: np.ndarray, mu: np.ndarray, inv: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances of the rows of ``v`` (N, 3) (matmul: einsum is ~5x slower here)."""
    d = v - mu
    return ((d @ inv) * d).sum(axis=1)


def _maha_img(img: np.ndarray, mu: np.ndarray, inv: np.ndarray) -> np.ndarray:
    """_maha of every pixel of an (H, W, 3) float32 image, with OpenCV's per-pixel transforms."""
    import cv2

    d = img - mu.astype(np.float32)
    y = cv2.transform(d, inv.astype(np.float32))
    return cv2.transform(y * d, np.ones((1, 3), np.float32))


def _robust_colour(v: np.ndarray, frac: float = 0.5, chi2: float = 16.0, iters: int = 6, n_max: int = 800):
    """Gaussian colour model (mean, inverse covariance, log det) of the main mode of ``v`` (N, 3).

    A mask that also holds a look-alike (a food-coloured line next to the strip) or that misses
    part of the strip (its ring then holds strip pixels) is a mixture: start from the half of the
    pixels nearest the median (inside the majority's mode), then widen to its chi2 shell.
    At most ``n_max`` pixels (evenly strided) are used: a colour model needs no more."""
    v = v[:: max(1, len(v) // n_max)]
    med = np.median(v, axis=0)
    d = ((v - med) ** 2).sum(1)
    sel = d <= np.quantile(d, frac)
    for it in range(iters + 1):
        mu = v[sel].mean(0)
        C = np.cov(v[sel].T) + np.eye(3) * 4.0      # regularised: flat renders have near-zero variance
        inv = np.linalg.inv(C)
        if it == iters:
            break
        nxt = _maha(v, mu, inv) < chi2
        if nxt.sum() < 12 or np.array_equal(nxt, sel):
            break
        sel = nxt
    return mu, inv, float(np.log(np.linalg.det(C)))


def _strip_mode(v: np.ndarray, ref_lab=None, gate: float = 25.0, min_frac: float = 0.2):
    """Colour model (as _robust_colour) of the strip's pixels among ``v`` (N, 3), CIELAB.

    Without ``ref_lab`` the main mode. A mask can hold more look-alike than strip: a thin strip
    whose eroded core is a narrow band next to a thicker clutter line taken into the same
    instance. Where the pixels outside the main mode form a second mode (``min_frac`` of them
    or more), the one nearer the strip's known colour ``ref_lab`` is the strip (lightness counts
    half: the light changes it, not the hue)."""
    mu, inv, ld = _robust_colour(v)
    if ref_lab is None:
        return mu, inv, ld
    rest = v[_maha(v, mu, inv) > gate]
    if len(rest) < max(12, min_frac * len(v)):
        return mu, inv, ld
    mu2, inv2, ld2 = _robust_colour(rest)
    w = np.array([0.5, 1.0, 1.0])
    ref = np.asarray(ref_lab, float)
    if np.linalg.norm(w * (mu2 - ref)) < np.linalg.norm(w * (mu - ref)):
        return mu2, inv2, ld2
    return mu, inv, ld


def _lookalike(lab: np.ndarray, m: np.ndarray, core: np.ndarray, gate: float = 25.0, frac: float = 0.8,
               win: int = 5, ref_lab=None) -> np.ndarray:
    """Mask pixels in a region of another colour than the strip's mode (a look-alike the
    instance took in; _strip_mode picks the strip's mode by ``ref_lab`` where the mask holds two).
    The strip's own second shade, its darker edges, runs as a band a pixel or two wide along
    the whole mask; a look-alike is a region: most of its neighbours differ."""
    import cv2

    mu, inv, _ = _strip_mode(lab[core], ref_lab, gate)
    ys, xs = np.nonzero(m)
    out = np.zeros(m.shape, bool)
    out[ys, xs] = _maha(lab[ys, xs], mu, inv) > gate
    k = np.ones((win, win), np.float32)
    n_out = cv2.filter2D(out.astype(np.float32), -1, k, borderType=cv2.BORDER_CONSTANT)
    n_in = cv2.filter2D(m.astype(np.float32), -1, k, borderType=cv2.BORDER_CONSTANT)
    return out & (n_out >= frac * np.maximum(n_in, 1.0))


def complete_cut_mask(image: np.ndarray, mask: np.ndarray, reach_px: float, band: int = 3,
                      ring: int = 4, color_bgr=None) -> tuple[np.ndarray, int]:
    """Redraw the instance mask with the strip's own colour; returns (mask, pixels added).

    The network's mask is a seed, not the answer: YOLOv8-seg crops each instance mask to its
    predicted box (ultralytics crop_mask), so a box a little short cuts an end off straight;
    a strip curled into a tight hook loses the hook's return arm inside the box; and a
    food-coloured look-alike next to the strip (a clutter line by the hook) joins the instance,
    where the medial axis then runs through it. Regions of the mask in another colour than its
    main mode are the look-alike (_lookalike). Within ``reach_px`` of the mask's box, pixels
    closer to the rest's colour (a Gaussian in CIELAB from its core) than to the ring around
    the mask, and not far from the core's spread, are strip; the strip is the pieces of those
    that hold the mask's own strip-coloured pixels (a look-alike of the strip's colour not
    joined to it stays out). ``color_bgr``, the strip's known colour, tells the strip from the
    look-alike where the mask holds more of the look-alike than of the strip. A result under
    half of the mask's strip pixels keeps the mask.
    """
    import cv2

    m8 = np.ascontiguousarray(mask).view(np.uint8) if mask.dtype == bool else (mask > 0).astype(np.uint8)
    if cv2.countNonZero(m8) < 30:
        return mask, 0
    H, W = mask.shape
    bx0, by0, bw, bh = cv2.boundingRect(m8)      # the box of a frame-sized mask, ~20x cheaper than nonzero
    bx1, by1 = bx0 + bw, by0 + bh
    r = int(max(4, reach_px))
    x0, y0, x1, y1 = max(0, bx0 - r), max(0, by0 - r), min(W, bx1 + r), min(H, by1 + r)
    m = np.ascontiguousarray(mask[y0:y1, x0:x1]).astype(np.uint8)
    k3 = np.ones((3, 3), np.uint8)
    core = cv2.erode(m, k3, iterations=1).astype(bool)
    if core.sum() < 12:
        core = m.astype(bool)
    bg = cv2.dilate(m, k3, iterations=band + ring).astype(bool) & ~cv2.dilate(m, k3, iterations=band).astype(bool)
    if core.sum() < 12 or bg.sum() < 12:
        return mask, 0
    lab = cv2.cvtColor(np.ascontiguousarray(image[y0:y1, x0:x1]), cv2.COLOR_BGR2LAB).astype(np.float32)
    ref = None
    if color_bgr is not None:
        ref = cv2.cvtColor(np.uint8([[np.clip(color_bgr, 0, 255)]]), cv2.COLOR_BGR2LAB)[0, 0].astype(float)
    other = _lookalike(lab, m, core, ref_lab=ref)
    mine = (m > 0) & ~other
    core &= ~other
    if core.sum() < 12:
        return mask, 0

    def model(v):
        C = np.cov(v.T) + np.eye(3) * 4.0      # regularised: flat renders have near-zero variance
        return v.mean(0), np.linalg.inv(C), float(np.log(np.linalg.det(C)))

    # the ring may hold strip (an arm the mask lost): the background is its main mode
    (mf, inv_f, ld_f), (mb, inv_b, ld_b) = model(lab[core]), _robust_colour(lab[bg])
    df, db = _maha_img(lab, mf, inv_f).ravel(), _maha_img(lab, mb, inv_b).ravel() + ld_b
    # strip colour, and not far from the core's own spread (a different red is not the strip)
    strip = ((df + ld_f < db) & (df < 25.0)).reshape(m.shape).astype(np.uint8)
    strip = cv2.morphologyEx(strip, cv2.MORPH_OPEN, k3)   # speckle and one-pixel necks
    n, cc = cv2.connectedComponents(strip, connectivity=8)
    if n <= 1:
        return mask, 0
    seed = np.bincount(cc[mine & (strip > 0)], minlength=n)
    seed[0] = 0
    keep = seed >= max(12, 0.05 * seed.max())
    new = keep[cc]
    if new.sum() < 0.5 * mine.sum():
        return mask, 0
    added = int((new & (m == 0)).sum())
    out = np.zeros_like(mask, dtype=bool)
    out[y0:y1, x0:x1] = new
    return out, added


def _observed_state(stage: int, k: float, Ltilde: float, l: float, base, gripper, frame=None):
    """planning.plan.ObservedState (the re-planner's input) when it can be formed, else its fields.

    Stage 1 reports the gripper in the tray frame through the strip's plane ``frame``
    (x, y, z, yaw), as ObservedState.from_node does for a planned node.
    """
    fields = {"stage": int(stage), "k": float(k), "Ltilde": float(Ltilde), "l": float(l),
              "phi0": float(base[2]), "base": tuple(float(v) for v in base),
              "gripper": tuple(float(v) for v in gripper)}
    try:
        from planning.plan import ObservedState
    except ImportError:
        return fields
    try:
        if stage == 1:
            if frame is None:
                return fields
            g = [float(v) for v in frame]
            gx, gy = float(gripper[0]), float(gripper[1])
            return ObservedState(stage=1, gripper=(g[0] + gx * math.cos(g[3]), g[1] + gx * math.sin(g[3]),
                                                   g[2] + gy, g[3]), base=fields["base"])
        return ObservedState(stage=int(stage), k=float(np.clip(k, 1e-4, 0.999)), Ltilde=float(Ltilde),
                             phi0=float(base[2]), l=float(max(l, 0.0)), base=fields["base"])
    except (TypeError, ValueError):
        return fields


@dataclass
class Estimate:
    stage: int
    k: float
    s0: float
    Ltilde: float
    l: float
    base: list                 # tip pose [x, y, phi(0)] in the plane
    shape: np.ndarray          # (101, 3) S^ from s = 0 to L_f
    observed: object           # planning.plan.ObservedState (or its fields as a dict)
    confidence: float
    reason: str
    errors: dict               # shape, elastica, tangent, accuracy (nan when not computed)
    timings: dict              # seconds per step and "total"
    gripper: list = field(default_factory=lambda: [math.nan] * 3)
    exceeds: bool | None = None   # accuracy > eps on this frame (None without thresholds)
    resnet: dict = field(default_factory=dict)   # the ResNet-only estimate (the paper's method)
    frame_t: float = math.nan
    frame_index: int = -1
    rms: float = math.nan      # m, refinement residual
    # m, length of the observed centreline (fingers to tip) in the plane, measured on the mask
    # whether or not the elastica fit explains it: the cell watches the hanging length with it
    centreline_length: float = math.nan
    # how the estimate explains the image (vision.explain.Explained as a dict; empty when not formed)
    explained: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.confidence >= CONF_OK and not self.reason

    def to_json(self) -> dict:
        obs = self.observed if isinstance(self.observed, dict) else getattr(self.observed, "__dict__", {})
        return {"stage": self.stage, "k": self.k, "s0": self.s0, "Ltilde": self.Ltilde, "l": self.l,
                "base": list(self.base), "gripper": list(self.gripper),
                "shape": np.asarray(self.shape, float).round(6).tolist(), "observed": _jsonable(obs),
                "confidence": self.confidence, "reason": self.reason, "errors": self.errors,
                "timings": self.timings, "exceeds": self.exceeds, "rms": self.rms,
                "frame_t": self.frame_t, "frame_index": self.frame_index,
                "centreline_length": self.centreline_length, "explained": dict(self.explained),
                "resnet": {k: v for k, v in self.resnet.items() if k != "shape"}}


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_jsonable(x) for x in np.asarray(v, dtype=object).tolist()] if not isinstance(v, list) \
            else [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


NAN_ERRORS = {"shape": math.nan, "elastica": math.nan, "tangent": math.nan, "accuracy": math.nan}


def failed(reason: str, node, timings: dict, frame_t=math.nan, frame_index=-1) -> Estimate:
    """A zero-confidence estimate that repeats the plan (so nothing downstream reads garbage)."""
    shp = np.asarray(node.shape, float) if node is not None else np.full((101, 3), np.nan)
    base = list(node.base) if node is not None else [math.nan] * 3
    obs = _observed_state(int(getattr(node, "stage", 0)), getattr(node, "k", math.nan),
                          getattr(node, "Ltilde", math.nan), getattr(node, "l", math.nan), base,
                          list(getattr(node, "gripper", [math.nan] * 3)), getattr(node, "frame", None))
    return Estimate(stage=int(getattr(node, "stage", 0)), k=math.nan, s0=math.nan, Ltilde=math.nan, l=math.nan,
                    base=base, shape=shp, observed=obs, confidence=0.0, reason=reason,
                    errors=dict(NAN_ERRORS), timings=timings, frame_t=frame_t, frame_index=frame_index)


class Perception:
    """The per-frame perception call of the cell.

    ``models_dir`` holds regressor.pt (and segmenter.pt, thresholds.yaml);
    ``camera`` is a drivers.camera_model.PinholeCamera of the placement plane.
    ``segmenter``: any object with ``segment(image) -> SegResult``; default:
    the YOLO model in models_dir, else the colour fallback for the job's strip.
    ``use_refine=False`` gives the paper's ResNet-only estimate as the main one.
    """

    def __init__(self, models_dir, camera, segmenter=None, *, regressor=None, thresholds=None,
                 use_refine: bool = True, threads: int | None = None, crop_pad: int = 12,
                 gripper_anchor: bool = True, color_fallback: bool = True, segment_window: bool = True,
                 segmenter_precision: str = "int8", model_sha256: dict | None = None,
                 model_sha256_source: str = "", segment_every: int = 1, refine_nfev: int = 12,
                 refine_polish: int = 3, window_margin: float = WINDOW_MARGIN, appearance=None,
                 track_width: float = 0.5):
        # model_sha256: {"regressor": sha, "segmenter": sha} each file must have before it is loaded
        # (vision.model_files.verified); "absent": that model was not used, and is not loaded now
        from vision.model_files import ABSENT, verified
        self.models_dir = Path(models_dir) if models_dir is not None else None
        expect = dict(model_sha256 or {})
        self.camera = camera
        if threads:
            import torch

            torch.set_num_threads(int(threads))
        if regressor is None and self.models_dir is not None and expect.get("regressor") != ABSENT:
            path = verified(self.models_dir / "regressor.pt", expect.get("regressor"), "regressor",
                            recorded_in=model_sha256_source)
            regressor = rg.load(path, threads=threads, backend="auto")
        self.regressor = regressor
        if isinstance(thresholds, (str, Path)):
            thresholds = th.load(thresholds)
        elif thresholds is None and self.models_dir is not None and (self.models_dir / "thresholds.yaml").is_file():
            thresholds = th.load(self.models_dir / "thresholds.yaml")
        if thresholds is not None and self.regressor is not None:
            thresholds.check_model(self.regressor.sha256)
        self.thresholds = thresholds
        seg_path = None if self.models_dir is None else self.models_dir / "segmenter.pt"
        if (segmenter is None and seg_path is not None and expect.get("segmenter") != ABSENT
                and (seg_path.is_file() or expect.get("segmenter") is not None)):
            from vision.segment import YoloSegmenter  # a bad weights file fails here, at start-up

            # the hash before ultralytics' loader unpickles the file
            verified(seg_path, expect.get("segmenter"), "segmenter", recorded_in=model_sha256_source)
            # int8: ONNX Runtime's quantized graph (vision.yolo_int8) once checked against fp32 on this CPU
            segmenter = YoloSegmenter(seg_path, precision=segmenter_precision)
        self._segmenter = segmenter
        self._color_cache: dict = {}
        self.use_refine = use_refine
        self.crop_pad = int(crop_pad)
        self.color_fallback = bool(color_fallback)   # a model that sees no strip: try its colour
        self.gripper_anchor = bool(gripper_anchor)   # the planned gripper is where the robot holds the strip
        # the segmenter looks at the corridor around the plan first (YoloSegmenter.segment's roi)
        self.segment_window = bool(segment_window)
        # the segmenter runs on every ``segment_every``-th frame; between, the last confident
        # estimate, moved with the plan, seeds the colour redraw (complete_cut_mask) of the next
        # one, and any frame the checks refuse makes the next one segment again (see _tracked)
        self.segment_every = max(1, int(segment_every))
        self._track = None            # (estimate xy, plan xy, detection score, frame time, job key, frames tracked)
        # the carried seed's width, a fraction of the strip's: a seed as wide as the strip takes the
        # background in where the strip moved off the plan's motion, and the colour redraw then
        # holds it (session frames, every 2nd tracked: shape error 0.43 mm at 1.0, 0.38 at 0.5,
        # 0.36 segmenting every frame; bench/perception.py --variant ...,trackw=)
        self.track_width = float(track_width)
        self.refine_nfev, self.refine_polish = int(refine_nfev), int(refine_polish)
        # 1/m: the held strip's natural curvature in the plane (set_rest_curvature; 0: straight)
        self.rest_kappa = 0.0
        self.window_margin = float(window_margin)
        # the job's appearance learned in this cell (vision.adapt): a second opinion on a frame the
        # segmenter gives no usable estimate for. None: the models folder's appearance-*.json
        self._appearance: dict = {}
        self._adapted: dict = {}
        if appearance is None and self.models_dir is not None:
            from vision.adapt import AppearanceModel
            appearance = [AppearanceModel.load(p) for p in sorted(self.models_dir.glob("appearance-*.json"))]
        for m in ([appearance] if hasattr(appearance, "lut") else list(appearance or [])):
            self.set_appearance(m)

    def set_appearance(self, model) -> None:
        """Use ``model`` (vision.adapt.AppearanceModel, or its to_dict) for its strip from now on;
        one that did not separate the strip from the scene where it was learned is kept, unused."""
        from vision.adapt import AdaptedSegmenter, AppearanceModel

        if isinstance(model, dict):
            model = AppearanceModel.from_dict(model)
        self._appearance[model.dlo] = model
        self._adapted[model.dlo] = AdaptedSegmenter(model)

    def set_rest_curvature(self, kappa0: float) -> None:
        """The held strip's natural curvature in the plane, 1/m (kappa = dphi/ds, s = 0 at the
        tip; the cell's LOAD measures the curl, cell/curl.py, and divides by the strip's length).
        The fit then gives the tip the curvature it has with no moment on it (vision.refine.Problem
        .kappa0): a curled strip's tip is not an inflection, and the straight strip's prior slid the
        estimated tip by mm to make it one. Non-finite: 0."""
        k = float(kappa0)
        self.rest_kappa = k if math.isfinite(k) else 0.0

    def appearance_for(self, job):
        """The adapted segmenter for ``job``'s strip (a model learned for its profile, else one for
        any strip), or None."""
        name = getattr(job.dlo, "name", "")
        for key in (name, ""):
            m = self._appearance.get(key)
            if m is not None and m.applies_to(job):
                return self._adapted[key]
        return None

    def warm_up(self, n: int = 2) -> float:
        """Run the networks ``n`` times on a noise frame of the camera's size, so the first live
        frame does not pay for the lazy set-up (ultralytics' predictor, torch's first kernels: ~3 s
        here, long enough to trip the camera-staleness monitor). Returns the seconds it took."""
        t0 = time.perf_counter()
        rng = np.random.default_rng(0)
        img = rng.integers(0, 256, (self.camera.height, self.camera.width, 3), dtype=np.uint8)
        for _ in range(max(1, int(n))):
            if self._segmenter is not None:
                self._segmenter.segment(img)
            if self.regressor is not None:
                self.regressor.predict(np.zeros((self.regressor.img_size, self.regressor.img_size), np.float32))
        return time.perf_counter() - t0

    def segmenter_for(self, job):
        if self._segmenter is not None:
            return self._segmenter
        key = tuple(job.dlo.color_bgr)
        if key not in self._color_cache:
            self._color_cache[key] = ColorSegmenter(key)
        return self._color_cache[key]

    def _corridor(self, node, job) -> tuple[np.ndarray, float]:
        """The planned shape in pixels and the radius around it where the strip is looked for."""
        shp = np.asarray(node.shape, float)
        hint = self.camera.project(shp[:, :2])
        r = (0.25 * job.dlo.free_length + job.dlo.thickness) / self.camera.metres_per_pixel(shp[50, :2])
        return hint, float(r)

    def _window(self, node, job):
        """The box (x0, y0, x1, y1) px around the planned shape and the fingers. It holds the gripper,
        so the strip, which hangs from it, either lies inside or crosses its border."""
        shp = np.asarray(node.shape, float)
        hint = self.camera.project(shp[:, :2])
        r = (self.window_margin * job.dlo.free_length + job.dlo.thickness) / self.camera.metres_per_pixel(shp[50, :2])
        g = self.camera.project(np.asarray(node.gripper, float)[None, :2])
        pts = np.vstack([hint, g])
        if not np.all(np.isfinite(pts)):
            return None
        (x0, y0), (x1, y1) = pts.min(0) - r, pts.max(0) + r
        return float(x0), float(y0), float(x1), float(y1)

    def _tracked(self, image, node, job, ft: float):
        """This frame's segmentation without the segmenter, while it may be skipped (fewer than
        ``segment_every - 1`` frames tracked since it ran, the same job, no more than
        TRACK_MAX_GAP_S of camera time since: a stalled camera, a new strip segment again): the
        last confident estimate moved as the plan moved since, drawn with the strip's width. The
        strip's colour then redraws the mask around it (complete_cut_mask), which must keep it.
        The last frame's mask itself is no seed: at 15 Hz the strip moves more than its width."""
        if self._track is None or self.segment_every <= 1:
            return None
        est_xy, plan_xy, score, t0, key, age = self._track
        if age >= self.segment_every - 1 or key != _job_key(job):
            return None
        if math.isfinite(ft) and math.isfinite(t0) and not 0.0 <= ft - t0 <= TRACK_MAX_GAP_S:
            return None
        shp = np.asarray(node.shape, float)[:, :2]
        if shp.shape != plan_xy.shape:
            return None
        import cv2

        from vision.segment import mask_box

        px = self.camera.project(est_xy + (shp - plan_xy))
        img = np.asarray(image)
        if not np.all(np.isfinite(px)) or img.ndim != 3 or int(img.max()) - int(img.min()) < 3:
            return None
        seed = np.zeros(img.shape[:2], np.uint8)
        w = self.track_width * job.dlo.thickness / self.camera.metres_per_pixel(shp[len(shp) // 2])
        cv2.polylines(seed, [np.round(px * 4).astype(np.int32).reshape(-1, 1, 2)], False, 1,
                      thickness=max(1, int(round(w))), shift=2)
        seed = seed.astype(bool)
        box = mask_box(seed)
        if box is None:
            return None
        return SegResult(seed, box, score, 1, "", n_tracked=age)

    def _hinted_color(self, segm: ColorSegmenter, image, node, job) -> SegResult:
        """The colour segmenter cannot tell the strip from food-coloured clutter: look near the plan."""
        hint, r = self._corridor(node, job)
        if hasattr(segm, "max_width_px"):     # vision.adapt.AdaptedSegmenter: wider than the strip is not it
            shp = np.asarray(node.shape, float)
            segm.max_width_px = THICK_MAX * job.dlo.thickness / self.camera.metres_per_pixel(shp[50, :2])
        return segm.segment(np.asarray(image), hint_px=hint, hint_radius=r)

    def process(self, frame, planned_node, job) -> Estimate:
        image = getattr(frame, "image", frame)
        ft = float(getattr(frame, "t", math.nan))
        fi = int(getattr(frame, "index", -1))
        tm: dict = {}
        t_all = time.perf_counter()
        adapted = self.appearance_for(job) if planned_node is not None and image is not None else None
        est = self._guarded(image, planned_node, job, tm, ft, fi, whole_later=adapted is not None)
        if adapted is not None and not est.ok:
            # the models give nothing usable (a food or light they never saw): the appearance this
            # cell learned segments the frame instead, judged by the same checks; asked before the
            # model's whole-frame pass (~4x its window's), which comes only if this fails too
            tm2: dict = {}
            est2 = self._guarded(image, planned_node, job, tm2, ft, fi, force=adapted)
            if est2.ok:
                tm = {**{f"{k}_models": v for k, v in tm.items()}, **tm2}
                est = est2
            elif tm.get("whole_deferred"):
                tm3: dict = {}
                est = self._guarded(image, planned_node, job, tm3, ft, fi)
                tm = {**{f"{k}_window": v for k, v in tm.items()}, **tm3}
            tm["adapted"] = 1.0 if est2.ok else 0.0
            est.timings = tm
        tm["total"] = time.perf_counter() - t_all
        est.timings = tm
        return est

    def _guarded(self, image, node, job, tm, ft, fi, force=None, whole_later=False) -> Estimate:
        try:
            return self._process(image, node, job, tm, ft, fi, force, whole_later)
        except (medial_axis.MedialAxisError, FloatingPointError, ValueError, np.linalg.LinAlgError) as e:
            return failed(f"characterization failed: {e}", node, tm, ft, fi)

    def _process(self, image, node, job, tm, ft, fi, force=None, whole_later=False) -> Estimate:
        """``force``: this ColorSegmenter (near the plan) instead of the cell's segmenter;
        ``whole_later``: a model that finds nothing in its window stops there (no whole-frame pass)."""
        t = time.perf_counter()
        if image is None or not hasattr(image, "shape") or np.asarray(image).size == 0:
            tm["segment"] = time.perf_counter() - t
            return failed("empty frame", node, tm, ft, fi)
        segm = force if force is not None else self.segmenter_for(job)
        tracked = self._tracked(image, node, job, ft) if force is None else None
        if force is None:
            self._track = None         # kept again below only by a frame that ends confident
        if force is not None:
            seg = self._hinted_color(force, image, node, job)
        elif tracked is not None:
            seg = tracked
            tm["tracked"] = 1.0
        elif isinstance(segm, ColorSegmenter) and self._segmenter is None:
            seg = self._hinted_color(segm, image, node, job)
        else:
            win = self._window(node, job) if self.segment_window and getattr(segm, "takes_roi", False) else None
            colour = self.color_fallback and not isinstance(segm, ColorSegmenter)
            try:
                img = np.asarray(image)
                seg = segm.segment(img, roi=win, whole_if_empty=not colour) if win is not None else segm.segment(img)
                if seg.n_instances == 0 and colour:
                    # the model missed the strip (a flat strip on the tray, unusual light): the strip's
                    # colour near the plan is a second opinion; the fit and coverage still judge it.
                    # Asked before the model's whole-frame pass, which costs ~4x its window's
                    alt = self._hinted_color(ColorSegmenter(tuple(job.dlo.color_bgr)), image, node, job)
                    if alt.n_instances == 1 and not alt.reason:
                        seg = alt
                    elif getattr(seg, "roi", None) is not None and not whole_later:
                        seg = segm.segment(img)          # the window only: now the whole frame
                    elif getattr(seg, "roi", None) is not None:
                        # the appearance learned here is asked before the whole frame (see process)
                        tm["segment"] = time.perf_counter() - t
                        tm["whole_deferred"] = 1.0
                        return failed("no strip in the window", node, tm, ft, fi)
            except Exception as e:  # noqa: BLE001 - a model failing on one frame must not stop the cell
                tm["segment"] = time.perf_counter() - t
                return failed(f"segmenter failed: {type(e).__name__}: {str(e)[:60]}", node, tm, ft, fi)
        tm["segment"] = time.perf_counter() - t
        if seg.n_instances == 0 or seg.box is None or not np.any(seg.mask):
            return failed(seg.reason or "no strip in view", node, tm, ft, fi)
        if seg.n_instances > 1:
            return failed(seg.reason or f"{seg.n_instances} strips in view", node, tm, ft, fi)
        if seg.reason:
            return failed(seg.reason, node, tm, ft, fi)

        mask, box = seg.mask, seg.box
        if not isinstance(segm, ColorSegmenter):
            # the instance mask is cropped to its box and may miss a hook's arm or hold a look-alike
            t = time.perf_counter()
            shp = np.asarray(node.shape, float)
            reach = 0.2 * job.dlo.free_length / self.camera.metres_per_pixel(shp[50, :2])
            seed = np.asarray(seg.mask, bool)
            mask, added = complete_cut_mask(np.asarray(image), seed, reach, color_bgr=tuple(job.dlo.color_bgr))
            if tracked is not None and (mask is seed or _iou(mask, seed) < TRACK_MIN_IOU):
                # the strip's colour does not redraw the carried mask (the strip moved off it, the
                # frame does not show it): this frame is the segmenter's after all
                tm.clear()
                tm["track_lost"] = 1.0
                return self._process(image, node, job, tm, ft, fi)
            if mask is not seed:      # grown and/or a look-alike dropped: a new box
                from vision.segment import mask_box

                box = mask_box(mask)
                e_ = 1
                if mask[:e_].any() or mask[-e_:].any() or mask[:, :e_].any() or mask[:, -e_:].any():
                    tm["mask_complete"] = time.perf_counter() - t
                    return failed("mask touches the image edge (strip cut by the frame)", node, tm, ft, fi)
            tm["mask_complete"] = time.perf_counter() - t

        t = time.perf_counter()
        H, W = mask.shape[:2]
        x0, y0, x1, y1 = box
        p = self.crop_pad
        x0, y0, x1, y1 = max(0, x0 - p), max(0, y0 - p), min(W, x1 + p), min(H, y1 + p)
        crop = mask[y0:y1, x0:x1]
        g_px = self.camera.project(np.asarray(node.gripper, float)[None, :2])[0] - (x0, y0)
        cl = medial_axis.centreline(crop, gripper_px=g_px)
        tm["medial_axis"] = time.perf_counter() - t

        t = time.perf_counter()
        px = cl.points + (x0, y0)
        xy = self.camera.pixel_to_plane(px)[::-1]      # tip first
        tm["to_plane"] = time.perf_counter() - t
        if not np.all(np.isfinite(xy)):
            return failed("centreline does not meet the placement plane (camera model)", node, tm, ft, fi)
        L_f = job.dlo.free_length
        mpp = self.camera.metres_per_pixel(xy[len(xy) // 2])
        t_seen = cl.thickness_px * mpp
        if t_seen > THICK_MAX * job.dlo.thickness:
            return failed(f"mask {t_seen * 1000:.0f} mm thick, the strip {job.dlo.thickness * 1000:.0f} mm: it holds "
                          f"more than the strip (clutter of its colour)", node, tm, ft, fi)
        ctx = ch.Context(L_f=L_f, surface_h=job.surface.height, direction=job.direction,
                         thickness=max(job.dlo.thickness, t_seen), kappa0=self.rest_kappa)
        L_obs = float(np.hypot(*np.diff(xy, axis=0).T).sum())
        len_err = abs(L_obs - L_f) / L_f
        if len_err > 0.3:
            # no fit makes such a centreline usable (two strips, clutter, a strip of another length):
            # say so at once (a fit here costs 2-3x a good frame's); the cell still reads the length
            est = failed(f"centreline {L_obs:.3f} m long, the strip's free length is {L_f:.3f} m", node, tm, ft, fi)
            est.centreline_length = L_obs
            return est

        t = time.perf_counter()
        res = ch.characterize(xy, node, ctx, self.regressor, gripper_known=self.gripper_anchor,
                              n_polish=self.refine_polish, max_nfev=self.refine_nfev)
        tm["characterize"] = time.perf_counter() - t
        from vision import heavy_refine          # a heavy plan: the fit on the model the plan used (issue 17)
        if self.use_refine and heavy_refine.applies(job):
            t = time.perf_counter()
            res = heavy_refine.refine(xy, node, ctx, job, res, gripper_known=self.gripper_anchor)
            tm["heavy_refine"] = time.perf_counter() - t

        t = time.perf_counter()
        main_x = res.x if self.use_refine or res.resnet_x is None else res.resnet_x
        main_shape = res.shape if self.use_refine or res.resnet_shape is None else res.resnet_shape
        prm = res.params(L_f, main_x)
        label = {"k": node.k, "s0": node.s0, "Ltilde": node.Ltilde}
        w = self.thresholds.weights if self.thresholds is not None else None
        arc = L_f - (float(node.l) if int(node.stage) == 3 else 0.0)
        e = er.all_errors(main_shape, node.shape, prm, label, L_f, w, arc).as_dict()
        resnet = {}
        if res.resnet_x is not None:
            rp = res.params(L_f, res.resnet_x)
            re_ = er.all_errors(res.resnet_shape, node.shape, rp, label, L_f, w, arc).as_dict()
            resnet = {"k": rp["k"], "s0": rp["s0"], "Ltilde": rp["Ltilde"], "l": rp["l"], "errors": re_,
                      "shape": res.resnet_shape}
        tm["errors"] = time.perf_counter() - t

        reasons = []
        if not np.all(np.isfinite(main_shape)):
            return failed("non-finite shape estimate", node, tm, ft, fi)
        t = time.perf_counter()
        hide = 1.5 * ctx.thickness + 0.003      # the points next to the fingers (characterize) + tip
        xp = explain(mask, self.camera, main_shape, job.dlo.thickness,
                     node.gripper if self.gripper_anchor else None, hide,
                     EXPLAIN_TOL_FRAC * job.dlo.thickness + EXPLAIN_TOL_M, box,
                     far_m=2 * (GRIPPER_GAP_MAX_FRAC * L_f + job.dlo.thickness))
        tm["explain"] = time.perf_counter() - t
        reasons += unexplained(xp, job.dlo.thickness, L_f, off_plan(res.stage, node.stage, L_obs, L_f))
        if self.regressor is not None and res.resnet_x is None:
            reasons.append("regressor output not finite (refined from the plan)")
        # confidence: the fit must explain the centreline to a fraction of the strip thickness,
        # the centreline must cover the strip (less what the fingers and the tip's rounding may
        # hide) and must not be longer than it (two strips, clutter); a detection above the
        # segmenter's own threshold counts as found (its score is no shape quality)
        rms_ok = max(0.002, 0.3 * ctx.thickness)
        c_fit = math.exp(-((res.rms / rms_ok) ** 2))
        unseen = max(0.0, L_f - (res.seen[1] - res.seen[0]) - hide) / L_f
        over = max(0.0, L_obs - L_f) / L_f
        c_len = math.exp(-((max(unseen, over) / 0.15) ** 2))
        c_seg = min(1.0, max(0.0, float(seg.confidence)) / SEG_FOUND)
        conf = c_seg * c_fit * c_len
        if res.rms > 3 * rms_ok:
            reasons.append(f"elastica fit residual {res.rms * 1000:.1f} mm")
        if reasons:
            conf = min(conf, 0.2)
        elif conf < CONF_OK:
            reasons.append(f"low confidence: fit residual {res.rms * 1000:.1f} mm, centreline {L_obs:.3f} m "
                           f"of {L_f:.3f} m")
        exceeds = None
        if self.thresholds is not None and math.isfinite(e["accuracy"]):
            exceeds = bool(e["accuracy"] > self.thresholds.eps)
        obs = _observed_state(res.stage, prm["k"], prm["Ltilde"], prm["l"], prm["base"], main_shape[-1],
                              getattr(node, "frame", None))
        if conf >= CONF_OK and not reasons and not isinstance(segm, ColorSegmenter) and self.segment_every > 1:
            age = tracked.n_tracked + 1 if tracked is not None else 0
            self._track = (np.asarray(main_shape, float)[:, :2].copy(), np.asarray(node.shape, float)[:, :2].copy(),
                           float(seg.confidence), ft, _job_key(job), age)
        return Estimate(stage=res.stage, k=prm["k"], s0=prm["s0"], Ltilde=prm["Ltilde"], l=prm["l"],
                        base=prm["base"], shape=main_shape, observed=obs, confidence=conf,
                        reason="; ".join(reasons), errors=e, timings=tm, gripper=main_shape[-1].tolist(),
                        exceeds=exceeds, resnet=resnet, frame_t=ft, frame_index=fi, rms=res.rms,
                        centreline_length=float(L_obs), explained=xp.as_dict())
