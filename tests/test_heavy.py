"""The heavy elastica (planning.heavy) against independent oracles: the closed form as its
gravity-free limit, the small-deflection cantilever, the discrete rod (drivers/sim/strip.py:
an energy minimiser that shares no code with it) at load ratios up to ~40, the circular arc of
a naturally curved strip, and the conjugate-point stability rule."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.sim.model_error import ModelError
from drivers.sim.strip import SimStrip
from planning import elastica as el
from planning import heavy as hv
from planning.job import Surface, load_dlo_profile
from planning.stability import c_pc

STEAK = load_dlo_profile("stiff_mockup")   # the steak-shaped stiff mock-up (the food profile is meat-soft)
LF = 0.18
EI = 0.02


def _gripper(k, s0, Lt, phi0, Lf=LF):
    g = el.shape(k, s0, Lt, Lf, 0.0, 0.0, phi0)
    return float(g.x), float(g.y), float(g.phi)


@settings(max_examples=25, deadline=None)
@given(k=st.floats(0.02, 0.85), ratio=st.floats(0.2, 0.9), phi0=st.floats(0.2, math.pi / 2),
       right=st.booleans())
def test_weightless_arc_is_the_closed_form(k, ratio, phi0, right):
    Lt = LF / ratio
    s0 = el.inflection_phase(Lt, "right" if right else "left")
    p0 = phi0 if right else math.pi - phi0
    arc = hv.stage2_arc(0.0, 0.0, p0, k, s0, Lt, EI=EI, w=0.0, L_f=LF)
    sh = el.shape(k, s0, Lt, arc.s, 0.0, 0.0, p0)
    assert np.max(np.hypot(arc.x - sh.x, arc.y - sh.y)) < 1e-6 * LF
    assert np.max(np.abs(arc.phi - sh.phi)) < 1e-5


def test_heavy_solution_converges_to_the_closed_form_at_first_order_in_the_weight():
    k, Lt, phi0 = 0.4, 0.26, 1.1
    s0 = Lt / 4
    g = _gripper(k, s0, Lt, phi0)
    R0 = np.array(el.tip_force(EI, k, s0, Lt, phi0), dtype=float)
    d = []
    for w in (1e-1, 1e-2, 1e-3):
        sol = hv.solve_stage2((0.0, 0.0), g, EI=EI, w=w, L_f=LF, guess=(phi0, *R0))
        assert sol.residual < 1e-8
        d.append(np.hypot(*(sol.R - R0)))
    assert d[0] / d[1] == pytest.approx(10.0, rel=0.05)
    assert d[1] / d[2] == pytest.approx(10.0, rel=0.05)


@pytest.mark.parametrize("ratio", [0.05, 0.2])
def test_horizontal_cantilever_sags_like_the_small_deflection_beam(ratio):
    w = ratio * EI / LF ** 3
    arc = hv.hanging((0.0, 0.0, 0.0), EI=EI, w=w, L_f=LF, phi0_guess=0.0)
    sag = -arc.y[0]
    assert sag == pytest.approx(w * LF ** 4 / (8 * EI), rel=0.03 * ratio / 0.05)
    assert arc.x[0] == pytest.approx(-LF, rel=1e-2)


@pytest.mark.parametrize("gravity_scale", [1.0, 20.0, 150.0])
def test_heavy_hanging_strip_matches_the_discrete_rod(gravity_scale):
    """The clamp tilted 30 deg below horizontal, gravity 1-150 g (load ratio 0.27-40 for the steak
    mock-up, the regime of soft food): our BVP and the rod's energy minimiser land on the same shape."""
    err = ModelError(gravity_scale=gravity_scale)
    rod = SimStrip(STEAK, Surface(-1.0), err, 60)
    grip = (0.0, 0.0, -math.pi / 6)
    rod.reset(grip)
    w = rod.q
    arc = hv.hanging(grip, EI=rod.EI, w=w, L_f=rod.Lf)
    shape = rod.shape()
    x = np.interp(rod.s, arc.s, arc.x)
    y = np.interp(rod.s, arc.s, arc.y)
    dev = np.max(np.hypot(shape[:, 0] - x, shape[:, 1] - y))
    assert dev < 2e-3 * rod.Lf, f"{dev * 1e3:.2f} mm (load ratio {hv.load_ratio(STEAK, 9.81 * gravity_scale):.1f})"


def test_pinned_heavy_stage_two_shape_is_an_equilibrium_of_the_rod():
    """Stage II at a load ratio of ~2.7: the heavy solution at a clamp pose is where the rod, tip on
    a high-friction tray, comes to rest when it is started there."""
    err = ModelError(gravity_scale=10.0)
    rod = SimStrip(STEAK, Surface(0.0, mu_dlo_tray=5.0, mu_tray_table=5.0), err, 60)
    k, Lt, phi0 = 0.35, rod.Lf / 0.6, 1.0
    s0 = Lt / 4
    g = _gripper(k, s0, Lt, phi0, rod.Lf)
    R0 = np.array(el.tip_force(rod.EI, k, s0, Lt, phi0), dtype=float)
    sol = hv.solve_stage2((0.0, 0.0), g, EI=rod.EI, w=rod.q, L_f=rod.Lf, guess=(phi0, *R0))
    assert sol.residual < 1e-8
    assert abs(sol.R[0]) < 5.0 * sol.R[1]                     # inside the rod's friction cone
    rod.reset(g, shape_xy=np.c_[np.interp(rod.s, sol.arc.s, sol.arc.x), np.interp(rod.s, sol.arc.s, sol.arc.y)])
    rod.update(g, 0.1)
    p = rod.shape()
    dev = np.max(np.hypot(p[:, 0] - np.interp(rod.s, sol.arc.s, sol.arc.x),
                          p[:, 1] - np.interp(rod.s, sol.arc.s, sol.arc.y)))
    assert dev < 3e-3 * rod.Lf, f"{dev * 1e3:.2f} mm"
    # and the weight matters here: the gravity-free shape at the same clamp is farther off
    sh = el.shape(k, s0, Lt, rod.s, 0.0, 0.0, phi0)
    assert np.max(np.hypot(p[:, 0] - sh.x, p[:, 1] - sh.y)) > 3 * dev


@pytest.mark.parametrize("curl", [-0.3, 0.2])
def test_naturally_curved_strip_hangs_as_a_circular_arc_without_weight(curl):
    k0 = curl / LF
    arc = hv.hanging((0.0, 0.0, math.pi / 2), EI=EI, w=0.0, L_f=LF, kappa0=lambda s: np.full_like(s, k0))
    # a free, unloaded strip takes its rest shape: constant curvature, tip angle pi/2 - curl
    np.testing.assert_allclose(arc.kappa, k0, atol=1e-9)
    assert arc.phi[0] == pytest.approx(math.pi / 2 - curl, abs=1e-9)
    chord = 2 * math.sin(curl / 2) / k0
    assert math.hypot(arc.x[0], arc.y[0]) == pytest.approx(abs(chord), rel=1e-6)


@pytest.mark.parametrize("k", [0.3, 0.7, 0.85])
def test_stability_agrees_with_the_conjugate_point_rule(k):
    c = c_pc(k)
    for frac, stable in ((0.85, True), (1.12, False)):
        Lt = LF / (frac * c)
        arc = hv.stage2_arc(0.0, 0.0, 1.0, k, Lt / 4, Lt, EI=EI, w=0.0, L_f=LF, n=200)
        lam = hv.stability(arc, EI=EI, w=0.0, n_seg=120)
        assert (lam > 0) == stable, f"k={k} L_f/(c_PC L~)={frac}: eigenvalue {lam:.3g}"


def test_load_ratio_of_the_profiles():
    r = hv.load_ratio(STEAK)
    assert r == pytest.approx(hv.weight_per_length(STEAK) * STEAK.free_length ** 3 / STEAK.EI)
    assert 0.1 < r < 5.0          # the bundled stiff mock-up: gravity is a perturbation


def test_food_profiles_cite_their_numbers_and_the_bundled_jobs_plan_the_mockup():
    """Item 4: the food profiles carry the foods' own EI (meat-soft, past the gravity-free planner)
    with a source; the bundled jobs say they plan the silicone mock-up; the planner refuses a food
    profile for the gravity-free model in one line naming the load ratio and the fix."""
    from pathlib import Path

    from planning.job import job_from_dict, load_job
    from planning.planner import Planner
    for name in ("steak", "salmon", "bass_fillet", "yellow_cheese"):
        d = load_dlo_profile(name)
        assert d.source and "E " in d.source, name
        assert 1e-6 < d.EI < 1e-3 and 900 < d.density < 1200, name
        assert hv.load_ratio(d) > hv.GRAVITY_FREE_MAX_LOAD_RATIO, name
        assert hv.gravity_free_refusal(d) is not None
    assert hv.load_ratio(load_dlo_profile("stiff_mockup")) < 1.0
    for p in sorted((Path(__file__).resolve().parent.parent / "config" / "jobs").glob("*.yaml")):
        j = load_job(p)
        assert "mock-up" in j.dlo.source and hv.gravity_free_refusal(j.dlo) is None, p.name
    doc = {"dlo": {"profile": "steak"}, "plane": {"x": -0.08}, "start": {"x": -0.16, "y": 0.06, "z": 0.3},
           "target": {"x": 0.0}}
    soft = job_from_dict(doc)
    msg = hv.gravity_free_refusal(soft.dlo)
    assert "\n" not in msg and "load ratio" in msg and f"{hv.load_ratio(soft.dlo):.0f}" in msg and "fix:" in msg
    # the planner hands such a strip to the heavy elastica (tests/test_heavy_plan.py) instead of refusing it
    assert Planner(soft).plan().meta["gravity"]["model"] == "heavy"
    # a job setting EI inline says so (the profile's citation is not its number)
    doc["dlo"]["EI"] = 0.05
    assert job_from_dict(doc).dlo.source == "EI set in the job"
    m = hv.gravity_meta(job_from_dict(doc).dlo)
    assert m["model"] == "gravity-free" and m["gravity_free_max_load_ratio"] == hv.GRAVITY_FREE_MAX_LOAD_RATIO
