"""Stability ratio c_PC(k): reference values, two independent methods, the planner's lookups."""
import math

import numpy as np
import pytest

from planning import elastica as E
from planning import stability as S

REFERENCE = {0.3: 0.9562, 0.5: 0.9524, 0.7: 0.9416, 0.85: 0.9003, 0.9: 0.8142, 0.95: 0.5577}


@pytest.mark.parametrize("k,ref", sorted(REFERENCE.items()))
def test_c_pc_matches_design_reference(k, ref):
    assert abs(float(S.c_pc(k)) - ref) < 1e-3
    assert abs(float(S.conjugate_ratio(k)[0]) - ref) < 1e-3


def test_small_k_limit_and_monotone():
    ks, cs = S._table()
    assert abs(cs[0] - 0.95773) < 2e-4
    assert np.all(np.diff(cs) < 0)           # decreasing: the conservative lookup relies on it
    # steep just below the figure-eight modulus 0.908909
    i = np.searchsorted(ks, 0.9)
    assert (cs[i - 4] - cs[i + 4]) > 5 * (cs[10] - cs[18])


@pytest.mark.parametrize("k", [0.4, 0.8, 0.93])
def test_jacobi_closed_form_vs_integrated_jacobi_fields(k):
    """Derivatives of the closed-form family vs an ODE integration of the linearised equations."""
    a = float(S.conjugate_ratio(k)[0])
    b = S.conjugate_ratio_ode(k)
    assert abs(a - b) < 1e-6
    assert abs(S.conjugate_ratio_ode(k, "left") - a) < 1e-6   # mirror image: the same ratio


def _hessian_min_eig(k: float, w: float, n: int = 300) -> float:
    """Smallest eigenvalue of the discretised energy's Hessian on the constraint tangent space.

    Unknowns: segment angles phi_1..phi_n (L~ = 1, EI = 1, arc length w); the tip pinned at the
    origin (its angle free), the gripper clamped: end position fixed (2 constraints) and the
    angle beyond the last segment fixed (a bending term to the clamp).
    """
    h = w / n
    s_mid = (np.arange(n) + 0.5) * h
    phi = E.shape(k, 0.25, 1.0, s_mid).phi
    clamp = float(E.shape(k, 0.25, 1.0, np.array([w + 0.5 * h])).phi[0])
    # energy E = 1/2 sum (phi_{i+1} - phi_i)^2 / h, with phi_{n+1} = clamp
    K = np.zeros((n, n))
    for i in range(n - 1):
        K[i, i] += 1 / h
        K[i + 1, i + 1] += 1 / h
        K[i, i + 1] -= 1 / h
        K[i + 1, i] -= 1 / h
    K[n - 1, n - 1] += 1 / h
    ext = np.append(phi, clamp)
    grad = K @ phi
    grad[n - 1] -= clamp / h
    J = np.stack([-h * np.sin(phi), h * np.cos(phi)])          # d(x_end, y_end)/d phi
    lam, *_ = np.linalg.lstsq(J.T, grad, rcond=None)
    # Hessian of E - lam . g
    Hl = K + np.diag(lam[0] * h * np.cos(phi) + lam[1] * h * np.sin(phi))
    _, _, vt = np.linalg.svd(J)
    Z = vt[2:].T
    del ext
    return float(np.linalg.eigvalsh(Z.T @ Hl @ Z)[0])


def _hessian_ratio(k: float, n: int = 300) -> float:
    lo, hi = 0.3, 1.2
    assert _hessian_min_eig(k, lo, n) > 0 and _hessian_min_eig(k, hi, n) < 0
    for _ in range(22):
        mid = 0.5 * (lo + hi)
        if _hessian_min_eig(k, mid, n) > 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("k", [0.3, 0.7, 0.9])
def test_second_method_energy_hessian_agrees(k):
    # The discretisation error is first order in 1/n (~0.5/n): Richardson-extrapolate two small
    # grids (dense eigen-solves of n = 300 stall on a loaded 2-core machine) to ~1e-4.
    h1, h2 = _hessian_ratio(k, 100), _hessian_ratio(k, 200)
    c = float(S.c_pc(k))
    assert abs(h2 - c) / c < 5e-3, (h2, c)
    assert abs(2.0 * h2 - h1 - c) / c < 1e-3, (h1, h2, c)


def test_stable_ratio_and_conservative_lookup():
    k = np.array([0.5, 0.5, 0.9012])
    Lt = np.array([1.0, 1.0, 1.0])
    susp = np.array([0.95, 0.96, 0.5])
    ok = S.stable_ratio(susp, k, Lt)
    assert ok.tolist() == [True, False, True]
    # off the grid the lookup takes the next grid k up (c_PC decreases): never optimistic
    for kk in np.linspace(0.01, 0.98, 57):
        assert float(S.c_pc_conservative(kk)) <= float(S.conjugate_ratio(kk)[0]) + 1e-9
    assert math.isnan(float(S.c_pc_conservative(0.995)))
