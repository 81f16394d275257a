"""The synthetic skeleton image the regressor sees (Algorithm 1, lines 2-3).

A centreline in the placement plane is moved into the base frame (translated to
the base point, rotated by -phi(0) so the base tangent points along +x) and
scaled by the arc length it covers, so the picture depends only on the elastica
parameters (k, s0 / L~, L_arc / L~). It is drawn as an anti-aliased polyline on
a fixed window: x in [X_MIN, X_MIN + SPAN], y in [-SPAN/2, SPAN/2].
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SPAN = 1.5      # window size in units of the arc length
X_MIN = -0.35   # the base sits left of centre: arcs leave it along +x


@dataclass(frozen=True)
class ImageSpec:
    size: int = 64          # pixels per side
    line_px: float = 1.5    # drawn line width (pixels)

    @property
    def scale(self) -> float:
        return self.size / SPAN


def to_base_frame(xy: np.ndarray, base) -> np.ndarray:
    """Plane points (N, 2) -> base frame: origin at (x0, y0), x along phi(0)."""
    x0, y0, phi0 = (float(b) for b in base)
    c, s = np.cos(phi0), np.sin(phi0)
    d = np.asarray(xy, float)[:, :2] - (x0, y0)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def from_base_frame(xy: np.ndarray, base) -> np.ndarray:
    x0, y0, phi0 = (float(b) for b in base)
    c, s = np.cos(phi0), np.sin(phi0)
    p = np.asarray(xy, float)
    return np.stack([x0 + c * p[:, 0] - s * p[:, 1], y0 + s * p[:, 0] + c * p[:, 1]], axis=1)


def render_normalized(local: np.ndarray, spec: ImageSpec = ImageSpec()) -> np.ndarray:
    """Draw a base-frame curve already divided by its arc length; float32 image in [0, 1]."""
    sc = spec.scale
    u = (local[:, 0] - X_MIN) * sc
    v = (SPAN / 2 - local[:, 1]) * sc          # image rows grow downwards
    pts = np.round(np.stack([u, v], axis=1) * 16).astype(np.int32)
    img = np.zeros((spec.size, spec.size), np.uint8)
    cv2.polylines(img, [pts], False, 255, thickness=max(1, int(round(spec.line_px))),
                  lineType=cv2.LINE_AA, shift=4)
    return img.astype(np.float32) / 255.0


def skeleton_image(xy: np.ndarray, base, arc_length: float, spec: ImageSpec = ImageSpec()) -> np.ndarray:
    """Centreline (N, 2) in the plane, from the base to the gripper -> the regressor's input."""
    local = to_base_frame(xy, base) / max(float(arc_length), 1e-9)
    return render_normalized(local, spec)
