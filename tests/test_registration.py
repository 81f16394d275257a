"""Tray and camera registration against known transforms on the mock cell; pixel <-> plane both ways."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from cell.cli import main as cli
from planning.frames import CellGeometry, plane_point_to_base, pose_to_matrix
from planning.job import PlanePose
from vision.calibration import BoardSpec, render_board_view
from vision.registration import (
    RegistrationError,
    invert,
    pixel_to_plane,
    plane_to_camera,
    plane_to_pixel,
    register_camera,
    register_tray,
    rigid_fit,
    tray_T_board_from,
)

BASE_T_TRAY = pose_to_matrix([0.45, -0.10, 0.02, 0.0, 0.0, 0.12])
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
DIST = np.array([0.06, -0.18, 0.0, 0.0, 0.10])
SIZE = (640, 480)
BOARD = BoardSpec("chessboard", 9, 6, 0.025)
# tray corners and centre marks (tray frame, m)
FIDUCIALS = np.array([[-0.2, -0.15, 0.0], [0.2, -0.15, 0.0], [0.2, 0.15, 0.0], [-0.2, 0.15, 0.0], [0.0, 0.0, 0.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """base_T_camera of a camera at eye looking at target (OpenCV axes: z forward, y down)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


BASE_T_CAMERA = look_at([0.50, -0.55, 0.45], (BASE_T_TRAY @ [0.0, 0.0, 0.0, 1.0])[:3])


def rotations():
    return st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)


@settings(max_examples=60, deadline=None)
@given(q=rotations(), t=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
       n=st.integers(3, 12), seed=st.integers(0, 2 ** 16))
def test_rigid_fit_is_exact_without_noise(q, t, n, seed):
    R = Rotation.from_quat(q).as_matrix()
    P = np.random.default_rng(seed).uniform(-0.3, 0.3, (n, 3))
    Q = P @ R.T + np.asarray(t)
    R_fit, t_fit = rigid_fit(P, Q)
    np.testing.assert_allclose(R_fit, R, atol=1e-9)
    np.testing.assert_allclose(t_fit, t, atol=1e-9)
    assert np.linalg.det(R_fit) == pytest.approx(1.0)


@settings(max_examples=40, deadline=None)
@given(q=rotations(), seed=st.integers(0, 2 ** 16))
def test_tray_registration_with_touch_noise(q, seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = rng.uniform(-0.6, 0.6, 3)
    touched = FIDUCIALS @ T[:3, :3].T + T[:3, 3] + rng.normal(0.0, 0.0003, FIDUCIALS.shape)  # 0.3 mm per touch
    reg = register_tray(touched, FIDUCIALS)
    assert reg.rms < 0.001
    assert np.linalg.norm(reg.base_T_tray[:3, 3] - T[:3, 3]) < 0.002
    angle = np.linalg.norm(Rotation.from_matrix(reg.base_T_tray[:3, :3] @ T[:3, :3].T).as_rotvec())
    assert angle < np.radians(0.5)


def test_tray_registration_refuses_above_2mm_and_degenerate_points():
    touched = FIDUCIALS @ BASE_T_TRAY[:3, :3].T + BASE_T_TRAY[:3, 3]
    bad = touched.copy()
    bad[2] += (0.0, 0.0, 0.010)                 # one fiducial touched 10 mm off
    with pytest.raises(RegistrationError, match=r"refused: RMS residual .* > 2.0 mm.*worst #2"):
        register_tray(bad, FIDUCIALS)
    ok = register_tray(touched + np.random.default_rng(0).normal(0, 0.0005, touched.shape), FIDUCIALS)
    assert ok.rms < 0.002
    with pytest.raises(RegistrationError, match=">= 4"):
        register_tray(touched[:3], FIDUCIALS[:3])
    line = np.column_stack([np.linspace(0, 0.3, 5), np.zeros(5), np.zeros(5)])
    with pytest.raises(RegistrationError, match="collinear"):
        register_tray(line + (0.4, 0.0, 0.0), line)
    with pytest.raises(RegistrationError, match="non-finite"):
        register_tray(np.where(touched == touched[0, 0], np.nan, touched), FIDUCIALS)


def board_image(base_T_camera=BASE_T_CAMERA, tray_T_board=None):
    tray_T_board = tray_T_board_from(-0.1, 0.06, yaw=0.05) if tray_T_board is None else tray_T_board
    cam_T_board = invert(base_T_camera) @ BASE_T_TRAY @ tray_T_board
    rvec = cv2.Rodrigues(cam_T_board[:3, :3])[0]
    img = render_board_view(BOARD, K, DIST, rvec, cam_T_board[:3, 3], SIZE)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), tray_T_board


def test_camera_registration_recovers_base_T_camera():
    img, tray_T_board = board_image()
    reg = register_camera(img, BOARD, K, DIST, BASE_T_TRAY, tray_T_board)
    assert reg.rms_px < 0.2 and reg.n_points == 54
    assert np.linalg.norm(reg.base_T_camera[:3, 3] - BASE_T_CAMERA[:3, 3]) < 0.002
    dR = reg.base_T_camera[:3, :3] @ BASE_T_CAMERA[:3, :3].T
    assert np.linalg.norm(Rotation.from_matrix(dR).as_rotvec()) < np.radians(0.2)


def test_camera_registration_without_a_board_is_refused():
    blank = np.full((SIZE[1], SIZE[0], 3), 90, np.uint8)
    with pytest.raises(RegistrationError, match="board not found"):
        register_camera(blank, BOARD, K, DIST, BASE_T_TRAY, np.eye(4))


@pytest.mark.parametrize("plane", [PlanePose(-0.08, 0.0, 0.0, 0.0), PlanePose(0.05, 0.03, 0.0, 0.4)])
def test_plane_to_camera_and_pixels_both_ways(plane):
    from drivers.camera_model import PinholeCamera

    T = plane_to_camera(BASE_T_CAMERA, BASE_T_TRAY, plane)
    cam = PinholeCamera(SIZE[0], SIZE[1], K, DIST, T)
    xy = np.column_stack([np.linspace(-0.1, 0.1, 9), np.linspace(0.0, 0.15, 9)])
    # independent route: plane -> base (planning.frames) -> camera -> cv2.projectPoints
    geom = CellGeometry(base_T_tray=tuple(np.r_[BASE_T_TRAY[:3, 3], Rotation.from_matrix(BASE_T_TRAY[:3, :3]).as_rotvec()]))
    pb = plane_point_to_base(xy, plane, geom)
    pc = pb @ invert(BASE_T_CAMERA)[:3, :3].T + invert(BASE_T_CAMERA)[:3, 3]
    px_ref, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), K, DIST)
    px = cam.project(xy)
    np.testing.assert_allclose(px, px_ref.reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(plane_to_pixel(xy, K, DIST, T), px, atol=1e-9)
    np.testing.assert_allclose(cam.pixel_to_plane(px), xy, atol=1e-7)
    np.testing.assert_allclose(pixel_to_plane(px, K, DIST, T), xy, atol=1e-7)


def test_registered_camera_maps_pixels_to_plane_metres_within_a_millimetre():
    """End to end: board image -> base_T_camera -> job plane -> pixel_to_plane against the truth."""
    from vision.registration import camera_for_job

    img, tray_T_board = board_image()
    reg = register_camera(img, BOARD, K, DIST, BASE_T_TRAY, tray_T_board)
    plane = PlanePose(-0.08, 0.0, 0.0, 0.0)
    true_cam_T = plane_to_camera(BASE_T_CAMERA, BASE_T_TRAY, plane)
    xy = np.column_stack([np.linspace(-0.08, 0.12, 11), np.linspace(0.0, 0.2, 11)])
    px = plane_to_pixel(xy, K, DIST, true_cam_T)
    est = pixel_to_plane(px, K, DIST, plane_to_camera(reg.base_T_camera, BASE_T_TRAY, plane))
    assert np.abs(est - xy).max() < 0.001
    del camera_for_job  # imported to check it exists; the CLI test below uses it through the file


def test_cli_register_tray_and_camera(tmp_path, capsys):
    from drivers.camera_model import PinholeCamera
    from vision.registration import camera_for_job, load_tray_yaml

    rng = np.random.default_rng(3)
    touched = FIDUCIALS @ BASE_T_TRAY[:3, :3].T + BASE_T_TRAY[:3, 3] + rng.normal(0, 0.0003, FIDUCIALS.shape)
    pts = {"fiducials": [{"name": n, "tray": f.tolist(), "tcp": t.tolist() + [3.14, 0.0, 0.0]}
                         for n, f, t in zip("ABCDE", FIDUCIALS, touched)]}
    (tmp_path / "points.yaml").write_text(yaml.safe_dump(pts))
    assert cli(["register", "tray", "--points", str(tmp_path / "points.yaml"), "--out", str(tmp_path / "tray.yaml")]) == 0
    tray = load_tray_yaml(tmp_path / "tray.yaml")
    assert np.abs(tray.base_T_tray[:3, 3] - BASE_T_TRAY[:3, 3]).max() < 0.001

    img, _ = board_image(tray_T_board=tray_T_board_from(-0.1, 0.06, yaw=0.05))
    cv2.imwrite(str(tmp_path / "board.png"), img)
    camera = {"width": SIZE[0], "height": SIZE[1], "K": K.tolist(), "dist": DIST.tolist(),
              "plane_to_camera": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]]}
    (tmp_path / "camera.yaml").write_text(yaml.safe_dump(camera))
    job = tmp_path / "job.yaml"
    job.write_text("name: j\ndlo: {profile: steak}\nplane: {x: -0.08, y: 0.0, z: 0.0, yaw: 0.0}\n"
                   "start: {x: -0.16, y: 0.0, z: 0.3}\ntarget: {x: 0.0, direction: right}\n")
    rc = cli(["register", "camera", "--image", str(tmp_path / "board.png"), "--camera", str(tmp_path / "camera.yaml"),
              "--tray", str(tmp_path / "tray.yaml"), "--board", "chessboard", "--cols", "9", "--rows", "6",
              "--square", "0.025", "--board-pose", "-0.1", "0.06", "0.05", "--job", str(job),
              "--out", str(tmp_path / "cam_reg.yaml")])
    assert rc == 0, capsys.readouterr().err
    cam = PinholeCamera.from_yaml(tmp_path / "cam_reg.yaml")
    truth = plane_to_camera(BASE_T_CAMERA, BASE_T_TRAY, PlanePose(-0.08, 0.0, 0.0, 0.0))
    assert np.abs(cam.plane_to_camera[:3, 3] - truth[:3, 3]).max() < 0.004
    cam2 = camera_for_job(tmp_path / "cam_reg.yaml", tray.base_T_tray, PlanePose(-0.08, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(cam2.plane_to_camera, cam.plane_to_camera, atol=1e-6)

    # a mis-touched fiducial: one line, exit 2, nothing written
    pts["fiducials"][1]["tcp"][2] += 0.01
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(pts))
    capsys.readouterr()
    assert cli(["register", "tray", "--points", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "t2.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert "refused" in err and "worst" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "t2.yaml").exists()
    (tmp_path / "typo.yaml").write_text("fiducials:\n  - {name: A, tray: [0, 0], tcp: [0, 0, 0]}\n")
    assert cli(["register", "tray", "--points", str(tmp_path / "typo.yaml"), "--out", str(tmp_path / "t3.yaml")]) == 2
    assert "fiducials[0].tray" in capsys.readouterr().err


def test_refusal_names_the_mis_touched_fiducial_when_the_layout_can_tell():
    """With 3x3 marks over the tray a single bad touch is identifiable by leave-one-out."""
    gx, gy = np.meshgrid([-0.15, 0.0, 0.15], [-0.1, 0.0, 0.1])
    fid = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(9)])
    names = [f"F{i}" for i in range(9)]
    for bad in (0, 4, 7):
        touched = fid @ BASE_T_TRAY[:3, :3].T + BASE_T_TRAY[:3, 3]
        touched[bad] += (0.004, -0.006, 0.005)
        with pytest.raises(RegistrationError, match=f"worst F{bad},"):
            register_tray(touched, fid, names)
