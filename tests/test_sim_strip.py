"""The simulated strip against independent oracles: the closed-form elastica (planning.elastica),
the small-deflection cantilever, Coulomb stick/slip, folding, stage III stability, release."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.model_error import ModelError, ModelErrorBounds
from drivers.sim.strip import SimStrip
from planning import elastica as el
from planning.job import Surface, load_dlo_profile
from planning.validate import ConfigError

STEAK = load_dlo_profile("stiff_mockup")   # the steak-shaped stiff mock-up (the food profile is meat-soft)
# c_PC(k) reference values (DESIGN.md §4), independent of the planner's implementation
C_PC = {0.5: 0.9524, 0.7: 0.9416}


def _surface(mu):
    return Surface(0.0, mu_dlo_tray=mu, mu_tray_table=mu)


def _stage2_gripper(Lf, phi0, k, Lt, direction):
    s0 = el.inflection_phase(Lt, direction)
    sh = el.shape(k, s0, Lt, np.array([0.0, Lf]), 0.0, 0.0, phi0)
    return np.array([sh.x[-1], sh.y[-1], sh.phi[-1]])


def _roll_tip(sim, k=0.5, ratio=0.7, phi_end=0.3, direction="right", steps=50):
    """Drive the gripper along closed-form stage II shapes (tip pinned at the origin) from the
    straight hanging strip: L_f/L~ grows from ~0 while phi(0) turns from pi/2 to phi_end."""
    Lf = sim.Lf
    path = []
    for t in np.linspace(0.0, 1.0, steps):
        phi0 = math.pi / 2 * (1 - t) + phi_end * t
        Lt = Lf / (0.002 + (ratio - 0.002) * t)
        path.append((phi0, k, Lt))
        sim.update(_stage2_gripper(Lf, phi0, k, Lt, direction), t)
    return path[-1]


def _hanging(mu=3.0, err=None, n=40, dlo=STEAK):
    sim = SimStrip(dlo, _surface(mu), ModelError.none() if err is None else err, n)
    sim.reset([0.0, sim.Lf, math.pi / 2])        # tip just touching the tray at x = 0
    return sim


def test_hanging_strip_is_straight_and_inextensible():
    sim = SimStrip(STEAK, _surface(0.5), ModelError(), 40)
    sim.reset([0.01, 0.30, math.pi / 2])
    p = sim.shape()
    np.testing.assert_allclose(p[:, 0], 0.01, atol=1e-12)
    np.testing.assert_allclose(p[:, 1], 0.30 - sim.Lf + sim.s, atol=1e-12)
    np.testing.assert_allclose(p[:, 2], math.pi / 2, atol=1e-12)
    # transport it around: still straight, segment lengths exact
    for t in np.linspace(0, 1, 10):
        sim.update([0.01 + 0.05 * t, 0.30 - 0.02 * t, math.pi / 2], t)
    seg = np.linalg.norm(np.diff(sim.full_shape()[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(seg, sim.ds, rtol=1e-12)
    assert np.ptp(sim.shape()[:, 0]) < 1e-9
    assert not sim.events


@pytest.mark.parametrize("direction, k, phi_end", [("right", 0.5, 0.3), ("left", 0.5, math.pi - 0.3),
                                                   ("right", 0.7, 0.5)])
def test_pinned_clamped_rod_matches_the_closed_form_elastica(direction, k, phi_end):
    sim = _hanging(mu=5.0)
    phi0, k, Lt = _roll_tip(sim, k=k, ratio=0.7, phi_end=phi_end, direction=direction)
    sh = el.shape(k, el.inflection_phase(Lt, direction), Lt, sim.s, 0.0, 0.0, phi0)
    err = np.max(np.hypot(sim.shape()[:, 0] - sh.x, sim.shape()[:, 1] - sh.y))
    assert err < 1e-3 * sim.Lf, f"max deviation {err / sim.Lf:.2e} L"
    assert abs(sim.shape()[0, 2] - phi0) < 0.02          # tip tangent
    assert sim.slip_total < 1e-4
    assert [e.kind for e in sim.events] == ["touchdown"]


def test_discretisation_error_converges_at_second_order():
    errs = []
    for n in (20, 40):
        sim = _hanging(mu=5.0, n=n)
        phi0, k, Lt = _roll_tip(sim, steps=40)
        sh = el.shape(k, Lt / 4, Lt, sim.s, 0.0, 0.0, phi0)
        errs.append(np.max(np.hypot(sim.shape()[:, 0] - sh.x, sim.shape()[:, 1] - sh.y)))
    assert errs[1] < errs[0] / 3.0


@pytest.mark.parametrize("scale", [0.05, 0.2])
def test_cantilever_sag_matches_small_deflection_beam(scale):
    sim = SimStrip(STEAK, _surface(0.5), ModelError(gravity_scale=scale), 40)
    sim.reset([0.0, 0.1, 0.0])                   # horizontal: tangent +x, the tip at -L_f
    sag = 0.1 - sim.tip_position()[1]
    beam = sim.q * sim.Lf ** 4 / (8.0 * sim.EI)
    assert sag == pytest.approx(beam, rel=5e-3)
    # the stiffness error scales the sag
    stiff = SimStrip(STEAK, _surface(0.5), ModelError(gravity_scale=scale, stiffness_scale=2.0), 40)
    stiff.reset([0.0, 0.1, 0.0])
    assert (0.1 - stiff.tip_position()[1]) == pytest.approx(sag / 2.0, rel=1e-2)


def test_large_friction_sticks_small_friction_slips():
    # k = 0.5 puts the tip force 60 deg off the normal: mu >= tan 60 = 1.73 holds it
    held = _hanging(mu=3.0)
    _roll_tip(held, steps=30)
    assert held.slip_total < 1e-4
    assert not [e for e in held.events if e.kind == "slip"]
    slid = _hanging(mu=0.1)
    _roll_tip(slid, steps=30)
    assert slid.slip_total > 2e-3
    slips = [e for e in slid.events if e.kind == "slip"]
    assert slips and slips[-1].value == pytest.approx(slid.slip_total, rel=0.5)
    assert abs(slid.tip_position()[0]) > 1e-3            # the tip really moved


def test_friction_cone_boundary_is_where_slip_starts():
    # phi(0) = pi/2 with k = 0.5 keeps the tip force 60 deg off the normal while it grows:
    # mu = 1.9 > tan 60 = 1.73 holds the tip, mu = 1.5 does not
    def run(mu):
        sim = SimStrip(STEAK, _surface(mu), ModelError.none(), 40)

        def state(ratio):
            Lt = sim.Lf / ratio
            sh = el.shape(0.5, Lt / 4, Lt, sim.s, 0.0, 0.0, math.pi / 2)
            return np.column_stack([sh.x, sh.y]), np.array([sh.x[-1], sh.y[-1], sh.phi[-1]])

        sim.reset(state(0.3)[1], state(0.3)[0])
        for r in np.linspace(0.3, 0.7, 15):
            sim.update(state(r)[1])
        return sim

    ok, bad = run(1.9), run(1.5)
    assert ok.slip_total < 1e-5 and abs(ok.tip_position()[0]) < 1e-4
    assert bad.slip_total > 1e-3 and abs(bad.tip_position()[0]) > 1e-3
    assert any(e.kind == "slip" for e in bad.events)


def test_pushing_down_too_far_folds_the_strip():
    sim = SimStrip(STEAK, _surface(0.6), ModelError(), 40)
    sim.reset([0.0, sim.Lf, math.pi / 2])
    folded_at = None
    for t in np.linspace(0.0, 1.0, 60):
        sim.update([0.0, sim.Lf * (1.0 - 0.95 * t), math.pi / 2], t)
        if folded_at is None and sim.folded():
            folded_at = t
    assert folded_at is not None and folded_at > 0.5      # not while the push is still mild
    assert any(e.kind == "fold" for e in sim.events)
    assert not sim.is_flat()


def test_gentle_buckling_is_not_a_fold():
    sim = SimStrip(STEAK, _surface(0.6), ModelError(), 40)
    sim.reset([0.0, sim.Lf, math.pi / 2])
    for t in np.linspace(0.0, 1.0, 20):
        sim.update([0.0, sim.Lf * (1.0 - 0.3 * t), math.pi / 2], t)
    assert not sim.folded()
    assert sim.contact_mask[0]


def _stage3(sim, k, l, Lt):
    """Closed-form stage III: flat [0, l] on the tray from the tip, then the arc from the lift-off
    inflection (phi = 0, rolling right). Returns the free-part polyline and the gripper pose."""
    s = sim.s
    sh = el.shape(k, Lt / 4, Lt, np.maximum(s - l, 0.0), l, 0.0, 0.0)
    x = np.where(s <= l, s, sh.x)
    y = np.where(s <= l, 0.0, sh.y)
    return np.column_stack([x, y]), np.array([sh.x[-1], sh.y[-1], sh.phi[-1]])


def _lost(k, ratio, l_frac=0.3, n=60):
    """How far (in L_f) energy minimisation takes a closed-form shape: the unperturbed discrete
    equilibrium vs the closed form, and a perturbed arc vs that equilibrium. No gravity; the
    laid part (stage III) or the tip (l_frac = 0, stage II with phi(0) = pi/2) stuck."""
    sim = SimStrip(STEAK, _surface(50.0), ModelError.none(), n)
    l = l_frac * sim.Lf
    Lt = (sim.Lf - l) / (ratio * C_PC[k])
    if l_frac > 0:
        xy, g = _stage3(sim, k, l, Lt)
    else:
        sh = el.shape(k, Lt / 4, Lt, sim.s, 0.0, 0.0, math.pi / 2)
        xy, g = np.column_stack([sh.x, sh.y]), np.array([sh.x[-1], sh.y[-1], sh.phi[-1]])
    sim.reset(g, xy)
    sim.update(g + [0.0, 0.0, 1e-9])
    ref = sim.shape()[:, :2].copy()
    arc = np.flatnonzero(sim.s[:-1] >= l)
    sim.theta[arc] += 2e-3 * np.random.default_rng(0).standard_normal(arc.size)
    sim.update(g)
    return max(np.max(np.abs(ref - xy)), np.max(np.abs(sim.shape()[:, :2] - ref))) / sim.Lf


@pytest.mark.parametrize("k", [0.5, 0.7])
def test_stage3_liftoff_stability_near_the_pinned_clamped_limit(k):
    # DESIGN §4's claim, checked with the tray as a unilateral constraint and the laid part stuck:
    # kept below c_PC(k) L~, lost a little above it (bench/sim_strip.py: at ~1.05 c_PC, about one
    # full period L~, i.e. the pinned-clamped test is slightly conservative for stage III)
    assert _lost(k, 0.85) < 1e-3
    assert _lost(k, 1.2) > 1e-2
    if k == 0.5:
        assert _lost(k, 0.85, l_frac=0.0) < 1e-3
        assert _lost(k, 1.2, l_frac=0.0) > 1e-2


def test_release_lays_the_strip_flat_where_it_was_rolled():
    sim = SimStrip(STEAK, Surface(0.0, mu_dlo_tray=0.6, mu_tray_table=0.5), ModelError(), 40)
    l = 0.8 * sim.Lf
    xy, g = _stage3(sim, 0.6, l, (sim.Lf - l) / 0.3)
    sim.reset(g, xy)
    tip0 = sim.tip_position()
    full = sim.release(t=3.0)
    assert not sim.held and full.shape == (sim.M + 1, 3)
    assert sim.is_flat(1e-3)
    assert abs(sim.tip_position()[0] - tip0[0]) < 2e-3
    assert sim.final_placement_error(tip0[0]) < 2e-3
    # the whole strip lies along +x on the tray, about its own length
    assert full[-1, 0] - full[0, 0] == pytest.approx(sim.L, rel=0.02)
    assert any(e.kind == "release" and e.t == 3.0 for e in sim.events)
    sim.update([0.5, 0.5, 0.0])                            # no longer held: nothing moves
    assert np.allclose(sim.tip_position(), full[0, :2])


@pytest.mark.parametrize("err", [ModelError(gravity_scale=1.0),
                                 ModelError(gravity_scale=1.0, rest_curvature=-0.3, rest_curvature_gradient=0.2,
                                            initial_bow=0.002)])
def test_analytic_gradient_and_hessian_match_finite_differences(err):
    sim = SimStrip(STEAK, _surface(0.5), err, 12)
    sim.reset([0.0, sim.Lf * 0.9, 1.3])
    sim.update([0.01, sim.Lf * 0.85, 1.2])
    for held in (True, False):
        sim.held = held
        z, _, fun = sim._pack()
        z = z + 1e-2 * np.random.default_rng(1).standard_normal(len(z))
        _, g, H = fun(z, None)
        e = 1e-6
        I = np.eye(len(z))
        gfd = np.array([(fun(z + e * I[i], None, 0) - fun(z - e * I[i], None, 0)) / (2 * e)
                        for i in range(len(z))])
        Hfd = np.column_stack([(fun(z + e * I[i], None)[1] - fun(z - e * I[i], None)[1]) / (2 * e)
                               for i in range(len(z))])
        assert np.max(np.abs(g - gfd)) < 1e-5 * max(1.0, np.max(np.abs(g)))
        assert np.max(np.abs(H - Hfd)) < 1e-4 * np.max(np.abs(H))


def test_friction_and_contact_terms_have_consistent_derivatives():
    sim = SimStrip(STEAK, _surface(0.5), ModelError(), 12)
    sim.reset([0.0, sim.Lf, math.pi / 2])
    x0 = sim.nodes()[:, 0]
    sim.anchor[:3] = x0[:3] + np.array([2e-4, -1e-6, 0.0])    # one sliding, one inside, one fresh
    sim._fn[:3] = [5.0, 50.0, np.inf]
    z, _, fun = sim._pack()
    z = z + 2e-3 * np.random.default_rng(2).standard_normal(len(z))
    _, g, H = fun(z, None)
    e = 1e-7
    I = np.eye(len(z))
    gfd = np.array([(fun(z + e * I[i], None, 0) - fun(z - e * I[i], None, 0)) / (2 * e) for i in range(len(z))])
    Hfd = np.column_stack([(fun(z + e * I[i], None)[1] - fun(z - e * I[i], None)[1]) / (2 * e)
                           for i in range(len(z))])
    assert np.max(np.abs(g - gfd)) < 1e-4 * max(1.0, np.max(np.abs(g)))
    assert np.max(np.abs(H - Hfd)) < 1e-3 * np.max(np.abs(H))


def test_model_error_changes_the_true_strip():
    err = ModelError(stiffness_scale=1.5, length_scale=1.05, grasp_offset=0.004, friction_scale=0.5)
    sim = SimStrip(STEAK, Surface(0.0, mu_dlo_tray=0.6, mu_tray_table=0.8), err, 40)
    assert sim.EI == pytest.approx(STEAK.EI * 1.5)
    assert sim.L == pytest.approx(STEAK.length * 1.05)
    assert sim.Lf == pytest.approx(STEAK.length * 1.05 - STEAK.grasp_length - 0.004)
    assert sim.mu == pytest.approx(0.3)
    assert ModelError.none().gravity == 0.0 and ModelError().gravity == pytest.approx(9.81)


def test_model_error_bounds_sample_deterministically_and_validate():
    doc = {"seed": 4, "stiffness_scale": [0.8, 1.25], "length_scale": 1.02, "gravity_scale": [0.0, 1.0],
           "grasp_offset": [-0.003, 0.003], "friction_scale": [0.7, 1.3]}
    a, b = ModelError.from_config(doc), ModelError.from_config(doc)
    assert a == b and 0.8 <= a.stiffness_scale <= 1.25 and a.length_scale == 1.02
    c = ModelError.from_config({**doc, "seed": 5})
    assert c != a
    draws = [ModelErrorBounds.from_config(doc).sample(np.random.default_rng(i)) for i in range(50)]
    assert all(-0.003 <= d.grasp_offset <= 0.003 for d in draws)
    assert ModelError.from_config(None) == ModelError()
    for bad, field in [({"stiffness_scale": [1.3, 1.2]}, "stiffness_scale"),
                       ({"stifness_scale": 1.0}, "stifness_scale"),
                       ({"gravity_scale": -1.0}, "gravity_scale"),
                       ({"friction_scale": "high"}, "friction_scale"),
                       ({"seed": -1}, "seed")]:
        with pytest.raises(ConfigError, match=f"model_error.{field}"):
            ModelError.from_config(bad, "mock.yaml")
    with pytest.raises(ConfigError, match="grasp_offset"):
        SimStrip(STEAK, _surface(0.5), ModelError(grasp_offset=-0.03))


def test_bad_gripper_pose_is_refused():
    sim = _hanging()
    with pytest.raises(ValueError):
        sim.update([0.0, float("nan"), 1.0])


# -- natural (rest) curvature: the unloaded and the heavy curved strip against independent forms --
def _integrated_rest_shape(me, sim, g, n=4001):
    """Tip-to-clamp shape of the free part with no load: phi(s) = phi_g - int_s^Lf kappa0, the
    positions integrated from the clamp (trapezoid on a fine grid, kappa0 from ModelError itself)."""
    s = np.linspace(0.0, sim.Lf, n)
    k0 = me.rest_kappa(s, sim.L)
    turn = np.concatenate([[0.0], np.cumsum(0.5 * (k0[1:] + k0[:-1]) * np.diff(s))])
    phi = g[2] - (turn[-1] - turn)
    c, sn = np.cos(phi), np.sin(phi)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * np.diff(s))])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (sn[1:] + sn[:-1]) * np.diff(s))])
    return s, g[0] - (x[-1] - x), g[1] - (y[-1] - y), phi


@pytest.mark.parametrize("curl", [0.3, -0.3, 0.1])
def test_unloaded_curved_strip_is_a_circular_arc(curl):
    me = ModelError(gravity_scale=0.0, rest_curvature=curl)
    sim = SimStrip(STEAK, _surface(0.5), me, 40)
    g = np.array([0.02, 0.3, math.pi / 2])
    sim.reset(g)
    R = sim.L / curl                                   # signed radius, centre on the tangent's left
    centre = g[:2] + R * np.array([-1.0, 0.0])         # left normal of the upward tangent
    p = sim.shape()
    np.testing.assert_allclose(np.hypot(*(p[:, :2] - centre).T), abs(R), atol=1e-6 * sim.Lf)
    # the tip where the arc of length L_f from the clamp ends, its tangent turned by curl L_f / L
    a = sim.Lf / R
    tip = centre + R * np.array([math.cos(-a), math.sin(-a)])
    np.testing.assert_allclose(p[0, :2], tip, atol=1e-5 * sim.Lf)
    assert p[0, 2] == pytest.approx(math.pi / 2 - curl * sim.Lf / sim.L, abs=0.02 * abs(curl) + 1e-3)
    # positive curls counter-clockwise: the hanging tip swings to -x
    assert np.sign(p[0, 0] - g[0]) == -np.sign(curl)
    assert sim.bending_energy() < 1e-12 * sim.EI / sim.Lf


@pytest.mark.parametrize("curl, grad, phi_g", [(0.2, 0.25, math.pi / 2), (-0.3, 0.3, 1.2), (0.0, -0.3, 2.0)])
def test_unloaded_varying_curvature_is_its_integral(curl, grad, phi_g):
    me = ModelError(gravity_scale=0.0, rest_curvature=curl, rest_curvature_gradient=grad)
    sim = SimStrip(STEAK, _surface(0.5), me, 40)
    g = np.array([0.0, 0.3, phi_g])
    sim.reset(g)
    s, x, y, _ = _integrated_rest_shape(me, sim, g)
    p = sim.shape()
    err = np.max(np.hypot(p[:, 0] - np.interp(sim.s, s, x), p[:, 1] - np.interp(sim.s, s, y)))
    assert err < 2e-4 * sim.Lf, f"{err / sim.Lf:.2e} L_f"


def _heavy_cantilever(sim, me, phi_g):
    """The heavy curved cantilever by scipy's solve_bvp: phi' = kappa0 + m/EI, m' = -q s cos(phi)
    (Kirchhoff with the weight of [0, s] hanging below s), m(0) = 0 at the free tip, phi(L_f) = phi_g."""
    from scipy.integrate import solve_bvp
    EI, q, L, Lf = sim.EI, sim.q, sim.L, sim.Lf

    def f(s, y):
        return np.vstack([me.rest_kappa(s, L) + y[1] / EI, -q * s * np.cos(y[0])])

    s = np.linspace(0.0, Lf, 200)
    y0 = np.vstack([np.full_like(s, phi_g), np.zeros_like(s)])
    sol = solve_bvp(f, lambda a, b: np.array([a[1], b[0] - phi_g]), s, y0, tol=1e-10, max_nodes=100000)
    assert sol.success, sol.message
    sf = np.linspace(0.0, Lf, 8001)
    phi = sol.sol(sf)[0]
    c, sn = np.cos(phi), np.sin(phi)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * np.diff(sf))])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (sn[1:] + sn[:-1]) * np.diff(sf))])
    return sf, x - x[-1], y - y[-1]


@pytest.mark.parametrize("curl, grad, phi_g, soft", [(0.3, 0.0, math.pi / 2, 20.0), (-0.3, 0.2, 1.0, 5.0),
                                                     (0.1, 0.0, 0.3, 1.0)])
def test_heavy_curved_cantilever_matches_an_independent_bvp(curl, grad, phi_g, soft):
    from dataclasses import replace
    dlo = replace(STEAK, EI=STEAK.EI / soft)       # softer: gravity bends it well beyond the curl
    me = ModelError(gravity_scale=1.0, rest_curvature=curl, rest_curvature_gradient=grad)
    sim = SimStrip(dlo, _surface(0.5), me, 40)
    g = np.array([0.0, 0.4, phi_g])
    sim.reset(g)
    s, x, y = _heavy_cantilever(sim, me, phi_g)
    p = sim.shape()
    dev = np.max(np.hypot(p[:, 0] - g[0] - np.interp(sim.s, s, x), p[:, 1] - g[1] - np.interp(sim.s, s, y)))
    assert dev < 2e-4 * sim.Lf, f"{dev / sim.Lf:.2e} L_f"
    # gravity matters here: the unloaded strip is far from it
    _, x0, y0, _ = _integrated_rest_shape(me, sim, g)
    assert np.hypot(x0[0] - g[0] - x[0], y0[0] - g[1] - y[0]) > 10 * dev


def test_initial_bow_is_a_half_sine_imperfection_that_stays_while_held():
    b = 0.002
    sim = SimStrip(STEAK, _surface(0.5), ModelError(gravity_scale=0.0, initial_bow=b), 40)
    g = np.array([0.0, 0.3, math.pi / 2])
    sim.reset(g)
    p = sim.shape()
    # offset along the upward tangent's left normal (-x): w(s) = b sin^2(pi s / L_f), tip and clamp on the axis
    np.testing.assert_allclose(g[0] - p[:, 0], b * np.sin(math.pi * sim.s / sim.Lf) ** 2, atol=5e-3 * b)
    sim.update(g + np.array([0.01, 0.0, 0.0]))
    assert g[0] + 0.01 - sim.shape()[20, 0] == pytest.approx(b, rel=0.01)


def test_release_reports_a_strip_that_sweeps_into_the_open_fingers():
    """The rod has no finger pads: release(fingers=...) watches the strip lay itself down through
    where the open pads are. A vertical gripper 12 mm above the tray lets go of a strip lying forward:
    its held end falls forward into a pad opened 4 mm past the strip, clear of one opened fully."""
    import copy

    from _cell_util import JOBS

    from planning.frames import CellGeometry
    from planning.job import load_job
    job = load_job(JOBS / "yellow_cheese.yaml")
    dlo = job.dlo
    sim = SimStrip(dlo, job.surface, ModelError(), 20)
    Lf = sim.Lf
    sim.reset(np.array([0.0, Lf + 0.002, math.pi / 2]))
    for f in np.linspace(0.0, 1.0, 41)[1:]:
        sim.update(np.array([f * 0.8 * Lf, Lf + 0.002 - f * (Lf - 0.012), math.pi / 2]))
    assert 0.5 < float(np.mean(sim.contact_mask)) < 1.0
    geom = CellGeometry().gripper
    narrow, wide = copy.deepcopy(sim), sim
    narrow.release(fingers=(geom, dlo.thickness + 0.004))
    assert narrow.finger_contact > 0.005 and "finger_contact" in [e.kind for e in narrow.events]
    wide.release(fingers=(geom, 0.085))
    assert wide.finger_contact == 0.0 and "finger_contact" not in [e.kind for e in wide.events]
    assert wide.laid_before_release == pytest.approx(narrow.laid_before_release) and wide.laid_before_release < 1.0
    assert np.all(wide.contact_mask)          # it lies down whole
