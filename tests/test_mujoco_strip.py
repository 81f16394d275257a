"""The MuJoCo strip (drivers/sim/mujoco_strip.py) against independent oracles: the small-deflection
cantilever, the Euler load of a pinned-clamped column, the closed-form elastica (planning.elastica),
Coulomb friction on an incline, and the interface the rest of the cell uses."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from drivers.sim.engine import make_strip
from drivers.sim.model_error import ModelError
from drivers.sim.mujoco_strip import MUJOCO_VERSION, MujocoStrip
from planning import elastica as el
from planning.job import DLO, Surface

# the stiff silicone mock-up of a steak slice (config/dlo/stiff_mockup.yaml's numbers), fixed here so
# that the oracles do not move with the food profiles
STEAK = DLO("stiff_mockup", length=0.20, EI=0.08, width=0.06, thickness=0.006, grasp_length=0.02, density=1050.0)
N = 20


def _surface(mu):
    return Surface(0.0, mu_dlo_tray=mu, mu_tray_table=mu)


def test_the_pinned_version_is_the_one_installed():
    assert mujoco.__version__ == MUJOCO_VERSION


@pytest.mark.parametrize("scale", [1.6, 4.0])
def test_cantilever_sag_matches_q_L4_over_8_EI(scale):
    # load ratio q L^3 / EI = 0.17 and 0.07: small deflection (the nonlinear correction < 0.1 %)
    sim = MujocoStrip(STEAK, _surface(0.5), ModelError(stiffness_scale=scale), N)
    sim.reset([0.0, 0.3, math.pi])                 # horizontal, the strip sticking out to +x
    p = sim.shape()
    sag = 0.3 - p[0, 1]
    ref = sim.q * sim.Lf ** 4 / (8.0 * sim.EI)
    assert sag == pytest.approx(ref, rel=0.03), f"sag {sag * 1e3:.3f} mm vs {ref * 1e3:.3f} mm"
    assert p[0, 0] == pytest.approx(sim.Lf, abs=0.01 * sim.Lf)


def test_pinned_clamped_column_buckles_at_the_euler_load():
    # gravity off; the tip stands on a mu = 1 tray (pinned: the column's force is within a few degrees
    # of the normal), the fingers clamp the other end.
    # Pressed past the onset, the column carries the Euler load 20.19 EI / L^2 (post-buckling adds
    # well under 1 % at this end shortening)
    sim = MujocoStrip(STEAK, _surface(1.0), ModelError.none(), N)
    tilt = 0.01                                     # the imperfection that picks the branch
    sim.reset([0.0, sim.Lf + 1e-4, math.pi / 2 + tilt])
    tip0 = sim.tip_position()
    forces = []
    for dy in np.linspace(0.0, -0.004, 9)[1:]:
        sim.update([0.0, sim.Lf + 1e-4 + dy, math.pi / 2 + tilt])
        forces.append(float(np.hypot(*sim.tray_force())))
    p_cr = 20.19 * sim.EI / sim.Lf ** 2
    assert forces[-1] == pytest.approx(p_cr, rel=0.03), f"{forces[-1]:.2f} N vs {p_cr:.2f} N"
    assert max(forces[-4:]) < 1.05 * p_cr         # it buckled: the force stopped growing
    assert abs(sim.shape()[N // 2, 0]) > 0.005      # and bowed
    # pinned by friction alone: the tip ends within 2 mm of where it touched (measured 0.9 mm: the
    # pressed tip rocks and walks a little on this engine's soft tray, a finding the report gives)
    assert abs(sim.tip_position()[0] - tip0[0]) < 2e-3


def test_a_pinned_tip_loaded_inside_the_cone_stays_put_under_a_moving_clamp():
    # the column of the Euler test pressed 20 mm (about k = 0.35), then its clamp carried 10 mm
    # sideways over 10 updates (~0.8 s simulated) with the tray's force at most 0.42 mu: Coulomb
    # friction holds the tip. Measured 0.18 mm (the contact sphere rolling as the tip turns); with
    # integrator="implicitfast" the same run slides 30 mm (the module doc: its velocity update
    # leaves the contacts that noslip had stopped moving), the stage II creep this test guards
    mu = 0.5
    sim = MujocoStrip(STEAK, _surface(mu), ModelError.none(), N)
    tilt, y0 = 0.01, sim.Lf + 1e-4
    sim.reset([0.0, y0, math.pi / 2 + tilt])
    for dy in np.linspace(0.0, -0.02, 6)[1:]:
        sim.update([0.0, y0 + dy, math.pi / 2 + tilt])
    x0, t0, ratio = sim.tip_position()[0], sim.data.time, []
    for dx in np.linspace(0.0, 0.01, 11)[1:]:
        sim.update([dx, y0 - 0.02, math.pi / 2 + tilt])
        fx, fy = sim.tray_force()
        ratio.append(abs(fx) / fy)
    assert max(ratio) < 0.5 * mu                    # well inside the cone: nothing may slide
    assert sim.data.time - t0 > 0.5
    assert abs(sim.tip_position()[0] - x0) < 5e-4, f"slid {(sim.tip_position()[0] - x0) * 1e3:.2f} mm"


def _elastica_through(tip, gripper, Lf, phi0_guess):
    """The closed-form pinned-clamped elastica (planning.elastica; inflection at the pinned tip) from
    the tip position to the gripper pose (x, y, phi): (direction, phi0, k, Ltilde), by least squares
    on the three end conditions with the tip tangent near ``phi0_guess`` (both rolling phases tried)."""
    from scipy.optimize import least_squares

    def resid(v, direction):
        phi0, k, Lt = v
        sh = el.shape(k, el.inflection_phase(Lt, direction), Lt, np.array([0.0, Lf]), tip[0], tip[1], phi0)
        return [sh.x[-1] - gripper[0], sh.y[-1] - gripper[1], (sh.phi[-1] - gripper[2]) * Lf]

    best = None
    for direction in ("right", "left"):
        for k0 in (0.1, 0.3, 0.6):
            r = least_squares(resid, [phi0_guess, k0, Lf / 0.8], args=(direction,),
                              bounds=([phi0_guess - 0.3, 1e-4, 0.2 * Lf], [phi0_guess + 0.3, 0.99, 30 * Lf]))
            if best is None or r.cost < best[0].cost:
                best = (r, direction)
    r, direction = best
    assert r.cost < 1e-14, f"no elastica through the ends (cost {r.cost:.2e})"
    return (direction, *r.x)


def test_pinned_clamped_strip_matches_the_closed_form_elastica():
    # the column of the Euler test pressed much further (30 mm, about k = 0.4): its shape and its
    # end force against the closed-form elastica through the same ends (tip pinned where it stands;
    # its force stays ~0.1 rad off the normal, well inside mu = 1)
    sim = MujocoStrip(STEAK, _surface(1.0), ModelError.none(), N)
    tilt = 0.01
    sim.reset([0.0, sim.Lf + 1e-4, math.pi / 2 + tilt])
    for dy in np.linspace(0.0, -0.03, 16)[1:]:
        g = np.array([0.0, sim.Lf + 1e-4 + dy, math.pi / 2 + tilt])
        sim.update(g)
    p = sim.shape()
    direction, phi0, k, Lt = _elastica_through(p[0, :2], g, sim.Lf, p[0, 2])
    sh = el.shape(k, el.inflection_phase(Lt, direction), Lt, sim.s, p[0, 0], p[0, 1], phi0)
    err = float(np.max(np.hypot(p[:, 0] - sh.x, p[:, 1] - sh.y)))
    assert err < 0.005 * sim.Lf, f"{err / sim.Lf:.4f} L_f"
    assert k > 0.2                                  # a real bend, not the straight column
    lam = float(el.force_magnitude(sim.EI, k, Lt))
    assert float(np.hypot(*sim.tray_force())) == pytest.approx(lam, rel=0.03)


def _flat_on_incline(ratio, mu=0.5):
    """A strip laid flat on a tray tilted so that tan(angle) = ratio mu, released; x(t) of its tip."""
    alpha = math.atan(ratio * mu)
    sim = MujocoStrip(STEAK, _surface(mu), ModelError(), N, incline=alpha)
    flat = np.column_stack([np.linspace(-sim.Lf, 0.0, N + 1), np.zeros(N + 1)])
    sim.reset([0.0, 0.0, 0.0], shape_xy=flat)
    sim.release(max_time=0.05)
    xs = []
    for _ in range(4):
        xs.append(sim.tip_position()[0])
        sim.simulate(0.1)
    return alpha, np.array(xs)


def test_incline_holds_below_the_friction_angle():
    _, xs = _flat_on_incline(0.8)
    assert np.ptp(xs) < 5e-5, f"crept {np.ptp(xs) * 1e3:.3f} mm"


def test_incline_slides_above_the_friction_angle_at_coulomb_acceleration():
    mu = 0.5
    alpha, xs = _flat_on_incline(1.2, mu)
    # x(t) = x0 + v0 t + a t^2 / 2 sampled every 0.1 s: a from the second difference
    a = float(np.mean(np.diff(xs, 2))) / 0.1 ** 2
    ref = 9.81 * (math.sin(alpha) - mu * math.cos(alpha))
    assert a == pytest.approx(ref, rel=0.05), f"a = {a:.3f} vs {ref:.3f} m/s^2"


def test_rest_curvature_and_the_interface():
    me = ModelError(gravity_scale=0.0, rest_curvature=0.3)
    sim = make_strip("mujoco", STEAK, _surface(0.5), me, N)
    assert sim.engine == "mujoco" and sim.N == N
    g = np.array([0.02, 0.3, math.pi / 2])
    sim.reset(g)
    p = sim.shape()
    assert p.shape == (N + 1, 3) and sim.s.shape == (N + 1,)
    # unloaded: a circular arc of radius L / curl, the centre on the upward tangent's left (-x)
    R = sim.L / 0.3
    centre = g[:2] + R * np.array([-1.0, 0.0])
    np.testing.assert_allclose(np.hypot(*(p[:, :2] - centre).T), R, atol=2e-3 * sim.Lf)
    assert p[0, 0] < g[0] - 0.005                   # positive curls counter-clockwise: the tip swings to -x
    np.testing.assert_allclose(p[-1, :2], g[:2], atol=1e-4)
    assert not sim.contact_mask.any() and not sim.folded() and sim.slip_total == 0.0
    assert sim.tip_offset(0.0) == pytest.approx(p[0, 0])
    info = sim.info()
    assert info["engine"] == "mujoco" and info["held"]
    with pytest.raises(ValueError):
        sim.update([0.0, float("nan"), 1.0])


def test_released_strip_lies_flat_and_reports_it():
    sim = MujocoStrip(replace(STEAK, EI=0.02), _surface(0.6), ModelError(), N)
    flat = np.column_stack([np.linspace(-sim.Lf, 0.0, N + 1), np.full(N + 1, 0.0)])
    sim.reset([0.0, 0.0, 0.0], shape_xy=flat)
    full = sim.release()
    assert full.shape == (sim.M + 1, 3)
    assert sim.is_flat() and not sim.folded()
    assert [e.kind for e in sim.events][-1] == "release"
    assert sim.pre_release_tip is not None and sim.release_slip < 1e-3
