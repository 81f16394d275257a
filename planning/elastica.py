"""Closed-form Euler elastica (inflectional), vectorised.

Convention (DESIGN.md §4, the paper's sign): s = 0 is the free tip,
    sigma = 4 K(m) / Lt,  u = sigma (s + s0),  m = k^2
    theta(s) = -2 asin(k sn(u|m))           tangent angle from the force axis
    kappa(s) = -2 k sigma cn(u|m)
    X(u) = (2 E(am u | m) - u) / sigma,  Y(u) = 2 k cn(u|m) / sigma
    psi = phi(0) - theta(0)                  axis angle in the world
    (x, y)(s) = (x, y)(0) + R(psi) (X(u) - X(u0), Y(u) - Y(u0))
    phi(s) = psi + theta(s)

Every function broadcasts its arguments with numpy rules, so (N, 1) parameter
columns against a (1, M) arclength row evaluate N shapes of M points at once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import special

M_MAX = 1.0 - 1e-12  # keep K(m) finite


def _m(k):
    return np.minimum(np.asarray(k, dtype=float) ** 2, M_MAX)


def ellipe_inc(phi, m):
    """Incomplete elliptic integral of the second kind E(phi | m).

    Carlson's symmetric forms after reducing phi mod pi; scipy's ``ellipeinc``
    returns wrong values at isolated amplitudes (DESIGN.md §4).
    """
    phi = np.asarray(phi, dtype=float)
    m = np.asarray(m, dtype=float)
    n = np.round(phi / np.pi)
    r = phi - n * np.pi
    sr, cr = np.sin(r), np.cos(r)
    c2 = cr * cr
    d = 1.0 - m * sr * sr
    rf = special.elliprf(c2, d, 1.0)
    rd = special.elliprd(c2, d, 1.0)
    return 2.0 * n * special.ellipe(m) + sr * rf - (m / 3.0) * sr ** 3 * rd


def sigma(k, Lt):
    """Angular rate of the Jacobi argument: 4 K(m) / Lt."""
    return 4.0 * special.ellipk(_m(k)) / np.asarray(Lt, dtype=float)


def _jacobi(k, s0, Lt, s):
    m = _m(k)
    sg = 4.0 * special.ellipk(m) / np.asarray(Lt, dtype=float)
    u = sg * (np.asarray(s, dtype=float) + np.asarray(s0, dtype=float))
    sn, cn, dn, ph = special.ellipj(u, m)
    return m, sg, u, sn, cn, dn, ph


def theta(k, s0, Lt, s):
    """Tangent angle relative to the elastica axis."""
    _, _, _, sn, _, _, _ = _jacobi(k, s0, Lt, s)
    return -2.0 * np.arcsin(np.clip(np.asarray(k) * sn, -1.0, 1.0))


def curvature(k, s0, Lt, s):
    _, sg, _, _, cn, _, _ = _jacobi(k, s0, Lt, s)
    return -2.0 * np.asarray(k) * sg * cn


def axis_coords(k, s0, Lt, s):
    """(X, Y) of the arc point s in the axis frame (not yet shifted to the tip)."""
    m, sg, u, _, cn, _, ph = _jacobi(k, s0, Lt, s)
    X = (2.0 * ellipe_inc(ph, m) - u) / sg
    Y = 2.0 * np.asarray(k) * cn / sg
    return X, Y


def psi_from_tip(k, s0, Lt, phi0):
    """Axis angle psi = phi(0) - theta(0)."""
    return np.asarray(phi0, dtype=float) - theta(k, s0, Lt, 0.0)


@dataclass(frozen=True)
class Shape:
    """Sampled elastica: arrays broadcast to a common shape (..., M)."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    phi: np.ndarray
    kappa: np.ndarray
    psi: np.ndarray  # axis angle, shape (..., 1)

    def xyphi(self) -> np.ndarray:
        """Stacked [..., M, 3] array of (x, y, phi)."""
        return np.stack(np.broadcast_arrays(self.x, self.y, self.phi), axis=-1)


def shape(k, s0, Lt, s, x0=0.0, y0=0.0, phi0=0.0) -> Shape:
    """Elastica through the tip pose (x0, y0, phi0) at s = 0, sampled at s."""
    k = np.asarray(k, dtype=float)
    m, sg, u, sn, cn, dn, ph = _jacobi(k, s0, Lt, s)
    X = (2.0 * ellipe_inc(ph, m) - u) / sg
    Y = 2.0 * k * cn / sg
    th = -2.0 * np.arcsin(np.clip(k * sn, -1.0, 1.0))
    kap = -2.0 * k * sg * cn
    X0, Y0 = axis_coords(k, s0, Lt, 0.0)
    ps = psi_from_tip(k, s0, Lt, phi0)
    c, si = np.cos(ps), np.sin(ps)
    dX, dY = X - X0, Y - Y0
    x = np.asarray(x0, dtype=float) + c * dX - si * dY
    y = np.asarray(y0, dtype=float) + si * dX + c * dY
    phi = ps + th
    s_b = np.broadcast_to(np.asarray(s, dtype=float), x.shape)
    return Shape(s=s_b, x=x, y=y, phi=phi, kappa=kap, psi=np.asarray(ps))


def force_magnitude(EI, k, Lt):
    """lambda_r = EI sigma^2: magnitude of the end forces."""
    return np.asarray(EI, dtype=float) * sigma(k, Lt) ** 2


def hamiltonian(EI, k, Lt):
    """H* = lambda_r (1 - 2 k^2)."""
    return force_magnitude(EI, k, Lt) * (1.0 - 2.0 * _m(k))


def tip_force(EI, k, s0, Lt, phi0):
    """Force the surface applies on the rod at the tip: +lambda_r (cos psi, sin psi)."""
    lam = force_magnitude(EI, k, Lt)
    ps = psi_from_tip(k, s0, Lt, phi0)
    return lam * np.cos(ps), lam * np.sin(ps)


def bending_energy(EI, k, s0, Lt, s_end, s_start=0.0):
    """0.5 EI int kappa^2 ds over [s_start, s_end] = 2 EI sigma [E(am u) - (1-m) u]."""
    m = _m(k)
    sg = sigma(k, Lt)

    def prim(sv):
        u = sg * (np.asarray(sv, dtype=float) + np.asarray(s0, dtype=float))
        _, _, _, ph = special.ellipj(u, m)
        return ellipe_inc(ph, m) - (1.0 - m) * u

    return 2.0 * np.asarray(EI, dtype=float) * sg * (prim(s_end) - prim(s_start))


def friction_angle(k):
    """Angle between the tip tangent and the force axis at an inflection tip: 2 asin k."""
    return 2.0 * np.arcsin(np.asarray(k, dtype=float))


def inflection_phase(Lt, direction: str):
    """s0 of an inflection tip: L~/4 rolls rightward, 3 L~/4 leftward (DESIGN.md §5)."""
    if direction == "right":
        return 0.25 * np.asarray(Lt, dtype=float)
    if direction == "left":
        return 0.75 * np.asarray(Lt, dtype=float)
    raise ValueError(f"direction must be 'right' or 'left', got {direction!r}")
