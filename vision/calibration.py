"""Camera intrinsics and distortion from chessboard or ChArUco images (OpenCV).

Board conventions (also used by ``vision.registration``):

- ``chessboard``: ``cols`` x ``rows`` *inner corners*; board frame origin at the
  first inner corner, x along the ``cols`` direction, z out of the printed side
  away from the viewer (OpenCV's object points (i*square, j*square, 0)). A
  chessboard is symmetric under a half turn, so the detected corner order is
  fixed here so that the board's x axis points to the right in the image.
- ``charuco``: ``cols`` x ``rows`` *squares*, markers ``marker`` m wide from
  ``dictionary``; the markers make the pose unique.

``render_board_view`` draws a board through a known camera (intrinsics,
distortion, pose) by ray casting every pixel, so calibration and registration
can be tested against the truth on the mock cell.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from planning.validate import ConfigError

BOARD_KINDS = ("chessboard", "charuco")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
# camera.yaml needs a plane_to_camera before registration: the plane facing the camera 1 m ahead,
# flagged by plane_to_camera_registered: false
PLACEHOLDER_PLANE_TO_CAMERA = np.array([[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 1.0], [0, 0, 0, 1.0]])


@dataclass(frozen=True)
class BoardSpec:
    kind: str          # chessboard | charuco
    cols: int          # chessboard: inner corners; charuco: squares
    rows: int
    square: float      # m, side of one square
    marker: float = 0.0            # m, ChArUco marker side (default 0.7 square)
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self):
        if self.kind not in BOARD_KINDS:
            raise ConfigError(f"board: must be one of {'|'.join(BOARD_KINDS)}, got {self.kind!r}")
        low = 3
        if self.cols < low or self.rows < low - (self.kind == "chessboard"):
            raise ConfigError(f"board: cols and rows must be >= {low}, got {self.cols}x{self.rows} "
                              f"(fix: count the {'inner corners' if self.kind == 'chessboard' else 'squares'})")
        if self.kind == "chessboard" and self.cols == self.rows:
            raise ConfigError("board: a square chessboard is ambiguous under a quarter turn "
                              "(fix: use a board with cols != rows)")
        if not (self.square > 0 and np.isfinite(self.square)):
            raise ConfigError(f"board.square: must be > 0 m, got {self.square}")
        if self.kind == "charuco" and not hasattr(cv2.aruco, self.dictionary):
            raise ConfigError(f"board.dictionary: unknown ArUco dictionary {self.dictionary!r} (fix: e.g. DICT_4X4_50)")

    @property
    def marker_size(self) -> float:
        return self.marker if self.marker > 0 else 0.7 * self.square

    def charuco(self):
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker_size, d)

    def object_points(self) -> np.ndarray:
        """All board corner points (N, 3) in the board frame."""
        if self.kind == "charuco":
            return np.asarray(self.charuco().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel() * self.square, j.ravel() * self.square, np.zeros(i.size)], axis=1)


@dataclass(frozen=True)
class Detection:
    object_points: np.ndarray   # (N, 3) board frame
    image_points: np.ndarray    # (N, 2) pixels


def _gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _orient_chessboard(corners: np.ndarray, board: BoardSpec) -> np.ndarray:
    """Fix the half-turn ambiguity: the first row's direction (board +x) points right in the image."""
    grid = corners.reshape(board.rows, board.cols, 2)
    if grid[0, -1, 0] - grid[0, 0, 0] < 0:
        grid = grid[::-1, ::-1]
    return grid.reshape(-1, 2)


def detect_board(image: np.ndarray, board: BoardSpec) -> Detection | None:
    """Board corners in one image, sub-pixel refined; None when the board is not found."""
    gray = _gray(image)
    if board.kind == "chessboard":
        ok, corners = cv2.findChessboardCornersSB(gray, (board.cols, board.rows),
                                                  flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
        if not ok:
            ok, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows))
            if not ok:
                return None
            corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
        pts = _orient_chessboard(corners.reshape(-1, 2).astype(np.float64), board)
        return Detection(board.object_points(), pts)
    cb = board.charuco()
    det = cv2.aruco.CharucoDetector(cb)
    ch_corners, ch_ids, _, _ = det.detectBoard(gray)
    if ch_ids is None or len(ch_ids) < 6:
        return None
    obj, img = cb.matchImagePoints(ch_corners, ch_ids)
    return Detection(np.asarray(obj, np.float64).reshape(-1, 3), np.asarray(img, np.float64).reshape(-1, 2))


@dataclass
class Calibration:
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray           # k1 k2 p1 p2 k3
    rms: float                 # px, reprojection RMS over all views
    per_view_rms: list[float] = field(default_factory=list)
    used: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def calibrate(images: list[np.ndarray], board: BoardSpec, names: list[str] | None = None,
              min_views: int = 4) -> Calibration:
    """Intrinsics and 5-coefficient distortion from views of one board."""
    if not images:
        raise ConfigError("calibrate: no images (fix: give a folder with board images)")
    names = names or [f"image {i}" for i in range(len(images))]
    sizes = {im.shape[:2] for im in images}
    if len(sizes) != 1:
        raise ConfigError(f"calibrate: images differ in size {sorted(sizes)} (fix: use one camera mode)")
    h, w = images[0].shape[:2]
    obj, img, used, skipped = [], [], [], []
    for name, im in zip(names, images):
        d = detect_board(im, board)
        if d is None or len(d.image_points) < 6:
            skipped.append(name)
            continue
        obj.append(d.object_points.astype(np.float32))
        img.append(d.image_points.astype(np.float32))
        used.append(name)
    if len(used) < min_views:
        raise ConfigError(f"calibrate: board found in {len(used)} of {len(images)} images, need >= {min_views} "
                          f"(fix: check --board/--cols/--rows, or add views)")
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, (w, h), None, None)
    per_view = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - i) ** 2, axis=1)))))
    return Calibration(w, h, K, np.asarray(dist, float).ravel()[:5], float(rms), per_view, used, skipped)


def load_images(folder: str | Path) -> tuple[list[np.ndarray], list[str]]:
    p = Path(folder)
    if not p.is_dir():
        raise ConfigError(f"--images: {p} is not a folder (fix: give the folder holding the board images)")
    files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ConfigError(f"--images: no {'/'.join(IMAGE_SUFFIXES)} files in {p}")
    images, names = [], []
    for f in files:
        im = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if im is None:
            raise ConfigError(f"--images: {f.name} is not a readable image (fix: remove it)")
        images.append(im)
        names.append(f.name)
    return images, names


def camera_yaml_dict(cal: Calibration, plane_to_camera: np.ndarray | None = None) -> dict:
    """camera.yaml (DESIGN §6 keys) plus calibration diagnostics."""
    doc = {
        "width": int(cal.width),
        "height": int(cal.height),
        "K": np.asarray(cal.K, float).tolist(),
        "dist": np.asarray(cal.dist, float).ravel().tolist(),
        "plane_to_camera": (PLACEHOLDER_PLANE_TO_CAMERA if plane_to_camera is None
                            else np.asarray(plane_to_camera)).tolist(),
        "calibration": {"rms_px": float(cal.rms), "views": len(cal.used),
                        "per_view_rms_px": [round(v, 4) for v in cal.per_view_rms]},
    }
    if plane_to_camera is None:
        doc["plane_to_camera_registered"] = False  # placeholder until `dlo-cell register camera`
    return doc


def write_yaml(path: str | Path, doc: dict) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


# --------------------------------------------------------------------------- synthetic views

def board_texture(board: BoardSpec, px_per_square: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Printed board image and the affine map board (x, y) m -> texture pixels (2x3)."""
    pps = px_per_square
    s = board.square
    if board.kind == "charuco":
        tex = board.charuco().generateImage((board.cols * pps, board.rows * pps), marginSize=0)
        margin = pps
        tex = cv2.copyMakeBorder(tex, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
        # ChArUco object points: origin at the board's top-left corner, x right, y down in the image.
        A = np.array([[pps / s, 0, margin], [0, pps / s, margin]], float)
        return tex, A
    nx, ny = board.cols + 1, board.rows + 1   # squares
    margin = pps
    tex = np.full((ny * pps + 2 * margin, nx * pps + 2 * margin), 255, np.uint8)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                tex[margin + j * pps: margin + (j + 1) * pps, margin + i * pps: margin + (i + 1) * pps] = 0
    # inner corner (0, 0) is the far corner of square (0, 0)
    A = np.array([[pps / s, 0, margin + pps], [0, pps / s, margin + pps]], float)
    return tex, A


def render_board_view(board: BoardSpec, K, dist, rvec, tvec, size: tuple[int, int],
                      background: int = 128, supersample: int = 2, px_per_square: int = 60) -> np.ndarray:
    """Grey image (H, W) of the board seen by a camera with pose camera_T_board = (rvec, tvec).

    Exact ray casting: each (super-sampled) pixel is undistorted to a ray,
    intersected with the board plane and looked up in the board texture.
    """
    w, h = size
    ss = supersample
    K = np.asarray(K, float)
    dist = np.asarray(dist, float).ravel()
    tex, A = board_texture(board, px_per_square)
    uu, vv = np.meshgrid((np.arange(w * ss) + 0.5) / ss - 0.5, (np.arange(h * ss) + 0.5) / ss - 0.5)
    px = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    xy = cv2.undistortPoints(px, K, dist, R=None, P=None, criteria=crit).reshape(-1, 2)
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))
    t = np.asarray(tvec, float).reshape(3)
    d = np.column_stack([xy, np.ones(len(xy))])
    n = R[:, 2]
    lam = (n @ t) / (d @ n)
    P = lam[:, None] * d - t
    b = P @ R                         # R^T (P - t), row vectors
    tx = A[0, 0] * b[:, 0] + A[0, 2]
    ty = A[1, 1] * b[:, 1] + A[1, 2]
    behind = lam <= 0
    tx[behind] = -1e6
    # texture coordinates are edge-based; remap samples at pixel centres
    mapx = (tx - 0.5).reshape(h * ss, w * ss).astype(np.float32)
    mapy = (ty - 0.5).reshape(h * ss, w * ss).astype(np.float32)
    img = cv2.remap(tex, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=background)
    if ss > 1:
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return img
