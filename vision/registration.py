"""Where the tray and the camera are in the robot base frame, and pixel <-> plane metres.

- Tray: the TCP touches >= 4 fiducials whose nominal positions in the tray
  frame are known; the rigid fit (Kabsch/Umeyama, no scale) gives base_T_tray
  and its RMS residual, refused above 2 mm (a mis-touched point or a wrong
  fiducial list would otherwise move every placement).
- Camera: a board lying on the tray at a known pose tray_T_board; solvePnP
  gives camera_T_board, so base_T_camera = base_T_tray . tray_T_board . board_T_camera.
- Each job: plane_to_camera = camera_T_base . base_T_tray . tray_T_plane(job.plane).

All transforms are 4x4 homogeneous matrices in metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from planning.frames import tray_T_plane
from planning.job import PlanePose
from planning.validate import ConfigError
from vision.calibration import BoardSpec, detect_board

MAX_TRAY_RMS = 0.002  # m


class RegistrationError(ConfigError):
    """A registration that must not be used (too large a residual, degenerate points, no board)."""


def invert(T) -> np.ndarray:
    T = np.asarray(T, float)
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def rigid_fit(P, Q) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising sum |R p_i + t - q_i|^2 (Umeyama without scale, proper rotation)."""
    P = np.asarray(P, float)
    Q = np.asarray(Q, float)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"rigid_fit: need two (N, 3) arrays of equal shape, got {P.shape} and {Q.shape}")
    pc, qc = P.mean(0), Q.mean(0)
    H = (P - pc).T @ (Q - qc)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return R, qc - R @ pc


def _spread_ok(P: np.ndarray, min_extent: float) -> bool:
    """The points must span a plane (not a line) for the rotation to be determined."""
    sv = np.linalg.svd(P - P.mean(0), compute_uv=False)
    return sv[1] / np.sqrt(len(P)) >= min_extent


def leave_one_out_errors(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Each point's distance from the fit of the others: a bad touch stands out, unlike in the joint fit."""
    out = np.zeros(len(P))
    for i in range(len(P)):
        keep = np.arange(len(P)) != i
        R, t = rigid_fit(P[keep], Q[keep])
        out[i] = np.linalg.norm(R @ P[i] + t - Q[i])
    return out


@dataclass(frozen=True)
class TrayRegistration:
    base_T_tray: np.ndarray   # 4x4
    rms: float                # m, RMS of the fitted residuals
    residuals: np.ndarray     # (N,) m, per fiducial
    names: tuple[str, ...] = ()


def register_tray(tcp_base, fiducials_tray, names=None, max_rms: float = MAX_TRAY_RMS,
                  min_extent: float = 0.01) -> TrayRegistration:
    """base_T_tray from TCP-touched fiducials: tcp_base (N, 3) in base, fiducials_tray (N, 3) in tray."""
    P = np.asarray(fiducials_tray, float)
    Q = np.asarray(tcp_base, float)
    names = tuple(names or (f"#{i}" for i in range(len(P))))
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise RegistrationError(f"fiducials: need matching (N, 3) lists, got {P.shape} and {Q.shape}")
    if len(P) < 4:
        raise RegistrationError(f"fiducials: need >= 4 touched points, got {len(P)} (fix: touch more fiducials)")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(Q))):
        raise RegistrationError("fiducials: non-finite coordinates (fix: re-enter the points)")
    if not _spread_ok(P, min_extent):
        raise RegistrationError("fiducials: the nominal points are (nearly) collinear "
                                "(fix: use fiducials spread over the tray)")
    R, t = rigid_fit(P, Q)
    res = np.linalg.norm(P @ R.T + t - Q, axis=1)
    rms = float(np.sqrt(np.mean(res ** 2)))
    if rms > max_rms:
        loo = leave_one_out_errors(P, Q)
        worst = int(np.argmax(loo))
        raise RegistrationError(
            f"tray registration refused: RMS residual {rms * 1e3:.2f} mm > {max_rms * 1e3:.1f} mm "
            f"(worst {names[worst]}, {loo[worst] * 1e3:.2f} mm off the fit of the others; "
            f"fix: re-touch it or check the nominal fiducials)")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return TrayRegistration(T, rms, res, names)


@dataclass(frozen=True)
class CameraRegistration:
    base_T_camera: np.ndarray   # 4x4
    camera_T_board: np.ndarray  # 4x4
    rms_px: float               # reprojection RMS of the board corners
    n_points: int


def board_pose(image: np.ndarray, board: BoardSpec, K, dist) -> tuple[np.ndarray, float, int]:
    """camera_T_board from one image by solvePnP (iterative, refined), its reprojection RMS and point count."""
    det = detect_board(image, board)
    if det is None:
        raise RegistrationError("register camera: board not found in the image "
                                "(fix: check --board/--cols/--rows and that the whole board is in view)")
    K = np.asarray(K, float)
    dist = np.asarray(dist, float).ravel()
    ok, rvec, tvec = cv2.solvePnP(det.object_points, det.image_points, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise RegistrationError("register camera: solvePnP failed (fix: use a sharper, closer view of the board)")
    rvec, tvec = cv2.solvePnPRefineLM(det.object_points, det.image_points, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(det.object_points, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - det.image_points) ** 2, axis=1))))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T, rms, len(det.image_points)


def register_camera(image: np.ndarray, board: BoardSpec, K, dist, base_T_tray, tray_T_board,
                    max_rms_px: float = 2.0) -> CameraRegistration:
    cam_T_board, rms, n = board_pose(image, board, K, dist)
    if rms > max_rms_px:
        raise RegistrationError(f"register camera refused: board reprojection RMS {rms:.2f} px > {max_rms_px} px "
                                "(fix: recalibrate the camera or retake the image)")
    base_T_cam = np.asarray(base_T_tray, float) @ np.asarray(tray_T_board, float) @ invert(cam_T_board)
    return CameraRegistration(base_T_cam, cam_T_board, rms, n)


def plane_to_camera(base_T_camera, base_T_tray, plane: PlanePose) -> np.ndarray:
    """camera_T_plane of a job's placement plane (camera.yaml's ``plane_to_camera``)."""
    return invert(base_T_camera) @ np.asarray(base_T_tray, float) @ tray_T_plane(plane)


def tray_T_board_from(x: float, y: float, z: float = 0.0, yaw: float = 0.0, flipped: bool = True) -> np.ndarray:
    """A board lying flat on the tray: origin (x, y, z), rotated by yaw about the tray normal.

    OpenCV board frames have z into the board (away from the printed side), so a
    board printed side up has its z along -tray z (``flipped``): x along tray x
    rotated by yaw, y along -tray y rotated by yaw.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, 0] = (c, s, 0.0)
    if flipped:
        T[:3, 1] = (s, -c, 0.0)
        T[:3, 2] = (0.0, 0.0, -1.0)
    else:
        T[:3, 1] = (-s, c, 0.0)
        T[:3, 2] = (0.0, 0.0, 1.0)
    T[:3, 3] = (x, y, z)
    return T


# --------------------------------------------------------------- pixel <-> plane (pure, for checks)

def plane_to_pixel(xy, K, dist, plane_to_camera_T) -> np.ndarray:
    """Plane points (N, 2) m -> pixels (N, 2) through K, dist and plane_to_camera."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    T = np.asarray(plane_to_camera_T, float)
    P = np.column_stack([xy, np.zeros(len(xy))])
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    px, _ = cv2.projectPoints(P, rvec, T[:3, 3], np.asarray(K, float), np.asarray(dist, float).ravel())
    return px.reshape(-1, 2)


def pixel_to_plane(px, K, dist, plane_to_camera_T) -> np.ndarray:
    """Pixels (N, 2) -> plane points (N, 2) m: undistort to a ray, intersect with the plane z = 0."""
    px = np.asarray(px, float).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    n = cv2.undistortPoints(px, np.asarray(K, float), np.asarray(dist, float).ravel(), criteria=crit).reshape(-1, 2)
    d = np.column_stack([n, np.ones(len(n))])
    T = np.asarray(plane_to_camera_T, float)
    R, t = T[:3, :3], T[:3, 3]
    normal = R[:, 2]
    denom = d @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (normal @ t) / denom
    P = lam[:, None] * d
    local = (P - t) @ R
    local[~(lam > 0)] = np.nan   # ray parallel to or pointing away from the plane
    return local[:, :2]


# --------------------------------------------------------------------------- files

def load_tray_yaml(path) -> TrayRegistration:
    """tray.yaml written by `dlo-cell register tray`."""
    from planning.frames import pose_to_matrix
    from planning.validate import Fields, load_yaml

    f = Fields(load_yaml(path), "", f"{path}: ")
    T = pose_to_matrix(f.vector("base_T_tray", 6))
    return TrayRegistration(T, f.num("rms", 0.0, ge=0.0), np.zeros(0))


def camera_for_job(camera_yaml, base_T_tray, plane: PlanePose):
    """The job's PinholeCamera: calibrated intrinsics, plane_to_camera from base_T_camera and the job plane."""
    from drivers.camera_model import PinholeCamera
    from planning.validate import load_yaml

    doc = load_yaml(camera_yaml)
    if "base_T_camera" not in doc:
        raise RegistrationError(f"{camera_yaml}: base_T_camera missing (fix: run 'dlo-cell register camera')")
    base_T_camera = np.asarray(doc["base_T_camera"], float)
    if base_T_camera.shape != (4, 4) or not np.all(np.isfinite(base_T_camera)):
        raise RegistrationError(f"{camera_yaml}: base_T_camera must be a 4x4 matrix (fix: re-run 'dlo-cell register camera')")
    doc = dict(doc)
    doc["plane_to_camera"] = plane_to_camera(base_T_camera, base_T_tray, plane).tolist()
    return PinholeCamera.from_dict(doc, str(camera_yaml))
