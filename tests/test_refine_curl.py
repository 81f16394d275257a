"""vision.refine with a curled strip's rest curvature, and the fit from an aimed touch's first
stage II node (issue 13 item 4, issue 15 item 2)."""
import math

import numpy as np
import pytest
from scipy import special

from vision import characterize as ch
from vision import refine

# campaign job 9 (bench/campaign.py --n 50 --seed 0 --no-models --fps 5 --engine rod, recovery.aim_touch on),
# the frame at t = 12.0 s: the centreline perception saw (mm, tip first, resampled to 61 points)
# and the planned node it was perceived against, the aimed touch's first stage II node: the gripper
# moved 8.8 mm off the straight column that its (k, s0, L~, base) describe. The rod's tip lay at
# x = -110.5 mm the whole time (no slip); the fit from that node ended at -104.5 mm and the slip
# watch took it for the tip at the touch, so every right estimate after it read as a -4.5 mm slip.
JOB9_TRUE_TIP_X = -0.1105
JOB9_OBS_MM = [(-110.436, 0.597), (-109.414, 3.790), (-108.392, 6.983), (-107.477, 10.200), (-106.343, 13.351),
               (-105.226, 16.511), (-104.245, 19.716), (-103.258, 22.920), (-102.354, 26.149), (-101.354, 29.349),
               (-100.505, 32.592), (-99.793, 35.867), (-99.006, 39.126), (-98.270, 42.396), (-97.696, 45.698),
               (-97.022, 48.982), (-96.356, 52.267), (-95.781, 55.569), (-95.304, 58.883), (-94.876, 62.204),
               (-94.367, 65.514), (-94.264, 68.864), (-94.202, 72.217), (-94.140, 75.569), (-94.077, 78.921),
               (-93.976, 82.272), (-93.484, 85.585), (-93.548, 88.914), (-93.812, 92.251), (-93.763, 95.604),
               (-93.699, 98.956), (-93.635, 102.308), (-93.574, 105.660), (-93.709, 109.007), (-94.194, 112.322),
               (-94.223, 115.674), (-94.482, 119.012), (-94.881, 122.336), (-95.003, 125.684), (-95.505, 128.998),
               (-95.828, 132.333), (-96.261, 135.655), (-96.507, 138.995), (-96.995, 142.311), (-97.497, 145.624),
               (-97.933, 148.948), (-98.381, 152.267), (-98.592, 155.610), (-99.067, 158.927), (-99.444, 162.255),
               (-99.883, 165.577), (-100.397, 168.890), (-100.698, 172.228), (-101.142, 175.547),
               (-101.253, 178.896), (-101.735, 182.212), (-101.776, 185.563), (-101.998, 188.902),
               (-102.288, 192.226), (-102.506, 195.571), (-102.717, 198.917)]
JOB9_NODE = dict(stage=2, base=(-0.109640156, 0.0, 1.570796327), k=0.005, s0=0.067210667, Ltilde=0.268842669, l=0.0,
                 gripper=(-0.100844158, 0.199859838, 1.581092945))
JOB9_L_F, JOB9_THICKNESS = 0.200362843, 0.01


def _job9(kappa0=0.0):
    import types
    node = types.SimpleNamespace(**JOB9_NODE, shape=None)
    ctx = ch.Context(L_f=JOB9_L_F, thickness=JOB9_THICKNESS, direction="right", kappa0=kappa0)
    return np.asarray(JOB9_OBS_MM) * 1e-3, node, ctx


def test_the_aimed_touchs_first_node_fits_the_tip_where_the_rod_has_it(monkeypatch):
    obs, node, ctx = _job9()
    r = ch.characterize(obs, node, ctx, None)
    assert r.start == "plan_to_gripper" or abs(r.shape[0, 0] - JOB9_TRUE_TIP_X) < 1e-3
    assert abs(r.shape[0, 0] - JOB9_TRUE_TIP_X) < 1e-3 and r.rms < 1e-3
    # as the campaign ran it: from the plan's vector alone, 12 evaluations, the tip 5-6 mm off
    monkeypatch.setattr(ch, "_turned_to_gripper", lambda *a: None)
    old = ch.characterize(obs, node, ctx, None, continue_nfev=0)
    assert old.shape[0, 0] - JOB9_TRUE_TIP_X > 0.004 and old.rms > 2e-3


def test_a_node_whose_elastica_meets_its_gripper_gets_no_turned_start():
    obs, node, ctx = _job9()
    x = ch.node_vector(node, ctx)
    end = refine.model_points(x[None], np.array([ctx.L_f]), ctx.L_f)[0, 0]
    assert ch._turned_to_gripper(x, end[:2] + 0.0005, ctx.L_f) is None
    turned = ch._turned_to_gripper(x, node.gripper, ctx.L_f)
    pts = refine.model_points(turned[None], np.array([0.0, ctx.L_f]), ctx.L_f)[0]
    assert np.allclose(pts[0, :2], x[[refine.IBX, refine.IBY]], atol=1e-12)     # turned about the tip
    # the chord's direction is the gripper's (its length is the column's, 0.2 mm shorter than the sheared one)
    d = np.asarray(node.gripper[:2]) - pts[0, :2]
    e = pts[1, :2] - pts[0, :2]
    assert abs(math.atan2(d[1], d[0]) - math.atan2(e[1], e[0])) < 1e-9


@pytest.mark.parametrize("seed", range(3))
def test_the_tip_phase_gives_the_model_tip_the_rest_curvature(seed):
    rng = np.random.default_rng(seed)
    L_f, n = 0.2, 200
    X = np.zeros((n, refine.NP))
    X[:, refine.IK] = rng.uniform(0.02, 0.9, n)
    X[:, refine.IQ] = rng.uniform(0.3, 1.2, n)
    X[:, refine.IP] = rng.uniform(-1.0, 2.0, n)
    X[:, refine.IBF] = rng.uniform(-np.pi, np.pi, n)
    kappa0 = float(rng.uniform(-3.0, 3.0))
    d = refine.tip_phase_offset(X, L_f, kappa0)
    assert np.all(np.abs(d) <= 0.5)
    at = X.copy()
    at[:, refine.IP] -= d
    # the curvature at s = 0 by finite differences of the model's own tangent angle (independent
    # of the closed-form cn() both helpers use)
    h = 1e-6
    phi = refine.model_points(at, np.array([0.0, h]), L_f)[..., 2]
    kappa = (phi[:, 1] - phi[:, 0]) / h
    Lt = L_f / at[:, refine.IQ]
    amp = 2.0 * at[:, refine.IK] * 4.0 * special.ellipk(at[:, refine.IK] ** 2) / Lt   # max |kappa| of the arc
    reach = np.abs(kappa0) < amp
    assert reach.any() and (~reach).any() or seed
    np.testing.assert_allclose(kappa[reach], kappa0, atol=2e-3 * max(1.0, abs(kappa0)))
    # out of reach: the tip takes the arc's largest curvature of the curl's sign
    np.testing.assert_allclose(kappa[~reach], np.sign(kappa0) * amp[~reach], rtol=2e-3, atol=1e-3)
    np.testing.assert_allclose(refine.tip_curvature(at, L_f), kappa, rtol=2e-3, atol=2e-3)
    # and no nearer phase does: the offset is to the nearest of the two solutions
    for dp in (0.01, -0.01):
        sh = X.copy()
        sh[:, refine.IP] += dp
        assert np.all(np.abs(refine.tip_phase_offset(sh, L_f, kappa0)) <= np.abs(d) + abs(dp) + 1e-9)


def test_a_straight_strip_keeps_the_inflection_prior_bit_for_bit():
    obs, node, ctx = _job9()
    rng = np.random.default_rng(4)
    X = np.repeat(ch.node_vector(node, ctx)[None], 16, axis=0)
    X[:, refine.IK] = rng.uniform(0.0, 0.9, 16)
    X[:, refine.IP] = rng.uniform(-1.0, 2.0, 16)
    pb = refine.Problem(obs=obs[:24], s=np.linspace(0.0, ctx.L_f, 24), L_f=ctx.L_f, base_prior=np.array(node.base))
    r0 = refine._residuals_batch(pb, X)
    old = (X[:, refine.IP] - 0.25 + 0.25) % 0.5 - 0.25
    assert np.array_equal(r0[:, -1], old / pb.sigma_p)
    # a vanishing curl's target phase tends to the inflections
    pb1 = refine.Problem(obs=obs[:24], s=np.linspace(0.0, ctx.L_f, 24), L_f=ctx.L_f,
                         base_prior=np.array(node.base), kappa0=1e-9)
    np.testing.assert_allclose(refine._residuals_batch(pb1, X)[:, -1], r0[:, -1], atol=1e-5)
    # the lift-off point (stage III, free l) keeps kappa = 0 whatever the curl
    pb3 = refine.Problem(obs=obs[:24], s=np.linspace(0.0, ctx.L_f, 24), L_f=ctx.L_f,
                         base_prior=np.array(node.base), kappa0=1.5, free_l=True)
    pb3_0 = refine.Problem(obs=obs[:24], s=np.linspace(0.0, ctx.L_f, 24), L_f=ctx.L_f,
                           base_prior=np.array(node.base), free_l=True)
    assert np.array_equal(refine._residuals_batch(pb3, X), refine._residuals_batch(pb3_0, X))
