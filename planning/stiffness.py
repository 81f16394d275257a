"""Bending stiffness (and natural curl) of the held strip from how it sags.

The cell turns the gripper so the held strip sticks out sideways as a cantilever, once
pointing along +x of the placement plane and once, after a wrist yaw of pi, along -x, and the
camera sees its centreline. Under its own weight w (N/m, from the profile's density and
cross-section, or a weighed strip) the sag is set by the bending length (EI / w)^(1/3), and a
natural curl bends the two views in opposite senses of the plane while gravity bends both
down, so one fit of (log EI, curl) to both views separates them.

The model is ``planning.heavy.hanging`` (the heavy, naturally curved Kirchhoff rod): nothing
here is tuned to the simulated strip that judges it in the tests. The uncertainty is the
Gauss-Newton covariance of the fit scaled by the residual (1 sigma, relative in EI).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from planning import heavy as hv


@dataclass(frozen=True)
class SagView:
    """One observation: the clamp pose (x, y, phi at the finger exit, plane frame; phi the
    strip's tangent there, pointing from the tip to the fingers) and the observed centreline
    points (N, 2) in the plane (any order, any spacing). ``mirrored``: the wrist turned by pi
    for this view, so the plane sees the material's curl with the opposite sign."""

    clamp: tuple[float, float, float]
    points: np.ndarray
    mirrored: bool = False


@dataclass(frozen=True)
class StiffnessFit:
    EI: float                  # N m^2
    EI_rel_sigma: float        # 1 sigma, relative
    curl: float                # rad over the strip's length (ModelError.rest_curvature's meaning)
    curl_sigma: float          # rad
    rms: float                 # m, point-to-model distance
    load_ratio: float          # w L_f^3 / EI at the fit
    n_points: int

    # above this load ratio the strip hangs almost straight down a few mm past the fingers and
    # its curl hardly shows (measured against the rod: the curl came out with the wrong sign at
    # ~200 while EI stayed within 3 %); the planner must then treat the curl as unknown
    CURL_RESOLVED_BELOW = 50.0

    @property
    def curl_resolved(self) -> bool:
        return self.load_ratio < self.CURL_RESOLVED_BELOW

    def to_dict(self) -> dict:
        return {"EI": self.EI, "EI_rel_sigma": self.EI_rel_sigma, "curl": self.curl,
                "curl_sigma": self.curl_sigma, "rms_m": self.rms, "load_ratio": self.load_ratio,
                "n_points": self.n_points, "curl_resolved": self.curl_resolved}


def _dist_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of each point to the polyline (M, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    ap = points[:, None, :] - a[None]
    t = np.clip(np.sum(ap * ab[None], axis=2) / L2[None], 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None, :] - proj, axis=2), axis=1)


def model_centreline(clamp, *, EI: float, w: float, L_f: float, length: float, curl: float = 0.0,
                     n: int = 80) -> np.ndarray:
    """(n+1, 2) centreline of the free part hanging from ``clamp`` as the heavy curved rod."""
    k0 = curl / length
    arc = hv.hanging(clamp, EI=EI, w=w, L_f=L_f, kappa0=(lambda s: np.full_like(s, k0)) if curl else None, n=n)
    return np.c_[arc.x, arc.y]


def _from_clamp(clamp: np.ndarray, m_c: np.ndarray, k0: np.ndarray, *, EI: float, w: float, L_f: float,
                n: int) -> np.ndarray:
    """Integrate the hanging heavy rod from the clamp (s = L_f) toward the tip, batched over views.

    A free tip carries no force, so the internal force is the weight below, w s y_hat, known
    everywhere; the one unknown at the clamp is its moment ``m_c`` (the tip's zero moment is a
    residual of the fit). From the clamp the shape is well conditioned however soft the strip:
    from the tip, a meat-soft strip's clamp angle is exponentially sensitive to the tip angle.
    Returns (views, n+1, 4): x, y, phi, m from the clamp (index 0) to the tip (index n)."""
    h = -L_f / n
    st = np.stack([clamp[:, 0], clamp[:, 1], clamp[:, 2], m_c], -1).astype(float)
    out = np.empty((len(clamp), n + 1, 4))
    out[:, 0] = st

    def f(sv, y):
        c, sn = np.cos(y[:, 2]), np.sin(y[:, 2])
        return np.stack([c, sn, y[:, 3] / EI + k0, -w * sv * c], -1)

    sv = L_f
    for i in range(n):
        a = f(sv, st)
        b = f(sv + h / 2, st + h / 2 * a)
        c = f(sv + h / 2, st + h / 2 * b)
        d = f(sv + h, st + h * c)
        st = st + h / 6 * (a + 2 * b + 2 * c + d)
        sv += h
        out[:, i + 1] = st
    return out


def fit_stiffness(views: list[SagView], *, w: float, L_f: float, length: float,
                  fit_curl: bool = True, n: int = 60) -> StiffnessFit:
    """Least squares of (log EI, curl, and each view's clamp moment) so the heavy curved rod,
    hung from each view's clamp, explains that view's points and ends in a moment-free tip.

    One batched initial value problem per evaluation (``_from_clamp``), no inner shooting."""
    if not views:
        raise ValueError("fit_stiffness: no views")
    pts = [np.asarray(v.points, dtype=float).reshape(-1, 2) for v in views]
    npts = int(sum(len(p) for p in pts))
    if npts < 8:
        raise ValueError(f"fit_stiffness: {npts} points, need at least 8")
    nv = len(views)
    sign = np.array([-1.0 if v.mirrored else 1.0 for v in views])
    clamp = np.array([v.clamp for v in views], dtype=float)
    wm = 0.01          # m of point residual per unit of tip moment m(0) L_f / EI (a tip curvature)

    def resid(z):
        EI = math.exp(z[0])
        k0 = sign * (z[1] if fit_curl else 0.0) / length
        # the clamp moment in units of the weight's moment about the clamp, w L_f^2 / 2
        out = _from_clamp(clamp, z[2:] * w * L_f ** 2 / 2, k0, EI=EI, w=w, L_f=L_f, n=n)
        r = [_dist_to_polyline(p, out[i, :, :2]) for i, p in enumerate(pts)]
        return np.concatenate(r + [wm * out[:, -1, 3] * L_f / EI])

    # coarse scan of log EI (the clamp carrying the whole weight's moment, the stiff limit's
    # value, signed by the side the strip sticks out), then a start with the curl of either
    # sign: the lower cost wins
    m_side = -np.cos(clamp[:, 2])
    grid = np.log(np.geomspace(1e-5, 1.0, 16))
    costs = [float(np.sum(resid(np.r_[g, 0.0, m_side]) ** 2)) for g in grid]
    lo = np.r_[math.log(1e-6), -3.0, np.full(nv, -10.0)]
    hi = np.r_[math.log(10.0), 3.0, np.full(nv, 10.0)]
    sol = None
    g = grid[int(np.argmin(costs))]
    for c0 in ((-0.1, 0.1) if fit_curl else (0.0,)):
        cand = least_squares(resid, np.r_[g, c0, m_side], bounds=(lo, hi), x_scale=np.r_[1.0, 0.1, np.full(nv, 0.1)],
                             max_nfev=40)
        if sol is None or cand.cost < sol.cost:
            sol = cand
    if sol.status == 0:                    # the better start, on to convergence
        sol = least_squares(resid, sol.x, bounds=(lo, hi), x_scale=np.r_[1.0, 0.1, np.full(nv, 0.1)], max_nfev=400)
    r = sol.fun
    npar = len(sol.x) - (0 if fit_curl else 1)
    dof = max(1, len(r) - npar)
    s2 = float(r @ r) / dof
    J = sol.jac if fit_curl else np.delete(sol.jac, 1, axis=1)
    cov = np.linalg.pinv(J.T @ J) * s2
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    EI = math.exp(sol.x[0])
    return StiffnessFit(EI=EI, EI_rel_sigma=float(sig[0]), curl=float(sol.x[1]) if fit_curl else 0.0,
                        curl_sigma=float(sig[1]) if fit_curl else 0.0,
                        rms=math.sqrt(float(np.mean(r[:-nv] ** 2))),
                        load_ratio=w * L_f ** 3 / EI, n_points=npts)


def measuring_poses(x: float, y: float) -> list[tuple[tuple[float, float, float], bool]]:
    """The two measuring poses (clamp, mirrored): the strip sticking out along -x (clamp tangent
    0: from the tip toward the fingers is +x) and, after a wrist yaw of pi, along +x (tangent
    pi); the second view sees the material mirrored."""
    return [((x, y, 0.0), False), ((x, y, math.pi), True)]
