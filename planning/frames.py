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
from scipy.spatial.transform import Rotation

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


def pose_to_matrix(pose) -> np.ndarray:
    """[x, y, z, rx, ry, rz] (rotation vector) -> 4x4 homogeneous matrix."""
    p = np.asarray(pose, dtype=float)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:6]).as_matrix()
    T[:3, 3] = p[:3]
    return T


def matrix_to_pose(T) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec()])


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
