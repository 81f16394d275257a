"""Characterization and refinement: the fit recovers the elastica, the stage is read off the image."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning import stages
from planning.frames import CellGeometry
from planning.job import load_job
from vision import characterize as ch
from vision import errors as er
from vision import refine
from vision.shape_dataset import LabelNode

JOB = load_job("config/jobs/default.yaml")
L_F = JOB.dlo.free_length
SETUP = stages.Setup(JOB, CellGeometry())
CTX = ch.Context(L_f=L_F, surface_h=0.0, direction="right", thickness=JOB.dlo.thickness)


def node_of(batch, i=0, Lt_link=None):
    n = stages.nodes_from_batch(SETUP, batch, Lt_link)[i]
    return LabelNode(n.stage, n.k, n.s0, n.Ltilde, n.l, n.base, n.gripper, n.shape)


def observe(shape, noise=0.0003, seed=0):
    xy = np.asarray(shape)[:, :2]
    return xy + np.random.default_rng(seed).normal(0, noise, xy.shape)


@settings(max_examples=20, deadline=None)
@given(k=st.floats(0.05, 0.85), q=st.floats(0.2, 0.9), l=st.floats(0.0, 0.12))
def test_model_points_match_the_planner_stage_builders(k, q, l):
    """An independent oracle: planning.stages builds the same curves from (l, k, L~)."""
    Lt = (L_F - l) / q
    b = stages.stage3(SETUP, l, k, Lt, fast=False)
    x = np.array([k, 0.25, q, SETUP.x_tip + l, 0.0, 0.0, l])
    pts = refine.model_points(x[None], np.linspace(0, L_F, 101), L_F)[0]
    assert np.max(np.abs(pts[:, :2] - b.shape[0, :, :2])) < 1e-9
    assert np.max(np.abs(er.wrap(pts[:, 2] - b.shape[0, :, 2]))) < 1e-9


@pytest.mark.parametrize("phi0,k,Lt", [(1.2, 0.3, 0.3), (0.6, 0.6, 0.24), (0.2, 0.8, 0.22), (1.5, 0.05, 0.6)])
def test_refinement_recovers_a_stage2_shape_from_a_wrong_plan(phi0, k, Lt):
    true = stages.stage2(SETUP, phi0, k, Lt, fast=False)
    plan = node_of(stages.stage2(SETUP, phi0 + 0.15, max(0.02, k - 0.1), Lt * 1.15, fast=False))
    # the plan's gripper is elsewhere too: no gripper anchor
    res = ch.characterize(observe(true.shape[0]), plan, CTX, regressor=None, gripper_known=False)
    assert res.stage == 2
    assert er.shape_error(res.shape, true.shape[0]) < 5e-4
    assert er.tangent_error(res.shape, true.shape[0]) < 0.02
    p = res.params(L_F)
    if k >= 0.2:     # a nearly straight arc fixes its shape, not its (k, L~): the inverse is multi-valued
        assert abs(p["k"] - k) < 0.04


def test_stage3_flat_length_and_lift_off_are_estimated():
    true = stages.stage3(SETUP, 0.06, 0.7, 0.2, fast=False)
    plan = node_of(stages.stage3(SETUP, 0.04, 0.65, 0.21, fast=False))
    res = ch.characterize(observe(true.shape[0]), plan, CTX, regressor=None, gripper_known=False)
    assert res.stage == 3
    p = res.params(L_F)
    assert p["l"] == pytest.approx(0.06, abs=0.006)
    assert er.shape_error(res.shape, true.shape[0]) < 6e-4
    assert p["base"][0] == pytest.approx(SETUP.x_tip, abs=0.003)


def test_observed_stage_reads_the_image_not_the_plan():
    s2 = stages.stage2(SETUP, 1.0, 0.5, 0.25, fast=False).shape[0]
    lifted = s2.copy()
    lifted[:, 1] += 0.02                       # the tip is 2 cm above the tray
    assert ch.observed_stage(lifted[:, :2], 2, CTX)[0] == 1
    s3 = stages.stage3(SETUP, 0.08, 0.7, 0.2, fast=False).shape[0]
    st_, l = ch.observed_stage(s3[:, :2], 2, CTX)
    # the height test over-reads a smooth lift-off (y ~ s^3 there); the fit refines it
    assert st_ == 3 and 0.075 <= l <= 0.11
    assert ch.observed_stage(s2[:, :2], 2, CTX)[0] == 2


def test_stage1_hanging_strip():
    grip = SETUP.touch_gripper_tray() + np.array([0.0, 0.0, 0.03, 0.0])
    b = stages.stage1(SETUP, grip[None])
    plan = node_of(b, 0, Lt_link=4 * L_F)
    res = ch.characterize(observe(b.shape[0]), plan, CTX, regressor=None)
    assert res.stage == 1
    assert er.shape_error(res.shape, b.shape[0]) < 5e-4
    assert res.params(L_F)["k"] < 0.1


def test_slipped_tip_moves_the_base_not_the_parameters():
    true = stages.stage2(SETUP, 0.9, 0.5, 0.26, fast=False).shape[0].copy()
    true[:, 0] += 0.008                          # the tip slid 8 mm along the tray
    plan = node_of(stages.stage2(SETUP, 0.9, 0.5, 0.26, fast=False))
    res = ch.characterize(observe(true), plan, CTX, regressor=None, gripper_known=False)
    p = res.params(L_F)
    assert p["base"][0] == pytest.approx(SETUP.x_tip + 0.008, abs=0.0015)
    assert abs(p["k"] - 0.5) < 0.03
    assert er.shape_error(res.shape, true) < 5e-4


def test_elastica_base_of_a_stage3_node_is_the_lift_off_point():
    n = node_of(stages.stage3(SETUP, 0.05, 0.7, 0.2, fast=False))
    b = ch.elastica_base(n, CTX)
    assert b[0] == pytest.approx(SETUP.x_tip + 0.05) and b[1] == 0.0 and b[2] == 0.0
    assert math.isclose(ch.node_vector(n, CTX)[refine.IL], 0.05)


def test_gripper_anchor_restores_an_end_the_fingers_hide():
    true = stages.stage3(SETUP, 0.15, 0.6, 0.04, fast=False).shape[0]
    plan = node_of(stages.stage3(SETUP, 0.15, 0.6, 0.04, fast=False))
    seen = true[:85]                                   # the last 15 % hidden behind the fingers
    with_anchor = ch.characterize(observe(seen, noise=1e-4), plan, CTX, regressor=None)
    assert er.shape_error(with_anchor.shape, true) < 1e-3
    assert np.hypot(*(with_anchor.shape[-1, :2] - true[-1, :2])) < 2e-3


@pytest.mark.parametrize("cut", ["tip", "gripper"])
def test_a_short_centreline_is_matched_at_the_end_it_really_has(cut):
    # a segmenter may drop the tip's last centimetres or the end at the fingers; which one is
    # missing is told by the gripper anchor, and the span seen is reported
    plan = node_of(stages.stage2(SETUP, 0.6, 0.7, 0.23, fast=False))
    true = np.asarray(plan.shape)
    seen = true[12:] if cut == "tip" else true[:-12]          # 12 % of L_f missing
    res = ch.characterize(observe(seen, noise=1e-4), plan, CTX, regressor=None)
    assert er.shape_error(res.shape, true) < 1.5e-3
    assert res.seen[1] - res.seen[0] == pytest.approx(0.88 * L_F, rel=0.03)
    assert (res.seen[0] > 0.05 * L_F) == (cut == "tip")


def test_best_fit_does_not_polish_a_candidate_that_starts_far_worse_than_a_polished_fit(monkeypatch):
    """The skip rule: the near candidate is polished; one starting 3x farther from the points than
    that fit ended is not (skip_factor=inf polishes it, and the answer is the same)."""
    x_true = np.array([0.6, 0.25, 0.7, SETUP.x_tip, 0.0, 0.9, 0.0])
    s = np.linspace(0.0, L_F, 24)
    obs = refine.model_points(x_true[None], s, L_F)[0, :, :2] + np.random.default_rng(0).normal(0, 3e-4, (24, 2))
    pb = refine.Problem(obs=obs, s=s, L_f=L_F, base_prior=x_true[[3, 4, 5]])
    near = x_true + np.array([0.03, 0.01, 0.02, 0.001, 0.0, 0.02, 0.0])
    far = x_true + np.array([-0.4, 0.3, 0.3, 0.02, 0.0, -0.6, 0.0])
    polished = []
    real_fit = refine.fit

    def counting(pb_, x0, start="", max_nfev=40):
        polished.append(start)
        return real_fit(pb_, x0, start, max_nfev)

    monkeypatch.setattr(refine, "fit", counting)
    got = refine.best_fit(pb, {"near": near, "far": far}, max_nfev=12)
    assert polished == ["near"] and got.rms < 6e-4
    polished.clear()
    every = refine.best_fit(pb, {"near": near, "far": far}, max_nfev=12, skip_factor=math.inf)
    assert polished == ["near", "far"] and every.rms == pytest.approx(got.rms, abs=1e-6)
