"""Pinhole camera looking at the vertical placement plane (DESIGN.md §6).

``camera.yaml`` keys: ``width``, ``height``, ``K`` (3x3), ``dist`` (OpenCV
k1 k2 p1 p2 k3), ``plane_to_camera`` (4x4, metres): a plane point (x, y) is the
camera-frame point ``plane_to_camera @ [x, y, 0, 1]``, projected with K and dist
exactly as ``cv2.projectPoints`` does. Other keys are kept in ``extra``.

Camera frame: OpenCV's (x right, y down in the image, z along the optical axis).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from planning.validate import ConfigError, Fields, load_yaml

# A Logitech C920-like webcam at 640x480: modest barrel distortion.
WEBCAM_DIST = (0.06, -0.18, 0.0, 0.0, 0.10)
_KEYS = ("width", "height", "K", "dist", "plane_to_camera")


def _matrix(f: Fields, key: str, rows: int, cols: int) -> np.ndarray:
    v = f.data.get(key)
    if v is None:
        raise f.error(key, f"missing (fix: add a {rows}x{cols} list of lists)")
    if not isinstance(v, (list, tuple)) or len(v) != rows:
        raise f.error(key, f"must be a {rows}x{cols} list of lists, got {v!r}")
    for i, row in enumerate(v):
        if not isinstance(row, (list, tuple)) or len(row) != cols:
            raise f.error(f"{key}[{i}]", f"must be a list of {cols} numbers, got {row!r}")
        for j, e in enumerate(row):
            if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(float(e)):
                raise f.error(f"{key}[{i}][{j}]", f"must be a finite number, got {e!r}")
    return np.array(v, dtype=float)


@dataclass(frozen=True)
class PinholeCamera:
    width: int
    height: int
    K: np.ndarray                 # 3x3 intrinsics
    dist: np.ndarray              # (5,) k1 k2 p1 p2 k3
    plane_to_camera: np.ndarray   # 4x4: plane frame -> camera frame
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float).reshape(3, 3)
        d = np.zeros(5)
        dv = np.asarray(self.dist, dtype=float).ravel()
        if dv.size not in (4, 5):
            raise ValueError(f"dist must have 4 or 5 coefficients, got {dv.size}")
        d[: dv.size] = dv
        T = np.asarray(self.plane_to_camera, dtype=float).reshape(4, 4)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "plane_to_camera", T)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- geometry -----------------------------------------------------------------
    @property
    def R(self) -> np.ndarray:
        return self.plane_to_camera[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.plane_to_camera[:3, 3]

    @property
    def camera_in_plane(self) -> np.ndarray:
        """Optical centre in plane coordinates (x, y, z), z along the plane normal."""
        return -self.R.T @ self.t

    def to_camera(self, xyz_plane) -> np.ndarray:
        """Plane-frame points (..., 3) -> camera-frame points (..., 3)."""
        p = np.asarray(xyz_plane, dtype=float)
        return p @ self.R.T + self.t

    def project3(self, xyz_plane) -> np.ndarray:
        """Plane-frame 3-D points (N, 3) -> pixels (N, 2), cv2.projectPoints semantics."""
        p = np.asarray(xyz_plane, dtype=float).reshape(-1, 3)
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        # rigid part in float64 here: cv2.Rodrigues loses ~1e-8 near a half turn (a camera
        # facing the plane is one); OpenCV then does the perspective divide and distortion
        pc = self.to_camera(p)
        px, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), self.K, self.dist)
        return px.reshape(-1, 2)

    def project(self, xy) -> np.ndarray:
        """Plane points (N, 2) -> pixels (N, 2)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return self.project3(np.column_stack([xy, np.zeros(len(xy))]))

    def depth(self, xy) -> np.ndarray:
        """Camera-frame z of plane points (N, 2): > 0 in front of the camera."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return xy @ self.R[2, :2] + self.t[2]

    def pixel_to_plane(self, px) -> np.ndarray:
        """Pixels (N, 2) -> plane points (N, 2): undistort, then intersect the ray with z = 0.

        Rays parallel to the plane or meeting it behind the camera give NaN.
        """
        px = np.asarray(px, dtype=float).reshape(-1, 2)
        if px.shape[0] == 0:
            return np.zeros((0, 2))
        d = np.column_stack([self._undistort(px), np.ones(len(px))])      # ray directions (camera)
        n = self.R[:, 2]                                                  # plane normal (camera)
        denom = d @ n
        lam = np.full(len(px), np.nan)
        ok = np.abs(denom) > 1e-12
        lam[ok] = (self.t @ n) / denom[ok]
        lam[lam <= 0] = np.nan
        P = lam[:, None] * d
        return ((P - self.t) @ self.R)[:, :2]

    def _undistort(self, px: np.ndarray) -> np.ndarray:
        """Pixels -> normalised undistorted coordinates: OpenCV's estimate, then Newton steps on
        the distortion model in float64 (OpenCV's own result is good to ~1e-8 only)."""
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        x, y = cv2.undistortPoints(px.reshape(-1, 1, 2), self.K, self.dist, None, None, None,
                                   crit).reshape(-1, 2).T.astype(float)
        K = self.K
        yd = (px[:, 1] - K[1, 2]) / K[1, 1]
        xd = (px[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        k1, k2, p1, p2, k3 = self.dist
        for _ in range(4):
            r2 = x * x + y * y
            rad = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
            dr = k1 + 2 * k2 * r2 + 3 * k3 * r2 ** 2
            fx = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            fy = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            a = rad + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
            b = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
            c = rad + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
            det = a * c - b * b
            ok = np.abs(det) > 1e-12
            x = np.where(ok, x - (c * fx - b * fy) / np.where(ok, det, 1.0), x)
            y = np.where(ok, y - (a * fy - b * fx) / np.where(ok, det, 1.0), y)
        return np.column_stack([x, y])

    def in_image(self, px, margin: float = 0.0) -> np.ndarray:
        px = np.asarray(px, dtype=float).reshape(-1, 2)
        return ((px[:, 0] >= margin) & (px[:, 0] <= self.width - 1 - margin)
                & (px[:, 1] >= margin) & (px[:, 1] <= self.height - 1 - margin))

    def metres_per_pixel(self, xy=(0.0, 0.0)) -> float:
        """Scale at a plane point: mean of the two pixel axes' footprints."""
        p = np.asarray(xy, dtype=float).reshape(2)
        e = 1e-4
        a = self.project(np.array([p, p + (e, 0.0), p + (0.0, e)]))
        return e / (0.5 * (np.linalg.norm(a[1] - a[0]) + np.linalg.norm(a[2] - a[0])))

    # -- files ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "plane_to_camera": self.plane_to_camera.tolist(),
        }
        d.update({k: v for k, v in self.extra.items() if k not in _KEYS})
        return d

    def to_yaml(self, path: str | Path) -> Path:
        p = Path(path)
        p.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None))
        return p

    @classmethod
    def from_dict(cls, doc: dict, source: str = "") -> PinholeCamera:
        src = f"{source}: " if source else ""
        f = Fields(doc, "", src)
        width = f.integer("width", ge=1, le=100000)
        height = f.integer("height", ge=1, le=100000)
        K = _matrix(f, "K", 3, 3)
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise f.error("K", f"fx and fy (K[0][0], K[1][1]) must be > 0, got {K[0, 0]:g}, {K[1, 1]:g}")
        if not np.allclose(K[2], (0.0, 0.0, 1.0)) or abs(K[1, 0]) > 0:
            raise f.error("K", "must be upper triangular with last row [0, 0, 1] (fix: give OpenCV's camera matrix)")
        dist_raw = doc.get("dist")
        n = len(dist_raw) if isinstance(dist_raw, (list, tuple)) and len(dist_raw) in (4, 5) else 5
        dist = f.vector("dist", n)
        T = _matrix(f, "plane_to_camera", 4, 4)
        if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)):
            raise f.error("plane_to_camera", "last row must be [0, 0, 0, 1]")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise f.error("plane_to_camera", "rotation part must be orthonormal with det +1 (fix: re-export it)")
        if not np.isfinite(np.linalg.norm(T)) or abs(T[2, 3]) + np.linalg.norm(T[:3, 3]) == 0:
            raise f.error("plane_to_camera", "the plane origin must not sit at the optical centre")
        extra = {k: v for k, v in doc.items() if k not in _KEYS}
        return cls(width, height, K, np.array(dist), T, extra)

    @classmethod
    def from_yaml(cls, path: str | Path) -> PinholeCamera:
        return cls.from_dict(load_yaml(path), str(path))


def plane_to_camera_from(base_T_camera, base_T_plane) -> np.ndarray:
    """camera_T_plane = inv(base_T_camera) @ base_T_plane (both 4x4 in the robot base frame)."""
    bc = np.asarray(base_T_camera, dtype=float)
    bp = np.asarray(base_T_plane, dtype=float)
    inv = np.eye(4)
    inv[:3, :3] = bc[:3, :3].T
    inv[:3, 3] = -bc[:3, :3].T @ bc[:3, 3]
    return inv @ bp


def looking_at_plane(region, *, width: int = 640, height: int = 480, fx: float = 600.0,
                     fy: float | None = None, distance: float = 0.5, dist=WEBCAM_DIST,
                     elevation: float = 0.0, side: int = 1, margin: float = 1.15) -> PinholeCamera:
    """A plausible webcam looking at the placement plane in profile.

    ``region`` = (xmin, xmax, ymin, ymax) in the plane (e.g. the tray span and the
    hanging strip's height range). The optical axis meets the plane at the region's
    centre; the camera stands ``distance`` m off the plane on the +z side (``side=1``,
    plane x to the right of the image, y up) or the -z side (mirrored), moved back if
    needed so the region (times ``margin``) fits. ``elevation`` raises the camera and
    pitches it down by that angle (rad) so the tray top shows as a band.
    """
    xmin, xmax, ymin, ymax = (float(v) for v in region)
    if not (xmax > xmin and ymax > ymin):
        raise ConfigError(f"camera region: need xmin < xmax and ymin < ymax, got {region!r}")
    if side not in (1, -1):
        raise ConfigError(f"camera side: must be 1 or -1, got {side!r}")
    fy = fx if fy is None else fy
    cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    need = max(margin * (xmax - xmin) * fx / width, margin * (ymax - ymin) * fy / height)
    # the slant range shrinks the view only by cos(elevation) vertically; the margin covers it
    d = max(float(distance), need)
    ce, se = np.cos(elevation), np.sin(elevation)
    centre = np.array([cx, cy + d * se, side * d * ce])          # optical centre, plane frame
    z_c = np.array([cx, cy, 0.0]) - centre
    z_c /= np.linalg.norm(z_c)                                    # optical axis
    x_c = np.array([float(side), 0.0, 0.0])                       # image right = plane +x (mirrored on -z)
    x_c -= z_c * (x_c @ z_c)
    x_c /= np.linalg.norm(x_c)
    y_c = np.cross(z_c, x_c)                                      # image down
    R = np.vstack([x_c, y_c, z_c])                                # rows: camera axes in the plane frame
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centre
    K = np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fy, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return PinholeCamera(width, height, K, np.asarray(dist, dtype=float), T)
