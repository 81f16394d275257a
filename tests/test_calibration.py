"""Camera calibration against synthetic board views rendered through a known camera."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from cell.cli import main as cli
from planning.validate import ConfigError
from vision.calibration import BoardSpec, calibrate, detect_board, render_board_view

K_TRUE = np.array([[610.0, 0.0, 322.5], [0.0, 606.0, 241.0], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.11, 0.06, 0.0008, -0.0005, 0.0])
SIZE = (640, 480)


def random_views(board: BoardSpec, n: int, seed: int):
    """Poses camera_T_board that keep the whole board in view, tilted up to ~30 degrees."""
    rng = np.random.default_rng(seed)
    centre = board.object_points().mean(0)
    views = []
    while len(views) < n:
        rvec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        R = cv2.Rodrigues(rvec)[0]
        tvec = np.array([rng.uniform(-0.09, 0.09), rng.uniform(-0.07, 0.07), rng.uniform(0.3, 0.45)]) - R @ centre
        px, _ = cv2.projectPoints(board.object_points(), rvec, tvec, K_TRUE, DIST_TRUE)
        px = px.reshape(-1, 2)
        if px.min() > 12 and px[:, 0].max() < SIZE[0] - 12 and px[:, 1].max() < SIZE[1] - 12:
            views.append((rvec, tvec, render_board_view(board, K_TRUE, DIST_TRUE, rvec, tvec, SIZE)))
    return views


def covered_pixels(views, board: BoardSpec) -> np.ndarray:
    """Where the views put board corners: the part of the image the calibration has data for."""
    pts = [cv2.projectPoints(board.object_points(), r, t, K_TRUE, DIST_TRUE)[0].reshape(-1, 2) for r, t, _ in views]
    return np.concatenate(pts)


def distortion_gap_px(K, dist, px) -> float:
    """Largest pixel disagreement with the true camera at pixels px: compares the models, not the coefficients."""
    px = np.asarray(px, float).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(px, K_TRUE, DIST_TRUE).reshape(-1, 2)
    P = np.column_stack([rays, np.ones(len(rays))])
    est, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, dist)
    return float(np.abs(est.reshape(-1, 2) - px.reshape(-1, 2)).max())


@pytest.fixture(scope="module")
def chess_views():
    return random_views(BoardSpec("chessboard", 9, 6, 0.025), 9, seed=1)


def test_chessboard_calibration_recovers_the_camera(chess_views):
    board = BoardSpec("chessboard", 9, 6, 0.025)
    cal = calibrate([v[2] for v in chess_views], board)
    assert cal.rms < 0.2
    assert not cal.skipped
    np.testing.assert_allclose(np.diag(cal.K)[:2], np.diag(K_TRUE)[:2], rtol=5e-3)
    np.testing.assert_allclose(cal.K[:2, 2], K_TRUE[:2, 2], atol=3.0)
    assert distortion_gap_px(cal.K, cal.dist, covered_pixels(chess_views, board)) < 1.0


def test_charuco_calibration_recovers_the_camera():
    board = BoardSpec("charuco", 8, 6, 0.03, 0.022)
    views = random_views(board, 8, seed=2)
    cal = calibrate([v[2] for v in views], board)
    assert cal.rms < 0.3
    np.testing.assert_allclose(np.diag(cal.K)[:2], np.diag(K_TRUE)[:2], rtol=1e-2)
    assert distortion_gap_px(cal.K, cal.dist, covered_pixels(views, board)) < 1.5


def test_detected_corners_match_the_projection(chess_views):
    board = BoardSpec("chessboard", 9, 6, 0.025)
    rvec, tvec, img = chess_views[0]
    det = detect_board(img, board)
    truth, _ = cv2.projectPoints(det.object_points, rvec, tvec, K_TRUE, DIST_TRUE)
    assert np.abs(truth.reshape(-1, 2) - det.image_points).max() < 0.3


def test_chessboard_order_is_fixed_under_a_half_turn():
    board = BoardSpec("chessboard", 9, 6, 0.025)
    centre = board.object_points().mean(0)
    for yaw in (0.0, np.pi):   # the same board turned by half a turn about its normal
        R = cv2.Rodrigues(np.array([0.0, 0.0, yaw]))[0]
        tvec = np.array([0.0, 0.0, 0.4]) - R @ centre
        det = detect_board(render_board_view(board, K_TRUE, DIST_TRUE, (0.0, 0.0, yaw), tvec, SIZE), board)
        grid = det.image_points.reshape(6, 9, 2)
        assert grid[0, -1, 0] > grid[0, 0, 0]   # board +x points right in the image either way


def test_cli_writes_a_camera_yaml_the_camera_model_loads(tmp_path, chess_views):
    from drivers.camera_model import PinholeCamera

    for i, (_, _, img) in enumerate(chess_views):
        cv2.imwrite(str(tmp_path / f"view{i:02d}.png"), img)
    out = tmp_path / "camera.yaml"
    rc = cli(["calibrate", "camera", "--images", str(tmp_path), "--board", "chessboard", "--cols", "9",
              "--rows", "6", "--square", "0.025", "--out", str(out)])
    assert rc == 0
    cam = PinholeCamera.from_yaml(out)
    assert (cam.width, cam.height) == SIZE
    np.testing.assert_allclose(cam.K[0, 0], K_TRUE[0, 0], rtol=5e-3)
    assert yaml.safe_load(out.read_text())["calibration"]["rms_px"] < 0.2


def test_cli_refuses_wrong_board_and_empty_folder(tmp_path, chess_views, capsys):
    for i, (_, _, img) in enumerate(chess_views[:5]):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), img)
    args = ["calibrate", "camera", "--images", str(tmp_path), "--board", "chessboard", "--square", "0.025",
            "--out", str(tmp_path / "c.yaml")]
    assert cli(args + ["--cols", "7", "--rows", "5"]) == 2        # miscounted corners: board never found
    err = capsys.readouterr().err
    assert "board found in 0 of 5" in err and len(err.strip().splitlines()) == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli(["calibrate", "camera", "--images", str(empty), "--cols", "9", "--rows", "6", "--square", "0.025",
                "--out", str(tmp_path / "c.yaml")]) == 2
    assert not (tmp_path / "c.yaml").exists()


def test_board_spec_rejects_ambiguous_and_bad_boards():
    with pytest.raises(ConfigError, match="square chessboard"):
        BoardSpec("chessboard", 6, 6, 0.02)
    with pytest.raises(ConfigError, match="square"):
        BoardSpec("chessboard", 9, 6, -0.02)
    with pytest.raises(ConfigError, match="dictionary"):
        BoardSpec("charuco", 8, 6, 0.03, dictionary="DICT_NOPE")


def test_blank_images_give_no_detection():
    board = BoardSpec("chessboard", 9, 6, 0.025)
    assert detect_board(np.full((480, 640), 128, np.uint8), board) is None
    with pytest.raises(ConfigError, match="board found in 0"):
        calibrate([np.full((480, 640, 3), 128, np.uint8)] * 4, board)
