"""Stage spaces: shapes from configurations, links between stages, frames and TCP poses."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning import elastica as E
from planning import frames
from planning import stages as S
from planning.frames import CellGeometry
from planning.job import load_job


@pytest.fixture(scope="module", params=["default", "salmon_left"])
def setup(request):
    return S.Setup(load_job(f"config/jobs/{request.param}.yaml"), CellGeometry())


def test_stage1_straight_and_touch(setup):
    g = setup.touch_gripper_tray()
    b = S.stage1(setup, g[None])
    sh = b.shape[0]
    assert sh.shape == (101, 3)
    assert np.allclose(sh[:, 0], setup.x_tip) and np.allclose(sh[:, 2], math.pi / 2)
    assert abs(sh[0, 1] - setup.h) < 1e-12 and abs(sh[-1, 1] - (setup.h + setup.L_f)) < 1e-12
    assert np.allclose(b.frame[0], setup.plane_frame())   # the touch pose lies in the job plane


def test_stage1_semi_spatial_frame_reproduces_gripper(setup):
    g = np.array([[0.01, 0.03, 0.3, 0.4]])
    b = S.stage1(setup, g)
    T = frames.base_T_plane(setup.geometry, S.frame_pose(b.frame[0]))
    p_plane = np.array([b.gripper[0, 0], b.gripper[0, 1], 0.0, 1.0])
    p_base = T @ p_plane
    want = frames.pose_to_matrix(setup.geometry.base_T_tray) @ np.array([0.01, 0.03, 0.3, 1.0])
    assert np.allclose(p_base, want)
    tcp = S.tcp_poses(setup, b)[0]
    assert np.allclose(tcp[:3], want[:3] + setup.geometry.gripper.tcp_depth * np.array([0, 0, 1]))


@settings(max_examples=20, deadline=None)
@given(phi=st.floats(0.0, math.pi / 2), k=st.integers(2, 180), lt=st.floats(1.0, 4.0))
def test_stage2_fast_equals_closed_form(phi, k, lt):
    job = load_job("config/jobs/default.yaml")
    setup = S.Setup(job, CellGeometry())
    k = k * 0.005
    Lt = lt * setup.L_f / 0.9          # ratio L_f / L~ <= 0.9: the table covers the stable range
    a = S.stage2(setup, phi, k, Lt, fast=True)
    b = S.stage2(setup, phi, k, Lt, fast=False)
    assert np.max(np.abs(a.shape - b.shape)) < 2e-5 * max(Lt, 1.0)
    # closed form through the tip: the reference oracle
    sh = E.shape(k, 0.25 * Lt, Lt, np.linspace(0, setup.L_f, 101), setup.x_tip, setup.h, phi)
    assert np.allclose(b.shape[0, :, 0], sh.x) and np.allclose(b.shape[0, :, 1], sh.y)
    assert abs(b.shape[0, 0, 2] - phi) < 1e-12
    assert abs(float(E.curvature(k, 0.25 * Lt, Lt, 0.0))) < 1e-9 / Lt   # inflection tip


def test_stage2_end_is_stage3_start(setup):
    k, Lt = 0.6, 0.9 * setup.L_f
    a = S.stage2(setup, setup.phi_end2, k, Lt)
    b = S.stage3(setup, 0.0, k, Lt)
    assert np.allclose(a.shape, b.shape, atol=1e-12)
    assert np.allclose(a.psi, b.psi)


def test_stage3_flat_segment_and_lift_off_inflection(setup):
    l, k, Lt = 0.05, 0.65, 0.2
    b = S.stage3(setup, l, k, Lt, fast=False)
    s = np.linspace(0, setup.L_f, 101)
    flat = s <= l
    sh = b.shape[0]
    assert np.allclose(sh[flat, 1], setup.h) and np.allclose(sh[flat, 2], setup.phi_flat)
    assert np.allclose(sh[flat, 0], setup.x_tip + setup.sign * s[flat])
    # continuous at the lift-off, tangent flat there, rising after it
    i = int(np.argmax(~flat))
    assert abs(sh[i, 1] - setup.h) < 0.01 and sh[i + 5, 1] > setup.h
    assert b.suspended[0] == pytest.approx(setup.L_f - l)
    # axis angle = flat direction +/- 2 asin k
    want = setup.phi_flat + setup.sign * 2 * math.asin(k)
    assert abs(math.remainder(b.psi[0] - want, 2 * math.pi)) < 1e-12


def test_left_is_mirror_of_right():
    jr = load_job("config/jobs/default.yaml")
    sr = S.Setup(jr, CellGeometry())
    import dataclasses
    jl = dataclasses.replace(jr, target=dataclasses.replace(jr.target, direction="left"))
    sl = S.Setup(jl, CellGeometry())
    a = S.stage2(sr, 0.5, 0.6, 0.3)
    b = S.stage2(sl, math.pi - 0.5, 0.6, 0.3)
    assert np.allclose(a.shape[..., 0] - sr.x_tip, -(b.shape[..., 0] - sl.x_tip), atol=1e-5)
    assert np.allclose(a.shape[..., 1], b.shape[..., 1], atol=1e-5)


def test_plan_node_json_round_trip(setup):
    b = S.stage3(setup, [0.02], [0.6], [0.2])
    n = S.nodes_from_batch(setup, b)[0]
    d = n.to_json()
    keys = ("stage", "k", "s0", "Ltilde", "l", "psi", "base", "gripper", "tcp", "q", "shape", "frame", "t")
    for key in keys:
        assert key in d
    assert len(d["shape"]) == 101 and len(d["tcp"]) == 6
    m = S.PlanNode.from_json(d)
    assert np.allclose(m.shape, n.shape) and m.stage == 3
