"""Mask -> ordered centreline (medial axis) of a strip, in pixels.

Steps: close small gaps and fill holes, keep the strip's component (bridging a
broken mask), skeletonize, take the longest path of the skeleton graph (which
prunes every spur), smooth it, and extend both ends along their tangents to the
mask boundary: a skeleton stops about half a thickness short of each true end.
The result is ordered from the gripper end to the free tip.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from skimage.morphology import skeletonize


class MedialAxisError(ValueError):
    """The mask has no usable centreline (empty, a blob, ...); the message says why."""


@dataclass(frozen=True)
class Centreline:
    points: np.ndarray      # (N, 2) pixel (u, v), gripper end first, free tip last
    thickness_px: float     # strip thickness seen by the camera (2 x median inscribed radius)
    length_px: float        # polyline length after the end corrections
    n_components: int       # strip-sized components before bridging (1 for a clean mask)
    bridged: bool           # a broken mask was joined


def _fill_holes(m: np.ndarray) -> np.ndarray:
    """Fill every hole: redraw the outer contours filled (the strip has no real holes)."""
    cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = np.zeros(m.shape, np.uint8)
    cv2.drawContours(out, cs, -1, 1, thickness=cv2.FILLED)
    return out.astype(bool)


def _clean(mask: np.ndarray, close_px: int) -> np.ndarray:
    m = mask.astype(np.uint8)
    if close_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close_px + 1, 2 * close_px + 1))
        # pad so the closing does not erode the strip where it meets the frame
        pad = close_px + 1
        mp = cv2.copyMakeBorder(m, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
        m = cv2.morphologyEx(mp, cv2.MORPH_CLOSE, k)[pad:-pad, pad:-pad]
    return _fill_holes(m > 0)


def _components(m: np.ndarray):
    n, lab = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
    if n <= 1:
        return lab, []
    sizes = np.bincount(lab.ravel(), minlength=n)[1:]
    order = np.argsort(-sizes)
    return lab, [(int(i + 1), float(sizes[i])) for i in order]


def _edt(m: np.ndarray) -> np.ndarray:
    return cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def _bridge(m: np.ndarray, lab: np.ndarray, comps, min_frac: float, max_gap: float):
    """Join strip-sized components to the largest through their closest pixel pair."""
    main = lab == comps[0][0]
    joined = False
    for idx, size in comps[1:]:
        if size < min_frac * comps[0][1]:
            break
        a = np.argwhere(main)
        b = np.argwhere(lab == idx)
        a = a[:: max(1, len(a) // 800)]
        b = b[:: max(1, len(b) // 800)]
        d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if np.sqrt(d[i, j]) > max_gap:
            continue
        n = int(np.ceil(np.sqrt(d[i, j]))) * 2 + 2
        rr = np.linspace(a[i, 0], b[j, 0], n).round().astype(int)
        cc = np.linspace(a[i, 1], b[j, 1], n).round().astype(int)
        line = np.zeros_like(main)
        line[rr, cc] = True
        line = cv2.dilate(line.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        main = main | (lab == idx) | line
        joined = True
    return main, joined


def _longest_path(skel: np.ndarray) -> np.ndarray:
    """Pixel (row, col) path between the two farthest skeleton ends (double Dijkstra)."""
    rc = np.argwhere(skel)
    n = len(rc)
    if n < 2:
        return rc
    index = -np.ones(skel.shape, dtype=np.int64)
    index[rc[:, 0], rc[:, 1]] = np.arange(n)
    rows, cols, w = [], [], []
    H, W = skel.shape
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r2, c2 = rc[:, 0] + dr, rc[:, 1] + dc
        ok = (r2 >= 0) & (r2 < H) & (c2 >= 0) & (c2 < W)
        j = np.full(n, -1)
        j[ok] = index[r2[ok], c2[ok]]
        sel = j >= 0
        rows.append(np.arange(n)[sel])
        cols.append(j[sel])
        w.append(np.full(sel.sum(), np.hypot(dr, dc)))
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    g = coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    d0 = dijkstra(g, directed=False, indices=0)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    da, pred = dijkstra(g, directed=False, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(da), da, -1)))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return rc[np.array(path[::-1])]


def _resample(pts: np.ndarray, step: float) -> np.ndarray:
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return pts[:1]
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def _extend_to_boundary(pts: np.ndarray, mask: np.ndarray, max_px: float, fit_px: float,
                        max_deg: int = 2) -> np.ndarray:
    """Append points beyond the last one, following the curve, until the mask ends.

    The end is extrapolated with a quadratic in arclength fitted over the last
    ``fit_px``: a straight tangent would miss a curved end by ~kappa d^2 / 2
    (``max_deg=1``: a straight end, the free tip).
    """
    rev = pts[::-1]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(rev, axis=0).T))])
    n = max(4, int(np.searchsorted(s, min(fit_px, s[-1]))) + 1)
    if len(rev) < 4:
        return pts
    sw, w = s[:n], rev[:n]
    deg = min(max_deg, 2 if n >= 8 else 1)
    cu, cv = np.polyfit(sw, w[:, 0], deg), np.polyfit(sw, w[:, 1], deg)
    H, W = mask.shape
    # every half-pixel step at once (the same Horner arithmetic per element as one step at a
    # time), kept up to the first that leaves the frame or the mask
    d = 0.5 * np.arange(1, int(np.floor(2.0 * max_px)) + 1)
    if not len(d):
        return pts
    u, v = np.polyval(cu, -d), np.polyval(cv, -d)
    iu, iv = np.round(u), np.round(v)         # half to even, as round() of a float
    inside = (iv >= 0) & (iv < H) & (iu >= 0) & (iu < W)
    on = np.zeros(len(d), bool)
    on[inside] = mask[iv[inside].astype(int), iu[inside].astype(int)]
    n_on = int(np.argmin(on)) if not on.all() else len(on)
    out = np.stack([u[:n_on], v[:n_on]], axis=1)
    if not n_on:
        return pts
    # start the extension from the fitted end so there is no kink at the seam
    return np.vstack([pts[:-1], [[np.polyval(cu, 0.0), np.polyval(cv, 0.0)]], out])


def centreline(mask: np.ndarray, gripper_px=None, *, close_px: int | None = None,
               smooth_px: float = 2.0, bridge_frac: float = 0.05, step_px: float = 1.0) -> Centreline:
    """Ordered centreline of the strip in ``mask`` (H x W bool), gripper end first.

    ``gripper_px`` (u, v): where the fingers are in the image; the skeleton end
    nearest to it is the gripper end. Without it the upper end (smaller v) is.
    """
    full = np.asarray(mask).astype(bool)
    if full.ndim != 2 or not full.any():
        raise MedialAxisError("empty mask: no strip in view")
    # work on the bounding box (plus room for the closing): the cost is the crop's, not the frame's
    rows, cols = np.nonzero(full.any(axis=1))[0], np.nonzero(full.any(axis=0))[0]
    pad = 6
    r0, r1 = max(0, rows[0] - pad), min(full.shape[0], rows[-1] + pad + 1)
    c0, c1 = max(0, cols[0] - pad), min(full.shape[1], cols[-1] + pad + 1)
    m0 = full[r0:r1, c0:c1]
    if gripper_px is not None:
        gripper_px = np.asarray(gripper_px, float) - (c0, r0)
    dt0 = _edt(m0)
    r_est = float(np.percentile(dt0[dt0 > 0], 90))  # a rough inscribed radius
    cp = int(close_px) if close_px is not None else int(np.clip(round(0.5 * r_est), 1, 4))
    m = _clean(m0, cp)
    lab, comps = _components(m)
    n_big = sum(1 for _, s in comps if s >= bridge_frac * comps[0][1])
    m, bridged = _bridge(m, lab, comps, bridge_frac, max_gap=max(10.0, 8.0 * r_est))
    m = _fill_holes(m)
    skel = skeletonize(m)
    path = _longest_path(skel).astype(float)
    if len(path) < 3:
        raise MedialAxisError("mask is a blob, not a strip (skeleton shorter than 3 px)")
    pts = path[:, ::-1]  # (row, col) -> (u, v)
    dt = _edt(m)
    radius = max(0.5, float(np.median(dt[path[:, 0].astype(int), path[:, 1].astype(int)])) - 0.5)
    # orient: gripper end first
    if gripper_px is not None:
        g = np.asarray(gripper_px, float)
        if np.hypot(*(pts[-1] - g)) < np.hypot(*(pts[0] - g)):
            pts = pts[::-1]
    elif pts[-1, 1] < pts[0, 1]:
        pts = pts[::-1]
    pts = _resample(pts, step_px)
    # the skeleton forks into the corners of a square end: drop ~2 radii at each end, the
    # boundary extension below puts the ends back on the end faces' middles
    trim = int(round(2.0 * radius / step_px))
    if len(pts) > 2 * trim + 4:
        pts = pts[trim:len(pts) - trim]
    if smooth_px > 0 and len(pts) > 5:
        # smoothing in arclength keeps the ends where they are (mode='nearest')
        pts = ndimage.gaussian_filter1d(pts, smooth_px / step_px, axis=0, mode="nearest")
    fit = max(16.0, 6.0 * radius)
    reach = 4.0 * radius + 8.0   # trim + smoothing + the skeleton's own shortfall; the walk stops at the end face
    # the free tip carries no moment (kappa = 0 there, lying, pinned or hanging): a straight
    # extension; a quadratic would extrapolate the skeleton's bend into a corner of the end face
    pts = _extend_to_boundary(pts, m, reach, fit, max_deg=1 if gripper_px is not None else 2)
    pts = _extend_to_boundary(pts[::-1], m, reach, fit)[::-1]
    pts = _resample(pts, step_px)
    length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
    return Centreline(points=pts + (c0, r0), thickness_px=2.0 * radius, length_px=length,
                      n_components=max(1, n_big), bridged=bridged)
