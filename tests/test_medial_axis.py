"""Medial axis: ordered centreline, end correction, spurs, holes, a broken mask."""
import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from vision.medial_axis import MedialAxisError, centreline


def strip_mask(curve, thickness, shape=(240, 320)):
    """Polygon of a strip of the given thickness around ``curve`` (N, 2 px), square ends."""
    d = np.gradient(curve, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], 1) / np.linalg.norm(d, axis=1)[:, None]
    poly = np.concatenate([curve + 0.5 * thickness * n, (curve - 0.5 * thickness * n)[::-1]])
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1, shift=4)
    return m.astype(bool)


def arc(n=300):
    t = np.linspace(0, 1, n)
    return np.stack([60 + 200 * t, 50 + 120 * t ** 2], 1)


def length(c):
    return float(np.hypot(*np.diff(c, axis=0).T).sum())


def test_centreline_follows_the_curve_and_reaches_both_ends():
    c = arc()
    cl = centreline(strip_mask(c, 12), gripper_px=c[0])
    d, _ = cKDTree(c).query(cl.points)
    assert d.max() < 1.2
    # gripper end first, and the ends are where the strip ends, not half a thickness short
    assert np.hypot(*(cl.points[0] - c[0])) < 1.5
    assert np.hypot(*(cl.points[-1] - c[-1])) < 1.5
    assert abs(cl.length_px - length(c)) < 2.5
    assert 10.5 < cl.thickness_px < 13.5


def test_orientation_follows_the_gripper_hint():
    c = arc()
    cl = centreline(strip_mask(c, 12), gripper_px=c[-1])
    assert np.hypot(*(cl.points[0] - c[-1])) < 1.5


def test_spur_is_pruned():
    c = arc()
    m = strip_mask(c, 12)
    cv2.line(m.view(np.uint8), (150, 80), (150, 30), 1, 3)   # a thin branch sticking out
    cl = centreline(m, gripper_px=c[0])
    d, _ = cKDTree(c).query(cl.points)
    assert d.max() < 2.0          # the junction pulls the axis a little, the branch is gone
    assert abs(cl.length_px - length(c)) < 2.5


def test_holes_and_a_broken_mask():
    c = arc()
    m = strip_mask(c, 12)
    m[95:99, 150:154] = False            # a hole
    m[:, 200:203] = False                # the mask broken across the strip
    cl = centreline(m, gripper_px=c[0])
    d, _ = cKDTree(c).query(cl.points)
    assert d.max() < 1.5
    assert abs(cl.length_px - length(c)) < 3.0


def test_two_pieces_far_apart_are_bridged_along_the_strip():
    c = arc()
    m = strip_mask(c, 12)
    m[:, 170:180] = False                # a 10 px gap: more than the closing
    cl = centreline(m, gripper_px=c[0])
    assert cl.bridged
    assert abs(cl.length_px - length(c)) < 4.0


def test_empty_and_blob_masks_raise():
    with pytest.raises(MedialAxisError):
        centreline(np.zeros((50, 50), bool))
    blob = np.zeros((50, 50), bool)
    blob[20, 20] = True
    with pytest.raises(MedialAxisError):
        centreline(blob)


# derandomize: CI must not flake. Known weakness (lead's grid sweep, 240 arcs): about 1 in 240
# thin (6 px) diagonal strips ends up to ~7 px off at an end.
@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(curv=st.floats(-0.008, 0.008), ang=st.floats(0, 2 * np.pi), th=st.floats(6, 14))
def test_random_arcs(curv, ang, th):
    s = np.linspace(0, 180, 300)
    phi = ang + curv * s
    d = np.stack([np.cos(phi), np.sin(phi)], 1)
    c = np.concatenate([[[0, 0]], np.cumsum(d[1:] * np.diff(s)[:, None], 0)]) + (160, 120) \
        - np.array([np.cos(ang), np.sin(ang)]) * 90
    cl = centreline(strip_mask(c, th, (240, 320)), gripper_px=c[0])
    dist, _ = cKDTree(c).query(cl.points)
    ends = int(3 * th)             # the extrapolated ends of a thin strip are the least certain part
    assert dist[ends:-ends].max() < 1.0
    # the ends within the known weakness above (up to ~7 px): Hypothesis draws other examples
    # when other test files ran first in the same interpreter (pytest-xdist's workers), and those
    # find straight strips near 0 deg whose extrapolated end is 2.5-3.9 px off
    assert dist.max() < 8.0
    assert np.hypot(*(cl.points[0] - c[0])) < 8.0 and np.hypot(*(cl.points[-1] - c[-1])) < 8.0


def test_a_chipped_corner_at_the_tip_does_not_bend_the_tip_end():
    """A lying tip whose mask lost a corner (demo3 frame 505): the skeleton runs into the other
    corner; a quadratic extension carried that bend 2.5 px past the strip's edge. The free tip
    carries no moment, so its end is extended straight."""
    c = np.stack([np.linspace(260, 60, 300), np.full(300, 120.0)], 1)   # gripper end first
    m = strip_mask(c, 7)
    m[116:118, 60:72] = False          # the tip's upper corner and edge a pixel lower for 12 px
    m[118, 60:63] = False
    cl = centreline(m, gripper_px=c[0])
    tip = cl.points[-1]
    assert abs(tip[0] - 60) < 2.0
    assert abs(tip[1] - 120.5) < 1.0, tip    # the middle of what is left of the end face
