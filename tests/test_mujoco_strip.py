"""The MuJoCo strip (drivers/sim/mujoco_strip.py) against independent oracles: the small-deflection
cantilever, the Euler load of a pinned-clamped column, the closed-form elastica (planning.elastica),
Coulomb friction on an incline, and the interface the rest of the cell uses."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from drivers.sim.engine import make_strip  # noqa: E402
from drivers.sim.model_error import ModelError  # noqa: E402
from drivers.sim.mujoco_strip import MUJOCO_VERSION, MujocoStrip  # noqa: E402
from planning import elastica as el  # noqa: E402
from planning.job import Surface, load_dlo_profile  # noqa: E402

STEAK = load_dlo_profile("steak")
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
    # gravity off; the tip stands on a high-friction tray (pinned), the fingers clamp the other end.
    # Pressed past the onset, the column carries the Euler load 20.19 EI / L^2 (post-buckling adds
    # well under 1 % at this end shortening)
    sim = MujocoStrip(STEAK, _surface(5.0), ModelError.none(), N)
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
    # pinned: the tip ends where it touched (its node rocks ~0.3 mm to and fro while the column
    # buckles, which slip_total books as it comes: a finding of this engine, not asserted here)
    assert abs(sim.tip_position()[0] - tip0[0]) < 5e-4


def _stage2_gripper(Lf, phi0, k, Lt, direction):
    s0 = el.inflection_phase(Lt, direction)
    sh = el.shape(k, s0, Lt, np.array([0.0, Lf]), 0.0, 0.0, phi0)
    return np.array([sh.x[-1], sh.y[-1], sh.phi[-1]])


@pytest.mark.xfail(strict=True, reason=(
    "measured: driven along the closed-form stage II family from the hanging strip, the MuJoCo tip "
    "slides while its normal force is still ~0 (a fresh contact has no friction to hold it, unlike the "
    "rod's stick-on-touch anchor) and the shape ends 0.36 L_f off; see the module doc"))
def test_pinned_clamped_strip_matches_the_closed_form_elastica():
    sim = MujocoStrip(STEAK, _surface(5.0), ModelError.none(), N)
    Lf = sim.Lf
    sim.reset([0.0, Lf, math.pi / 2])
    k, ratio, phi_end = 0.5, 0.7, 0.3
    for t in np.linspace(0.0, 1.0, 30):
        phi0 = math.pi / 2 * (1 - t) + phi_end * t
        Lt = Lf / (0.002 + (ratio - 0.002) * t)
        sim.update(_stage2_gripper(Lf, phi0, k, Lt, "right"))
    sh = el.shape(k, el.inflection_phase(Lt, "right"), Lt, sim.s, 0.0, 0.0, phi0)
    err = np.max(np.hypot(sim.shape()[:, 0] - sh.x, sim.shape()[:, 1] - sh.y))
    assert err < 0.02 * Lf, f"{err / Lf:.3f} L_f"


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
