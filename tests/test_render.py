"""Renderer: strip pixels where the camera model puts them, the mask, determinism, empty scenes."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.camera_model import looking_at_plane
from drivers.sim.render import RenderStyle, SceneRenderer, render_scene, render_with_mask
from planning import elastica as el
from planning.job import load_dlo_profile

STEAK = load_dlo_profile("steak")
CHEESE = load_dlo_profile("yellow_cheese")
TRAY = (0.0, (-0.15, 0.25))


@pytest.fixture(scope="module")
def cam():
    return looking_at_plane((-0.12, 0.22, -0.03, 0.25), elevation=0.15)


def _arc(n=101, k=0.5, ratio=0.6, L=0.18):
    Lt = L / ratio
    sh = el.shape(k, Lt / 4, Lt, np.linspace(0, L, n), 0.0, 0.0, 0.6)
    return sh.xyphi()


def test_strip_pixels_land_where_project_says(cam):
    xyphi = _arc()
    img, mask = render_with_mask(cam, xyphi, STEAK, style=RenderStyle.clean())
    px = np.round(cam.project(xyphi[:, :2])).astype(int)
    inside = cam.in_image(px)
    assert inside.all()
    assert mask[px[:, 1], px[:, 0]].all()                         # the centreline is covered
    np.testing.assert_array_equal(img[px[5:-5, 1], px[5:-5, 0]],
                                  np.broadcast_to(np.array(STEAK.color_bgr, np.uint8), (len(px) - 10, 3)))
    # points half a thickness plus 3 pixels away, either side, are not
    n = np.column_stack([-np.sin(xyphi[:, 2]), np.cos(xyphi[:, 2])])
    off = 0.5 * STEAK.thickness + 3 * cam.metres_per_pixel(xyphi[50, :2])
    for sgn in (1, -1):
        q = np.round(cam.project(xyphi[10:-10, :2] + sgn * off * n[10:-10])).astype(int)
        assert not mask[q[:, 1], q[:, 0]].any()


def test_mask_area_matches_the_strip_footprint(cam):
    xyphi = _arc()
    for dlo in (STEAK, CHEESE):
        _, mask = render_with_mask(cam, xyphi, dlo, style=RenderStyle.clean())
        length = np.sum(np.linalg.norm(np.diff(xyphi[:, :2], axis=0), axis=1))
        mpp = cam.metres_per_pixel(xyphi[50, :2])
        lpx, wpx = length / mpp, dlo.thickness / mpp
        # polygon rasterisation adds up to about one pixel across the band
        assert lpx * (wpx - 0.5) < mask.sum() < lpx * (wpx + 1.5), (mask.sum(), lpx * wpx)


def test_same_seed_same_image_other_seed_other_image(cam):
    xyphi = _arc()
    kw = {"gripper_xyphi": xyphi[-1], "tray": TRAY, "style": RenderStyle()}
    a = render_scene(cam, xyphi, STEAK, rng=np.random.default_rng(3), **kw)
    b = render_scene(cam, xyphi, STEAK, rng=np.random.default_rng(3), **kw)
    c = render_scene(cam, xyphi, STEAK, rng=np.random.default_rng(4), **kw)
    assert a.dtype == np.uint8 and a.shape == (cam.height, cam.width, 3)
    np.testing.assert_array_equal(a, b)
    assert np.mean(np.abs(a.astype(int) - c.astype(int))) > 1.0
    # a video scene too: same seed, same sequence of frames
    r1 = SceneRenderer(cam, STEAK, tray=TRAY, rng=np.random.default_rng(9))
    r2 = SceneRenderer(cam, STEAK, tray=TRAY, rng=np.random.default_rng(9))
    for _ in range(3):
        np.testing.assert_array_equal(r1.render(xyphi, xyphi[-1])[0], r2.render(xyphi, xyphi[-1])[0])


def test_no_strip_gives_an_empty_mask(cam):
    for strip in (None, np.zeros((0, 3)), np.array([[0.0, 0.1, 1.0]])):
        img, mask = render_with_mask(cam, strip, STEAK, tray=TRAY, gripper_xyphi=[0.0, 0.2, 1.5],
                                     rng=np.random.default_rng(0))
        assert img.shape == (cam.height, cam.width, 3) and not mask.any()


def test_strip_behind_the_camera_or_far_outside_is_skipped(cam):
    behind = _arc()
    behind = behind.copy()
    behind[:, 0] += 50.0                                      # far off to the side
    _, mask = render_with_mask(cam, behind, STEAK, style=RenderStyle.clean())
    assert not mask.any()


def test_gripper_fingers_hide_the_strip_from_the_mask(cam):
    xyphi = _arc()
    style = RenderStyle.clean()
    _, bare = render_with_mask(cam, xyphi, STEAK, style=style)
    # fingers across the middle of the strip
    _, held = render_with_mask(cam, xyphi, STEAK, style=style, gripper_xyphi=xyphi[50] + [0, 0, math.pi / 2])
    assert held.sum() < bare.sum()
    assert not (held & ~bare).any()


def test_tray_gripper_and_lighting_change_the_image(cam):
    xyphi = _arc()
    clean = RenderStyle.clean()
    plain = render_scene(cam, xyphi, STEAK, style=clean)
    with_tray = render_scene(cam, xyphi, STEAK, style=clean, tray=TRAY)
    assert np.any(plain != with_tray)
    # the tray top is drawn half a thickness under the resting centreline
    col = cam.project([[0.1, -0.5 * STEAK.thickness - 0.002]])[0].round().astype(int)
    assert tuple(with_tray[col[1], col[0]]) != tuple(plain[col[1], col[0]])
    bright = render_scene(cam, xyphi, STEAK, style=clean.with_(gain=(1.3, 1.3)))
    assert bright.astype(float).mean() > plain.astype(float).mean() + 10
    noisy = render_scene(cam, xyphi, STEAK, style=clean.with_(noise_sigma=(5.0, 5.0)),
                         rng=np.random.default_rng(1))
    assert 3.0 < np.std(noisy.astype(float) - plain.astype(float)) < 7.0


def test_food_colour_comes_from_the_profile(cam):
    xyphi = _arc()
    img, mask = render_with_mask(cam, xyphi, CHEESE, style=RenderStyle.clean())
    mean = img[mask].astype(float).mean(axis=0)
    np.testing.assert_allclose(mean, CHEESE.color_bgr, atol=3.0)


def test_interfaces_positional_extras_form(cam):
    xyphi = _arc()
    a = render_scene(cam, xyphi, STEAK, {"gripper": xyphi[-1], "tray": TRAY}, np.random.default_rng(2))
    b = render_scene(cam, xyphi, STEAK, gripper_xyphi=xyphi[-1], tray=TRAY, rng=np.random.default_rng(2))
    np.testing.assert_array_equal(a, b)
