"""Does the rebuilt shape explain what the camera saw? (a frame it does not is not confident)

The elastica fit only answers to the centreline's points; a centreline can be fitted well and still
be the wrong strip: a look-alike of the strip's colour, a mask of another shape than the one
rebuilt, a strip partly hidden, a mask that ends away from the fingers. Three checks against the
image, each in the camera's own pixels:

- the band: the estimated shape drawn with the strip's width through the camera model, against
  the mask. ``mask_explained`` is the fraction of the mask inside the band (grown by a
  tolerance): mask the estimate does not account for is something else, or a strip elsewhere.
  ``band_covered`` is the fraction of the estimated centreline (less the stretch the fingers
  hide) that lies on the mask (grown by the same tolerance): an estimate that runs where the
  camera sees no strip was extrapolated, not seen. ``iou`` of the band and the mask is reported.
- the fingers: the gripper holds the strip, so the mask must reach the fingers' projection
  (``gripper_gap``, metres in the plane from the fingers to the nearest mask pixel), and the
  estimate's gripper end must be at the fingers (``end_gap``) and leave them along the fingers'
  own angle (``end_angle``: the fingers clamp the strip, so its tangent there is theirs; a
  look-alike that the fit bends to reach the fingers arrives at another angle).

Pure functions of the mask, the camera and the estimate (numbers, no decisions): vision.pipeline
turns them into confidence with its limits.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Explained:
    mask_explained: float      # fraction of mask pixels within the estimated band (+ tolerance)
    band_covered: float        # fraction of the estimated centreline (outside the fingers) on the mask
    iou: float                 # band (strip's width) vs mask
    gripper_gap: float         # m, fingers' projection to the nearest mask pixel, in the plane (nan: not known)
    end_gap: float             # m, the estimate's gripper end to the fingers, in the plane (nan: not known)
    tol_px: float              # the tolerance the band and the mask were grown by
    end_angle: float = math.nan  # rad, |estimate's tangent at the gripper end - the fingers' angle| (nan: not known)

    def as_dict(self) -> dict:
        return {k: (round(float(v), 4) if math.isfinite(v) else float(v)) for k, v in asdict(self).items()}


NOT_EXPLAINED = Explained(0.0, 0.0, 0.0, math.inf, math.inf, 0.0, math.inf)


def _polyline(img: np.ndarray, px: np.ndarray, width: float) -> None:
    import cv2

    pts = np.round(px * 4).astype(np.int32)          # 2 fractional bits: sub-pixel vertices
    cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, 1, thickness=max(1, int(round(width))),
                  lineType=cv2.LINE_8, shift=2)


def explain(mask: np.ndarray, camera, shape_xy: np.ndarray, width_m: float, gripper_xy, hide_m: float,
            tol_m: float, box=None, far_m: float = 0.05) -> Explained:
    """How well the estimated shape ``shape_xy`` ((N, 2+) plane metres, tip first, the gripper end
    last, evenly spaced in arclength) explains the full-frame ``mask``; ``gripper_xy`` the fingers in
    the plane, (x, y, phi) with the fingers' angle (None: not known, the finger checks give nan;
    no angle, or a shape without its tangent column: ``end_angle`` nan). ``width_m``: the strip's
    width in the plane; ``hide_m``: the stretch next to the fingers that they may hide; ``tol_m``:
    how far the mask may lie from the band (blur, the mask's own pixel error); ``box``: the region
    (x0, y0, x1, y1) px that holds the mask, where the drawing is done (the mask's box when None);
    ``far_m``: the farthest the fingers' distance to the mask is measured (beyond: ``far_m``)."""
    import cv2

    from vision.segment import mask_box

    mask = np.asarray(mask, bool)
    H, W = mask.shape
    shp3 = np.asarray(shape_xy, float)
    shp = shp3[:, :2]
    # without the fingers' pose (the strip is not where the plan holds it) the band alone is judged
    known = gripper_xy is not None
    g3 = np.asarray(gripper_xy if known else shp[-1], float).reshape(-1)
    g = g3[:2]
    end_angle = math.nan
    if known and len(g3) >= 3 and shp3.shape[1] >= 3:
        end_angle = abs(float((shp3[-1, 2] - g3[2] + math.pi) % (2 * math.pi) - math.pi))
    if box is None:
        box = mask_box(mask)
    if box is None or len(shp) < 2 or not np.all(np.isfinite(shp)) or not np.all(np.isfinite(g)):
        return NOT_EXPLAINED
    px = camera.project(shp)
    gpx = camera.project(g[None])[0]
    if not (np.all(np.isfinite(px)) and np.all(np.isfinite(gpx))):
        return NOT_EXPLAINED
    mpp = camera.metres_per_pixel(shp[len(shp) // 2])
    width_px, tol_px = width_m / mpp, max(1.5, tol_m / mpp)
    # the window: the mask's box and the estimate, padded by the band's reach
    pad = int(math.ceil(width_px + tol_px)) + 2
    x0 = int(max(0, min(box[0], px[:, 0].min(), gpx[0]) - pad))
    y0 = int(max(0, min(box[1], px[:, 1].min(), gpx[1]) - pad))
    x1 = int(min(W, max(box[2], px[:, 0].max(), gpx[0]) + pad))
    y1 = int(min(H, max(box[3], px[:, 1].max(), gpx[1]) + pad))
    if x1 - x0 < 2 or y1 - y0 < 2:
        return NOT_EXPLAINED
    m = np.ascontiguousarray(mask[y0:y1, x0:x1]).view(np.uint8)
    n_mask = int(cv2.countNonZero(m))
    if n_mask == 0:
        return NOT_EXPLAINED
    loc = px - (x0, y0)
    band = np.zeros_like(m)
    _polyline(band, loc, width_px)
    wide = np.zeros_like(m)
    _polyline(wide, loc, width_px + 2 * tol_px)
    explained = cv2.countNonZero(m & wide) / n_mask
    union = cv2.countNonZero(m | band)
    iou = cv2.countNonZero(m & band) / max(1, union)
    # the centreline outside the fingers' stretch, on the mask grown by the tolerance
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(shp, axis=0).T))])
    seen = s <= s[-1] - hide_m
    covered = 1.0
    if seen.sum() >= 2:
        line = np.zeros_like(m)
        _polyline(line, loc[seen], 1)
        r = int(math.ceil(tol_px))
        grown = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        n_line = cv2.countNonZero(line)
        covered = cv2.countNonZero(line & grown) / max(1, n_line)
    # the fingers: distance to the nearest mask pixel, looked for in a patch around them that
    # reaches ``far_m`` (a mask farther away is "far": the distance is then at least that)
    r = int(math.ceil(min(far_m, 1.0) / mpp))
    gx, gy = int(round(gpx[0])), int(round(gpx[1]))
    pa, pb = max(0, gx - r), max(0, gy - r)
    patch = mask[pb:max(pb, min(H, gy + r + 1)), pa:max(pa, min(W, gx + r + 1))]
    ys, xs = np.nonzero(patch)
    gap_px = float(np.min(np.hypot(xs + pa - gpx[0], ys + pb - gpx[1]))) if len(xs) else math.inf
    gap = gap_px * mpp if math.isfinite(gap_px) else far_m
    end_gap = float(np.hypot(*(shp[-1] - g)))
    return Explained(mask_explained=float(explained), band_covered=float(covered), iou=float(iou),
                     gripper_gap=float(gap) if known else math.nan, end_gap=end_gap if known else math.nan,
                     tol_px=float(tol_px), end_angle=end_angle)
