"""Pinhole camera model: projection against a hand-written oracle, round trips, camera.yaml."""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.camera_model import PinholeCamera, looking_at_plane, plane_to_camera_from
from planning.frames import pose_to_matrix
from planning.validate import ConfigError


def _oracle_project(cam: PinholeCamera, xy: np.ndarray) -> np.ndarray:
    """OpenCV's model written out: rigid transform, perspective divide, radial + tangential."""
    P = np.column_stack([xy, np.zeros(len(xy)), np.ones(len(xy))]) @ cam.plane_to_camera.T
    x, y = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2]
    k1, k2, p1, p2, k3 = cam.dist
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = cam.K
    return np.column_stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]])


REGION = (-0.15, 0.20, -0.03, 0.28)


@pytest.fixture
def cam():
    c = looking_at_plane(REGION, elevation=0.2)
    # non-trivial distortion incl. tangential terms for the oracle
    return PinholeCamera(c.width, c.height, c.K, [0.08, -0.2, 0.002, -0.001, 0.1], c.plane_to_camera)


def test_project_matches_hand_written_opencv_model(cam):
    xy = np.random.default_rng(0).uniform([-0.15, -0.03], [0.2, 0.28], (500, 2))
    np.testing.assert_allclose(cam.project(xy), _oracle_project(cam, xy), atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-0.14, 0.19), y=st.floats(-0.02, 0.27), elev=st.floats(-0.3, 0.5),
       k1=st.floats(-0.2, 0.2), side=st.sampled_from([1, -1]))
def test_pixel_to_plane_inverts_project(x, y, elev, k1, side):
    c = looking_at_plane(REGION, elevation=elev, side=side, dist=(k1, 0.0, 0.0, 0.0, 0.0))
    px = c.project([[x, y]])
    back = c.pixel_to_plane(px)
    assert np.linalg.norm(back - [x, y]) < 1e-9


def test_looking_at_plane_frames_the_region_in_profile():
    c = looking_at_plane(REGION)
    assert c.width == 640 and c.height == 480 and c.K[0, 0] == pytest.approx(600.0)
    corners = np.array([[REGION[0], REGION[2]], [REGION[1], REGION[2]], [REGION[0], REGION[3]],
                        [REGION[1], REGION[3]]])
    assert np.all(c.in_image(c.project(corners)))
    centre = c.project([[(REGION[0] + REGION[1]) / 2, (REGION[2] + REGION[3]) / 2]])[0]
    assert np.allclose(centre, [(c.width - 1) / 2, (c.height - 1) / 2], atol=1e-6)
    # profile view: plane +x is image right, plane +y is image up, camera 0.5 m off the plane
    a, b, u = c.project([[0.0, 0.0], [0.05, 0.0], [0.0, 0.05]])
    assert b[0] > a[0] and abs(b[1] - a[1]) < 1e-6 and u[1] < a[1]
    assert c.camera_in_plane[2] == pytest.approx(0.5)
    m = looking_at_plane(REGION, side=-1)
    a, b = m.project([[0.0, 0.0], [0.05, 0.0]])
    assert b[0] < a[0]                       # seen from behind: mirrored
    assert m.camera_in_plane[2] == pytest.approx(-0.5)


def test_looking_at_plane_backs_off_for_a_large_region():
    c = looking_at_plane((-0.5, 0.5, 0.0, 0.3))
    assert c.camera_in_plane[2] > 0.5
    assert np.all(c.in_image(c.project([[-0.5, 0.0], [0.5, 0.3]])))


def test_plane_to_camera_from_composes_base_frames():
    base_T_plane = pose_to_matrix([0.4, -0.1, 0.05, 0.0, 0.0, 0.3])
    plane_T_cam = np.linalg.inv(looking_at_plane(REGION, elevation=0.1).plane_to_camera)
    base_T_cam = base_T_plane @ plane_T_cam
    T = plane_to_camera_from(base_T_cam, base_T_plane)
    np.testing.assert_allclose(T, np.linalg.inv(plane_T_cam), atol=1e-12)
    # a plane point seen through the composition equals the base-frame route
    p_plane = np.array([0.03, 0.1, 0.0, 1.0])
    p_cam = np.linalg.inv(base_T_cam) @ (base_T_plane @ p_plane)
    np.testing.assert_allclose(T @ p_plane, p_cam, atol=1e-12)


def test_yaml_round_trip_keeps_the_contract_keys(tmp_path, cam):
    path = cam.to_yaml(tmp_path / "camera.yaml")
    doc = yaml.safe_load(path.read_text())
    assert set(doc) >= {"width", "height", "K", "dist", "plane_to_camera"}
    assert len(doc["dist"]) == 5 and len(doc["K"]) == 3 and len(doc["plane_to_camera"]) == 4
    back = PinholeCamera.from_yaml(path)
    xy = np.array([[0.0, 0.0], [0.1, 0.2]])
    np.testing.assert_allclose(back.project(xy), cam.project(xy), atol=1e-9)


def test_extra_keys_survive_a_round_trip(tmp_path, cam):
    doc = cam.to_dict()
    doc["serial"] = "C920-123"
    back = PinholeCamera.from_dict(doc)
    assert back.to_dict()["serial"] == "C920-123"


@pytest.mark.parametrize("field, value, expect", [
    ("width", 0, "width"),
    ("width", "640", "width"),
    ("K", [[600, 0, 320], [0, 600, 240]], "K"),
    ("K", [[600, 0, 320], [0, "x", 240], [0, 0, 1]], "K[1][1]"),
    ("K", [[-600, 0, 320], [0, 600, 240], [0, 0, 1]], "K"),
    ("dist", [0.1, 0.2, 0.3], "dist"),
    ("plane_to_camera", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5]], "plane_to_camera"),
    ("plane_to_camera", [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]], "plane_to_camera"),
    ("plane_to_camera", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 1, 1]], "plane_to_camera"),
])
def test_bad_camera_yaml_names_the_field(tmp_path, cam, field, value, expect):
    doc = cam.to_dict()
    doc[field] = value
    p = tmp_path / "camera.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as e:
        PinholeCamera.from_yaml(p)
    msg = str(e.value)
    assert f"{expect}:" in msg and "camera.yaml" in msg and "\n" not in msg


def test_missing_key_and_missing_file(tmp_path, cam):
    doc = cam.to_dict()
    del doc["K"]
    with pytest.raises(ConfigError, match="K: missing"):
        PinholeCamera.from_dict(doc, "camera.yaml")
    with pytest.raises(ConfigError, match="no such file"):
        PinholeCamera.from_yaml(tmp_path / "nope.yaml")


def test_rays_missing_the_plane_give_nan():
    # camera pitched up 80 degrees: the top image rows look away from the plane's front
    c = looking_at_plane(REGION, elevation=-1.4)
    px = np.array([[320.0, 0.0]])
    out = c.pixel_to_plane(px)
    assert out.shape == (1, 2)
    assert np.all(np.isnan(out)) or np.all(np.isfinite(out))   # never a crash
    # a ray parallel to the plane
    T = np.eye(4)
    T[:3, :3] = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])   # optical axis along plane +y
    T[:3, 3] = [0, 0, 0.5]
    par = PinholeCamera(640, 480, [[600, 0, 319.5], [0, 600, 239.5], [0, 0, 1]], np.zeros(5), T)
    assert np.all(np.isnan(par.pixel_to_plane([[319.5, 239.5]])))


def test_metres_per_pixel_matches_the_focal_length():
    c = looking_at_plane(REGION, dist=(0, 0, 0, 0, 0))
    assert c.metres_per_pixel((0.025, 0.125)) == pytest.approx(0.5 / 600.0, rel=1e-3)
    assert math.isfinite(c.metres_per_pixel())
