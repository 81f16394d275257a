"""What counts as folded and as flat: the placement criteria every strip engine is judged by.

These are the judge's definitions, not physics, so both engines (``drivers/sim/strip.py``,
``drivers/sim/mujoco_strip.py``) apply the same ones to their own node positions, segment
angles and curvatures; a disagreement between engines is then a disagreement about the strip.
"""
from __future__ import annotations

import numpy as np


def far_pairs(s: np.ndarray, thickness: float, ds0: float) -> tuple[np.ndarray, np.ndarray]:
    """Node pairs (i < j) farther apart along s than a U-turn of the strip's thickness could bring
    together without it passing through itself."""
    i, j = np.triu_indices(len(s), 1)
    keep = (s[j] - s[i]) > 2.0 * thickness + 1.5 * ds0
    return i[keep], j[keep]


def fold_checks(p: np.ndarray, s: np.ndarray, seg_angles: np.ndarray, kappa: np.ndarray, thickness: float,
                surface_h: float, contact_tol: float, pairs) -> dict[str, tuple[bool, float, float]]:
    """Each fold test -> (active, s where, measure), for nodes ``p`` (n, >=2) at arclengths ``s``,
    the n-1 segment angles, the curvature at the n-2 inner nodes and ``pairs`` from ``far_pairs``:
    parts far apart along the strip closer than its thickness (overlap), a crease tighter than half
    the thickness (kink), the part lying on the tray doubling back (under)."""
    out = {}
    i, j = pairs
    d2 = (p[i, 0] - p[j, 0]) ** 2 + (p[i, 1] - p[j, 1]) ** 2
    close = np.flatnonzero(d2 < (0.9 * thickness) ** 2)
    out["fold_overlap"] = ((True, float(s[i[close[0]]]), float(np.sqrt(d2[close[0]]))) if close.size
                           else (False, 0.0, 0.0))
    kap = np.abs(kappa)
    c = int(np.argmax(kap)) if kap.size else 0
    out["fold_kink"] = (bool(kap.size and kap[c] > 2.0 / thickness), float(s[c + 1]) if kap.size else 0.0,
                        float(kap[c]) if kap.size else 0.0)
    on = p[:, 1] <= surface_h + contact_tol
    seg_on = on[:-1] & on[1:]
    cth = np.cos(seg_angles)
    dirs = np.sign(cth[seg_on & (np.abs(cth) > 0.2)])
    rev = bool(dirs.size and np.any(dirs != dirs[0]))
    out["fold_under"] = (rev, float(s[int(np.argmax(seg_on))]) if rev else 0.0, 0.0)
    return out


def is_flat(p: np.ndarray, seg_angles: np.ndarray, surface_h: float, ds0: float, tol: float, folded: bool) -> bool:
    """Every node within ``tol`` of the tray, the segments level (to tol over a segment, or 0.05
    rad), no fold."""
    level = np.abs(np.sin(seg_angles)) <= max(tol / max(ds0, 1e-9), 0.05)
    return bool(np.all(np.abs(p[:, 1] - surface_h) <= tol) and np.all(level) and not folded)
