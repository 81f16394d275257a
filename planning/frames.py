"""Frames: placement plane -> tray -> robot base, and the gripper mounting.

Plane frame: origin at the plane pose (x, y, z) in the tray frame, x along the
tray rotated by yaw about the tray normal, y up (the tray normal), z = x cross y.
A planned gripper pose (x, y, phi) is the point s = L_f where the strip leaves the
fingers and the strip's tangent there (pointing from the tip towards the gripper).

TCP frame (the UR convention: z is the approach axis): z_tcp = -t (from the
fingers into the free strip), x_tcp = the jaw closing axis (the in-plane normal
of t; its negative with ``CellGeometry.tool_turned``), y_tcp = z_tcp cross x_tcp. The TCP point lies ``geometry.tcp_depth`` along
t from where the strip leaves the fingers (0: the TCP is set at the fingertips).
UR poses are [x, y, z, rx, ry, rz] with a rotation vector.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planning.job import PlanePose


@dataclass(frozen=True)
class GripperGeometry:
    """Measured mounting of the Robotiq 2F-85 and how it holds the strip."""

    tcp_depth: float = 0.0         # m, TCP point along the strip tangent from the finger exit point
    finger_length: float = 0.045   # m, fingertip to knuckle, along the approach axis
    finger_width: float = 0.022    # m, each finger pad across the strip (in the plane, jaw axis)
    finger_depth: float = 0.022    # m, finger extent across the plane (out of plane)
    body_length: float = 0.15      # m, gripper body behind the fingers (collision proxy)
    body_radius: float = 0.045     # m


@dataclass(frozen=True)
class CellGeometry:
    """Where the tray is and how the gripper is mounted; from config until registration exists."""

    base_T_tray: tuple = (0.45, -0.10, 0.02, 0.0, 0.0, 0.0)   # UR pose of the tray frame in base
    gripper: GripperGeometry = field(default_factory=GripperGeometry)
    tray_size: tuple = (0.40, 0.30)   # m, x and y extent around the tray origin (centred)
    # Workspace box of the TCP in the base frame [xmin, ymin, zmin, xmax, ymax, zmax].
    workspace: tuple = (-0.80, -0.80, 0.0, 0.80, 0.80, 0.90)
    # The tool turned by pi about its approach axis (the wrist's last joint): the jaw axis points
    # against the in-plane normal, so the plane sees the held strip mirrored (its natural curl
    # negated; cell/curl.py turns it so the curl agrees with the planned bow).
    tool_turned: bool = False


# Rotation vector <-> matrix in plain numpy: scipy.spatial.transform costs ~0.13 s of CPU to import,
# which every `dlo-cell plan` process paid; tests/test_ur5e.py checks both against scipy (1e-12).

def rotvec_to_matrix(rv) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3): through the unit quaternion
    (a Taylor series for the half-angle sine below 1e-3 rad), as scipy does."""
    r = np.asarray(rv, dtype=float)
    ang = np.sqrt(np.sum(r * r, axis=-1))[..., None]
    small = ang <= 1e-3
    a2 = ang * ang
    scale = np.where(small, 0.5 - a2 / 48 + a2 * a2 / 3840, np.sin(ang / 2) / (ang + small))
    x, y, z = (r * scale)[..., 0], (r * scale)[..., 1], (r * scale)[..., 2]
    w = np.cos(ang / 2)[..., 0]
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    m = [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw),
         2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw),
         2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2]
    return np.stack(m, axis=-1).reshape(r.shape[:-1] + (3, 3))


def matrix_to_rotvec(R) -> np.ndarray:
    """Rotation vectors (..., 3), angle in [0, pi], of rotation matrices (..., 3, 3): through the
    unit quaternion from the largest of trace and diagonal (Shepperd), as scipy does."""
    m = np.asarray(R, dtype=float)
    shp = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    n = len(m)
    if np.any(np.linalg.det(m) <= 0):
        raise ValueError("matrix_to_rotvec: a matrix with a non-positive determinant is no rotation")
    # scipy's projection of a matrix that is not orthogonal (to its tolerance) onto the nearest rotation
    gram = m @ np.swapaxes(m, -1, -2)
    bad = ~np.all(np.abs(gram - np.eye(3)) <= 1e-12 + 1e-5 * np.eye(3), axis=(-2, -1))
    if bad.any():
        m = m.copy()
        U, _, Vt = np.linalg.svd(m[bad], full_matrices=False)
        m[bad] = U @ Vt
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    dec = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=1)
    choice = np.argmax(dec, axis=1)
    q = np.empty((n, 4))
    for i in range(3):
        sel = choice == i
        if sel.any():
            j, k = (i + 1) % 3, (i + 2) % 3
            ms = m[sel]
            q[sel, i] = 1.0 - tr[sel] + 2.0 * ms[:, i, i]
            q[sel, j] = ms[:, j, i] + ms[:, i, j]
            q[sel, k] = ms[:, k, i] + ms[:, i, k]
            q[sel, 3] = ms[:, k, j] - ms[:, j, k]
    sel = choice == 3
    if sel.any():
        ms = m[sel]
        q[sel, 0] = ms[:, 2, 1] - ms[:, 1, 2]
        q[sel, 1] = ms[:, 0, 2] - ms[:, 2, 0]
        q[sel, 2] = ms[:, 1, 0] - ms[:, 0, 1]
        q[sel, 3] = 1.0 + tr[sel]
    q /= np.sqrt(np.sum(q * q, axis=1))[:, None]
    q[q[:, 3] < 0] *= -1.0
    v = np.sqrt(np.sum(q[:, :3] * q[:, :3], axis=1))
    ang = 2.0 * np.arctan2(v, q[:, 3])
    small = ang <= 1e-3
    a2 = ang * ang
    scale = np.where(small, 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0,
                     ang / np.sin(0.5 * np.where(small, 1.0, ang)))
    return (scale[:, None] * q[:, :3]).reshape(shp + (3,))


def pose_to_matrix(pose) -> np.ndarray:
    """[x, y, z, rx, ry, rz] (rotation vector) -> 4x4 homogeneous matrix."""
    p = np.asarray(pose, dtype=float)
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(p[3:6])
    T[:3, 3] = p[:3]
    return T


def matrix_to_pose(T) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[:3, 3], matrix_to_rotvec(T[:3, :3])])


def tray_T_plane(plane: PlanePose) -> np.ndarray:
    c, s = np.cos(plane.yaw), np.sin(plane.yaw)
    T = np.eye(4)
    T[:3, 0] = (c, s, 0.0)         # plane x along the tray
    T[:3, 1] = (0.0, 0.0, 1.0)     # plane y up
    T[:3, 2] = (s, -c, 0.0)        # x cross y
    T[:3, 3] = (plane.x, plane.y, plane.z)
    return T


def base_T_plane(geometry: CellGeometry, plane: PlanePose) -> np.ndarray:
    return pose_to_matrix(geometry.base_T_tray) @ tray_T_plane(plane)


def plane_T_tcp(gripper_xyphi, geometry: CellGeometry) -> np.ndarray:
    """TCP frame in the plane frame for a gripper pose (x, y, phi) at s = L_f."""
    x, y, phi = (float(v) for v in gripper_xyphi)
    t = np.array([np.cos(phi), np.sin(phi), 0.0])
    n = np.array([-np.sin(phi), np.cos(phi), 0.0])
    z = -t
    xa = -n if geometry.tool_turned else n
    ya = np.cross(z, xa)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = xa, ya, z
    T[:3, 3] = np.array([x, y, 0.0]) + geometry.gripper.tcp_depth * t
    return T


def base_T_tcp(gripper_xyphi, plane: PlanePose, geometry: CellGeometry) -> np.ndarray:
    return base_T_plane(geometry, plane) @ plane_T_tcp(gripper_xyphi, geometry)


def tcp_pose(gripper_xyphi, plane: PlanePose, geometry: CellGeometry) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] of the TCP in the base frame."""
    return matrix_to_pose(base_T_tcp(gripper_xyphi, plane, geometry))


def plane_point_to_base(xy, plane: PlanePose, geometry: CellGeometry) -> np.ndarray:
    """Plane points (..., 2) -> base-frame points (..., 3)."""
    xy = np.asarray(xy, dtype=float)
    T = base_T_plane(geometry, plane)
    return xy[..., 0:1] * T[:3, 0] + xy[..., 1:2] * T[:3, 1] + T[:3, 3]
