"""planning.elastica against independent oracles: ODE integration, quadrature, the Carlson fix."""
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, special

from planning import elastica as E


def _ode_shape(k, s0, Lt, phi0, s_end, EI=1.0):
    """Integrate EI phi'' = -lambda_r sin(phi - psi) from the closed form's tip state."""
    lam = float(E.force_magnitude(EI, k, Lt))
    psi = float(E.psi_from_tip(k, s0, Lt, phi0))
    kap0 = float(E.curvature(k, s0, Lt, 0.0))

    def rhs(_s, z):
        x, y, ph, kp = z
        return [math.cos(ph), math.sin(ph), kp, -lam / EI * math.sin(ph - psi)]

    s = np.linspace(0.0, s_end, 41)
    sol = integrate.solve_ivp(rhs, (0.0, s_end), [0.0, 0.0, phi0, kap0], t_eval=s, method="DOP853",
                              rtol=1e-11, atol=1e-12)
    return s, sol.y


@settings(max_examples=40, deadline=None)
@given(k=st.floats(0.02, 0.97), s0f=st.floats(0.0, 1.0), Lt=st.floats(0.05, 2.0),
       phi0=st.floats(-math.pi, math.pi), span=st.floats(0.1, 1.5))
def test_closed_form_matches_ode(k, s0f, Lt, phi0, span):
    s0 = s0f * Lt
    s, (x, y, ph, kp) = _ode_shape(k, s0, Lt, phi0, span * Lt)
    sh = E.shape(k, s0, Lt, s, 0.0, 0.0, phi0)
    scale = Lt
    assert np.max(np.abs(sh.x - x)) < 1e-7 * scale + 1e-9
    assert np.max(np.abs(sh.y - y)) < 1e-7 * scale + 1e-9
    assert np.max(np.abs(sh.phi - ph)) < 1e-6
    assert np.max(np.abs(sh.kappa - kp)) < 1e-5 / Lt


@settings(max_examples=30, deadline=None)
@given(k=st.floats(0.01, 0.98), Lt=st.floats(0.01, 3.0), n=st.integers(0, 3))
def test_zero_curvature_at_quarter_periods(k, Lt, n):
    for q in (0.25, 0.75):
        s = (q + n) * Lt            # s + s0 = L~/4 + n L~ with s0 = 0
        assert abs(float(E.curvature(k, 0.0, Lt, s))) < 1e-9 * float(E.sigma(k, Lt))
    # and nowhere in between (the extrema of cn are at multiples of L~/2)
    assert abs(float(E.curvature(k, 0.0, Lt, 0.5 * Lt))) > 0.5 * 2 * k * float(E.sigma(k, Lt))


def test_X_continuous_on_every_grid_k():
    """The scipy ellipeinc bug shows as jumps in X(u); the Carlson form has none (DESIGN §4)."""
    ks = np.arange(1, 200) * 0.005
    u = np.linspace(0.0, 8.0 * special.ellipk(np.minimum(ks ** 2, E.M_MAX)).max(), 4001)
    m = np.minimum(ks[:, None] ** 2, E.M_MAX)
    _, _, _, ph = special.ellipj(u[None, :], m)
    X = 2.0 * E.ellipe_inc(ph, m) - u[None, :]          # sigma X(u)
    dX = np.abs(np.diff(X, axis=1))
    du = u[1] - u[0]
    # |d(sigma X)/du| = |2 dn^2 - 1| <= 1
    assert dX.max() <= du * (1.0 + 1e-6), dX.max()


def test_carlson_fixes_the_known_bad_point():
    m, phi = 2.5e-5, 0.981751
    exact = integrate.quad(lambda t: math.sqrt(1.0 - m * math.sin(t) ** 2), 0.0, phi, epsabs=1e-14)[0]
    assert abs(float(E.ellipe_inc(phi, m)) - exact) < 1e-12


@settings(max_examples=40, deadline=None)
@given(phi=st.floats(-20.0, 20.0), m=st.floats(0.0, 0.999))
def test_ellipe_inc_vs_quadrature(phi, m):
    # epsrel too: quad's default relative 1.5e-8 stops short near m = 1 over several periods (phi
    # 10.29, m 0.9805: the oracle 1.7e-9 off mpmath, ellipe_inc 2e-15)
    exact = integrate.quad(lambda t: math.sqrt(1.0 - m * math.sin(t) ** 2), 0.0, phi, limit=200,
                           epsabs=1e-13, epsrel=1e-13)[0]
    assert abs(float(E.ellipe_inc(phi, m)) - exact) < 1e-10 * max(1.0, abs(phi))


def _psi_from_shape(k, s0, Lt, phi0):
    """The force axis recovered from the shape alone: EI kappa' = -lambda sin(phi - psi) fitted."""
    s = np.linspace(0.0, 0.6 * Lt, 200)
    sh = E.shape(k, s0, Lt, s, 0.0, 0.0, phi0)
    dk = np.gradient(sh.kappa, s, edge_order=2)
    # -dk = a sin(phi) - b cos(phi) with a = lam cos psi, b = lam sin psi
    A = np.stack([np.sin(sh.phi), -np.cos(sh.phi)], axis=1)
    (a, b), *_ = np.linalg.lstsq(A, -dk, rcond=None)
    return math.atan2(b, a)


@settings(max_examples=25, deadline=None)
@given(k=st.floats(0.1, 0.9), phi0=st.floats(0.0, math.pi), Lt=st.floats(0.1, 1.0))
def test_friction_angle_is_two_asin_k_with_sign_per_direction(k, phi0, Lt):
    for direction, sign in (("right", +1.0), ("left", -1.0)):
        s0 = float(E.inflection_phase(Lt, direction))
        psi = _psi_from_shape(k, s0, Lt, phi0)
        want = phi0 + sign * float(E.friction_angle(k))
        assert abs(math.remainder(psi - want, 2 * math.pi)) < 1e-4
        assert abs(math.remainder(float(E.psi_from_tip(k, s0, Lt, phi0)) - want, 2 * math.pi)) < 1e-12
    # the paper's atan(1 - 2k^2) is not it (erratum)
    assert abs(float(E.friction_angle(0.5)) - math.radians(60.0)) < 1e-12


@settings(max_examples=30, deadline=None)
@given(k=st.floats(0.05, 0.95), s0f=st.floats(0.0, 1.0), Lt=st.floats(0.1, 2.0), span=st.floats(0.05, 1.8),
       EI=st.floats(0.01, 2.0))
def test_energy_vs_quadrature(k, s0f, Lt, span, EI):
    s0 = s0f * Lt
    want = integrate.quad(lambda s: 0.5 * EI * float(E.curvature(k, s0, Lt, s)) ** 2, 0.0, span * Lt,
                          limit=200, epsrel=1e-11)[0]
    got = float(E.bending_energy(EI, k, s0, Lt, span * Lt))
    assert abs(got - want) <= 1e-8 * max(want, 1e-12) + 1e-14


def test_hamiltonian_first_integral():
    """lambda_r cos(phi - psi) - EI kappa^2 / 2 = H* along the arc (the erratum's first row)."""
    k, s0, Lt, EI = 0.6, 0.1, 0.7, 0.3
    s = np.linspace(0.0, 1.3 * Lt, 50)
    sh = E.shape(k, s0, Lt, s, 0.2, -0.1, 0.4)
    lam = float(E.force_magnitude(EI, k, Lt))
    H = lam * np.cos(sh.phi - sh.psi) - 0.5 * EI * sh.kappa ** 2
    assert np.allclose(H, float(E.hamiltonian(EI, k, Lt)), atol=1e-9 * lam)


def test_vectorised_broadcast_matches_scalar():
    k = np.array([[0.2], [0.7]])
    s = np.linspace(0, 0.5, 7)[None, :]
    sh = E.shape(k, 0.1, 0.8, s, 0.0, 0.0, 1.0)
    assert sh.x.shape == (2, 7)
    one = E.shape(0.7, 0.1, 0.8, s[0], 0.0, 0.0, 1.0)
    assert np.allclose(sh.x[1], one.x) and np.allclose(sh.phi[1], one.phi)
    assert sh.xyphi().shape == (2, 7, 3)


# ---------------------------------------------------------------- the planner's fast path

def _reference_codes(setup, stage, a, k, Lt, tol, tcp_offset):
    from planning import constraints as C
    from planning import stages as S
    b = S.stage2(setup, a, k, Lt) if stage == 2 else S.stage3(setup, a, k, Lt)
    codes, fh = C.batch_codes(setup, b, tol, tcp_offset, with_fingers=True)
    return codes, fh, b.gripper


def test_codes23_matches_stage_builders_and_batch_codes():
    """fasteval.codes23 is the reference evaluation (stage2/stage3 + batch_codes) bit for bit: on
    grid and off-grid k (the smoothing's interpolated points), both stages and rolling directions,
    batches of one to a few hundred, with every code represented in the mix."""
    from pathlib import Path

    from planning import constraints as C
    from planning import fasteval
    from planning.job import load_job
    from planning.planner import Planner
    rng = np.random.default_rng(5)
    seen = set()
    for name in ("default", "salmon_left"):        # rightward and leftward
        pl = Planner(load_job(Path(__file__).resolve().parents[1] / "config/jobs" / f"{name}.yaml"))
        st_, tol = pl.setup, pl.settings.tol
        for stage in (2, 3):
            for n, n_off in ((1, 0), (9, 3), (200, 60), (200, 0)):
                k = rng.integers(1, 197, n) * 0.005                     # the search's grid k
                k[:n_off] += rng.uniform(0.0, 0.005, n_off)             # the smoothing's, off the grid
                Lt = rng.integers(5, 250, n) * 0.004
                a = (math.pi / 2 - st_.sign * rng.uniform(0.0, math.pi / 2, n)) if stage == 2 \
                    else rng.uniform(0.0, 0.9 * st_.L_f, n)
                ref = _reference_codes(st_, stage, a, k, Lt, tol, pl.tcp_offset)
                got = fasteval.codes23(st_, stage, a, k, Lt, tol, pl.tcp_offset)
                np.testing.assert_array_equal(got[0], ref[0])
                np.testing.assert_array_equal(got[1], ref[1])
                np.testing.assert_array_equal(got[2], ref[2])
                seen.update(int(c) for c in ref[0])
    assert {C.OK, C.FRICTION, C.STABILITY, C.SELF_INTERSECTION, C.FINGERS, C.ANCHOR, C.TILT} <= seen


def test_fast_eval_plans_and_replans_identical_to_reference():
    """A bundled job's plan and two re-plans (stage II and III states off the plan) with the
    fast path (fasteval.codes23, the re-searches' replayed prefix) are the reference path's
    (stage builders + batch_codes, every search from scratch, no batched start neighbourhoods), JSON for JSON (planning time aside; the smallest job:
    bench/planning.py compares every bundled and sweep job's)."""
    import json
    from pathlib import Path

    from planning.job import load_job
    from planning.plan import ObservedState
    from planning.planner import Planner, PlannerSettings

    def doc(plan):
        d = plan.to_json()
        d["meta"] = {k: v for k, v in d["meta"].items() if k != "planning_time_s"}
        return json.dumps(d, sort_keys=True)
    job = load_job(Path(__file__).resolve().parents[1] / "config/jobs/yellow_cheese.yaml")
    out = []
    for fast in (False, True):
        pl = Planner(job, settings=PlannerSettings(fast_eval=fast, search_replay=fast, prefetch_starts=32 if fast else 0))
        plan = pl.plan()
        docs = [doc(plan)]
        for stage, i in ((2, 5), (3, 10)):
            obs = ObservedState.from_node(plan.stage_nodes(stage)[i])
            obs.k, obs.Ltilde = obs.k + 0.004, obs.Ltilde * 1.01
            docs.append(doc(pl.replan(obs)))
        out.append(docs)
    assert out[0] == out[1]
