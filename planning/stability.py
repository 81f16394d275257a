"""Stability of an inflectional elastica pinned at its tip and clamped at the gripper.

Bretl & McCarthy (IJRR 2014): an extremal is a strict local minimum of bending
energy iff no point of (0, L] is conjugate to the start. With the tip pinned
(position fixed, angle free, so kappa(0) = 0) the extremals through the tip form
the 3-parameter family (phi(0), k, L~) with s0 at an inflection (exactly the
stage II space). The Jacobi fields are the derivatives of (x, y, phi)(s) along
that family; a conjugate point is a zero of det[dx, dy, dphi].

Shapes scale with the period, (x, y)(s; k, L~) = L~ (x, y)(s / L~; k, 1), so the
first conjugate point is a ratio c_PC(k) = s_conj / L~: the suspended arc of
length L_s is stable iff L_s < c_PC(k) L~.

Two independent computations: the derivatives of the closed form
(``jacobi_det``; fast, vectorised, used for the table) and a numerical
integration of the linearised Euler-Lagrange equations
(``conjugate_ratio_ode``; slow, a cross-check).
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy import special

from planning import elastica

K_STEP = 0.005          # the planner's k grid (DESIGN §5)
K_MAX = 0.99            # beyond this K(m) blows up; the planner never goes there
_W_MIN = 0.1            # det ~ k^2 w^6 near the tip: start the scan past the round-off zone
_W_MAX = 1.2            # c_PC(k) < 0.958 for every k (it decreases from the k -> 0+ limit)
_H = 1e-5               # central-difference step in k


def _phase(direction: str) -> float:
    return 0.25 if direction == "right" else 0.75


def jacobi_det(k, w, direction: str = "right"):
    """det[dx, dy, dphi] at s = w L~ (L~ = 1) of the Jacobi fields from a pinned inflection tip.

    Columns: rotation about the tip (d/dphi0), d/dk and d/dL~ of the unit-period
    family. k and w broadcast; zeros in w > 0 are conjugate points.
    """
    k = np.asarray(k, dtype=float)
    w = np.asarray(w, dtype=float)
    s0 = _phase(direction)

    def sample(kk):
        sh = elastica.shape(kk, s0, 1.0, w)
        return sh.x, sh.y, sh.phi, sh.kappa

    x, y, ph, kap = sample(k)
    xp, yp, pp, _ = sample(k + _H)
    xm, ym, pm, _ = sample(k - _H)
    a = (-y, x, np.ones_like(x))                                        # d/dphi0
    b = ((xp - xm) / (2 * _H), (yp - ym) / (2 * _H), (pp - pm) / (2 * _H))  # d/dk
    c = (x - w * np.cos(ph), y - w * np.sin(ph), -w * kap)              # d/dL~ at L~ = 1
    return (a[0] * (b[1] * c[2] - b[2] * c[1])
            - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))


def conjugate_ratio(k, direction: str = "right", n_scan: int = 220, n_bisect: int = 32) -> np.ndarray:
    """First conjugate point s / L~ for each k (vectorised scan, then bisection)."""
    k = np.atleast_1d(np.asarray(k, dtype=float))
    w = np.linspace(_W_MIN, _W_MAX, n_scan)
    d = jacobi_det(k[:, None], w[None, :], direction)
    flip = np.sign(d[:, 1:]) != np.sign(d[:, :-1])
    has = flip.any(axis=1)
    j = np.argmax(flip, axis=1)
    lo, hi = w[j].copy(), w[j + 1].copy()
    dlo = d[np.arange(len(k)), j]
    for _ in range(n_bisect):
        mid = 0.5 * (lo + hi)
        dm = jacobi_det(k, mid, direction)
        same = np.sign(dm) == np.sign(dlo)
        lo = np.where(same, mid, lo)
        dlo = np.where(same, dm, dlo)
        hi = np.where(same, hi, mid)
    return np.where(has, 0.5 * (lo + hi), np.inf)


@lru_cache(maxsize=4)
def _table(step: float = K_STEP, k_max: float = K_MAX) -> tuple[np.ndarray, np.ndarray]:
    """c_PC on the k grid step, 2 step, ..., k_max (once per process; kept on disk between
    processes by planning.tablecache, ~0.3 s to build)."""
    from planning import tablecache

    def build():
        ks = np.arange(1, int(round(k_max / step)) + 1) * step
        return {"ks": ks, "c_pc": conjugate_ratio(ks)}
    t = tablecache.load_or_build("c_pc", (float(step), float(k_max)), build)
    return t["ks"], t["c_pc"]


def c_pc(k) -> np.ndarray:
    """c_PC(k) by linear interpolation of the grid table (exact on the grid)."""
    ks, cs = _table()
    k = np.asarray(k, dtype=float)
    lim0 = 0.9577277  # k -> 0+ limit (the table starts at one grid step)
    return np.interp(k, np.concatenate([[0.0], ks]), np.concatenate([[lim0], cs]), right=np.nan)


def c_pc_conservative(k) -> np.ndarray:
    """c_PC(k) from the grid table, rounded towards the safe side (c_PC decreases with k)."""
    ks, cs = _table()
    if isinstance(k, (float, int)) and not isinstance(k, bool):
        # one node (the exact per-node checks and margins): the same arithmetic in Python floats
        kf = float(k)
        if kf > float(ks[-1]) + 1e-12:
            return np.float64(np.nan)
        return cs[min(max(math.ceil(kf / K_STEP - 1e-9) - 1, 0), len(ks) - 1)]
    k = np.asarray(k, dtype=float)
    i = np.clip(np.ceil(k / K_STEP - 1e-9).astype(int) - 1, 0, len(ks) - 1)
    out = cs[i]
    return np.where(k > ks[-1] + 1e-12, np.nan, out)


def stable_ratio(suspended, k, Lt) -> np.ndarray:
    """True where a pinned-clamped arc of length ``suspended`` is stable: L_s < c_PC(k) L~."""
    return np.asarray(suspended) < c_pc_conservative(k) * np.asarray(Lt)


def conjugate_ratio_ode(k: float, direction: str = "right", w_max: float = 2.0) -> float:
    """First conjugate point by integrating the elastica and its Jacobi equations (EI = 1, L~ = 1).

    Base: phi' = kappa, kappa' = -(lx sin phi - ly cos phi). Linearised, for three
    fields started from a pinned inflection tip (dx = dy = 0, dkappa = 0) by
    dphi(0) = 1, dlx = 1, dly = 1 respectively.
    """
    m = min(k * k, elastica.M_MAX)
    sg = 4.0 * special.ellipk(m)
    phi0 = 0.0
    psi = float(elastica.psi_from_tip(k, _phase(direction), 1.0, phi0))
    lx, ly = sg * sg * np.cos(psi), sg * sg * np.sin(psi)

    def rhs(_s, z):
        ph, kap = z[0], z[1]
        out = np.empty_like(z)
        out[0] = kap
        out[1] = -(lx * np.sin(ph) - ly * np.cos(ph))
        for f in range(3):
            _, _, dph, dkap, dlx, dly = z[2 + 6 * f: 8 + 6 * f]
            out[2 + 6 * f] = -np.sin(ph) * dph
            out[3 + 6 * f] = np.cos(ph) * dph
            out[4 + 6 * f] = dkap
            out[5 + 6 * f] = -(lx * np.cos(ph) + ly * np.sin(ph)) * dph - (dlx * np.sin(ph) - dly * np.cos(ph))
            out[6 + 6 * f] = 0.0
            out[7 + 6 * f] = 0.0
        return out

    z0 = np.zeros(20)
    z0[0] = phi0
    z0[2:8] = (0, 0, 1, 0, 0, 0)
    z0[8:14] = (0, 0, 0, 0, 1, 0)
    z0[14:20] = (0, 0, 0, 0, 0, 1)

    def det(z):
        M = np.array([[z[2 + 6 * f], z[3 + 6 * f], z[4 + 6 * f]] for f in range(3)])
        return np.linalg.det(M)

    from scipy.integrate import solve_ivp  # the cross-check only: scipy.integrate costs ~0.2 s to import

    ws = np.linspace(0.0, w_max, 2001)
    sol = solve_ivp(rhs, (0.0, w_max), z0, t_eval=ws, rtol=1e-11, atol=1e-13, method="DOP853",
                    dense_output=True)
    d = np.array([det(sol.y[:, i]) for i in range(len(ws))])
    start = np.searchsorted(ws, _W_MIN)
    for i in range(start, len(ws) - 1):
        if np.sign(d[i]) != np.sign(d[i + 1]):
            lo, hi, dlo = ws[i], ws[i + 1], d[i]
            for _ in range(50):
                mid = 0.5 * (lo + hi)
                dm = det(sol.sol(mid))
                if np.sign(dm) == np.sign(dlo):
                    lo, dlo = mid, dm
                else:
                    hi = mid
            return 0.5 * (lo + hi)
    return float("inf")
