"""Geometric refinement: least-squares elastica fit to an observed centreline.

The model of the free strip (s in [0, L_f], s = 0 the tip) is a straight flat
segment of length l ending at the base pose b = (bx, by, b_phi), then the
elastica from b with (k, s0 = p L~, L~ = (L_f - l) / q). Stages I and II have
l = 0 (b is the tip); stage III has the lift-off point as b. Observed points
correspond to the model by normalised arclength (robust to a centreline whose
measured length is a little off). The base is free with a weak prior, so a
slipped tip or a mis-registered frame shows up in the estimate instead of
bending the parameters. The Jacobian is finite differences evaluated in one
broadcast call of the closed form.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import special
from scipy.optimize import least_squares

from planning import elastica

# parameter vector: k, p, q, bx, by, bphi, l
NP = 7
IK, IP, IQ, IBX, IBY, IBF, IL = range(NP)


@dataclass(frozen=True)
class Fit:
    x: np.ndarray          # the 7 parameters
    rms: float             # m, RMS point distance of the fit
    cost: float            # objective including priors
    nfev: int
    start: str             # which candidate it started from

    @property
    def k(self) -> float:
        return float(self.x[IK])

    @property
    def l(self) -> float:
        return float(self.x[IL])

    def Ltilde(self, L_f: float) -> float:
        return (L_f - self.l) / max(float(self.x[IQ]), 1e-9)

    def s0(self, L_f: float) -> float:
        return (float(self.x[IP]) % 1.0) * self.Ltilde(L_f)

    def base(self) -> np.ndarray:
        return self.x[[IBX, IBY, IBF]].copy()


def model_points(X: np.ndarray, s: np.ndarray, L_f: float) -> np.ndarray:
    """Parameter rows X (N, 7) at arclengths s (M,) -> (N, M, 3) of (x, y, phi)."""
    X = np.atleast_2d(np.asarray(X, float))
    s = np.asarray(s, float)[None, :]
    k = X[:, IK:IK + 1]
    l = np.clip(X[:, IL:IL + 1], 0.0, L_f * 0.999)
    q = np.maximum(X[:, IQ:IQ + 1], 1e-4)
    Lt = (L_f - l) / q
    s0 = X[:, IP:IP + 1] * Lt
    bx, by, bf = X[:, IBX:IBX + 1], X[:, IBY:IBY + 1], X[:, IBF:IBF + 1]
    sa = np.maximum(s - l, 0.0)
    ex, ey, ephi = _elastica_fused(k, s0, Lt, sa, bx, by, bf)
    flat = s < l
    back = np.where(flat, s - l, 0.0)   # <= 0: behind the base along its tangent
    x = np.where(flat, bx + back * np.cos(bf), ex)
    y = np.where(flat, by + back * np.sin(bf), ey)
    phi = np.where(flat, bf, ephi)
    return np.stack(np.broadcast_arrays(x, y, phi), axis=-1)


def _elastica_fused(k, s0, Lt, s, x0, y0, phi0):
    """planning.elastica.shape with one ellipj and one E(phi|m) call (the base column s = 0
    rides along): the same closed form, ~2x cheaper inside the least-squares loop."""
    n = np.broadcast_shapes(np.shape(k), np.shape(s0), np.shape(Lt), np.shape(x0))[0]
    sa = np.broadcast_to(s, (n, np.shape(s)[-1]))
    m = np.minimum(np.asarray(k, float) ** 2, elastica.M_MAX)
    sg = 4.0 * special.ellipk(m) / Lt
    u = sg * (np.concatenate([np.zeros((n, 1)), sa], axis=1) + s0)
    sn, cn, _, ph = special.ellipj(u, m)
    X = (2.0 * elastica.ellipe_inc(ph, m) - u) / sg
    Y = 2.0 * k * cn / sg
    th = -2.0 * np.arcsin(np.clip(k * sn, -1.0, 1.0))
    ps = phi0 - th[:, :1]
    c, si = np.cos(ps), np.sin(ps)
    dX, dY = X[:, 1:] - X[:, :1], Y[:, 1:] - Y[:, :1]
    return x0 + c * dX - si * dY, y0 + si * dX + c * dY, ps + th[:, 1:]


@dataclass(frozen=True)
class Problem:
    """What the fit needs besides the starting point."""

    obs: np.ndarray        # (M, 2) observed points, tip first, metres
    s: np.ndarray          # (M,) their arclengths in [0, L_f]
    L_f: float
    base_prior: np.ndarray  # (3,) planned base
    sigma_xy: float = 0.02  # m, weak prior on the base position (x)
    sigma_phi: float = 0.5  # rad
    sigma_y: float | None = None  # m, base height prior (stages II/III: on the tray); None = sigma_xy
    sigma_pt: float = 0.001  # m, point scale of the residuals
    sigma_p: float | None = 0.02  # prior pulling s0/L~ to the nearest inflection (None: off)
    gripper: np.ndarray | None = None  # (2,) where the robot holds the strip's end s = L_f
    sigma_g: float = 0.0015  # m: the TCP is known to a few mm (kinematics, grasp offset)
    free_l: bool = False    # stage III: the flat length is a parameter
    l_prior: float = 0.0
    sigma_l: float = 0.05
    # 1/m: the strip's natural (rest) curvature in the plane (kappa = dphi/ds, s = 0 at the tip;
    # cell/curl.py measures it at LOAD). With a uniform one the equilibrium is the same elastica
    # (M = EI (kappa - kappa0)), only a free or pinned tip's zero moment means kappa = kappa0 there,
    # not 0: sigma_p then pulls s0/L~ to the phase where the model's tip has that curvature. The
    # lift-off point (free_l) keeps kappa = 0: the flat part's curvature is continuous into it
    kappa0: float = 0.0


def _free_index(pb: Problem) -> np.ndarray:
    idx = [IK, IP, IQ, IBX, IBY, IBF]
    if pb.free_l:
        idx.append(IL)
    return np.array(idx)


def _residuals_batch(pb: Problem, X: np.ndarray) -> np.ndarray:
    s = pb.s if pb.gripper is None else np.append(pb.s, pb.L_f)
    allp = model_points(X, s, pb.L_f)[..., :2]
    pts = allp[:, : len(pb.s)]
    r_pts = ((pts - pb.obs[None]) / pb.sigma_pt).reshape(len(X), -1)
    d = X[:, [IBX, IBY, IBF]] - pb.base_prior[None]
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    sy = pb.sigma_xy if pb.sigma_y is None else pb.sigma_y
    r_pr = d / np.array([pb.sigma_xy, sy, pb.sigma_phi])
    r_l = ((X[:, IL] - pb.l_prior) / pb.sigma_l)[:, None]
    parts = [r_pts, r_pr, r_l]
    if pb.gripper is not None:
        # the fingers often hide the strip's last centimetres; the robot says where that end is
        parts.append((allp[:, -1] - pb.gripper[None]) / pb.sigma_g)
    if pb.sigma_p is not None:
        # the tip (free or pinned) and the lift-off point carry no moment: kappa = 0 there,
        # i.e. s0/L~ = 1/4 or 3/4; a soft pull, so a real strip that is no exact elastica still fits
        if pb.kappa0 == 0.0 or pb.free_l:
            dp = (X[:, IP] - 0.25 + 0.25) % 0.5 - 0.25
        else:
            dp = tip_phase_offset(X, pb.L_f, pb.kappa0)
        parts.append((dp / pb.sigma_p)[:, None])
    return np.concatenate(parts, axis=1)


def tip_phase_offset(X: np.ndarray, L_f: float, kappa0: float) -> np.ndarray:
    """Rows X (N, 7) -> s0/L~ less the nearest phase (mod 1) at which the model's tip (s = 0) has
    curvature ``kappa0``. The elastica's curvature is kappa(s) = -2 k sg cn(sg (s + s0) | k^2),
    sg = 4 K / L~, so the tip's is kappa0 where cn(4 K p) = -kappa0 L~ / (8 k K): p = F(acos c) / 4K
    or 1 - that (1/4 and 3/4 for kappa0 = 0). Where |c| > 1 no phase reaches it (a strip bent less
    than its own curl): the tip's curvature is largest at p = 0 or 1/2, the nearer of those."""
    X = np.atleast_2d(np.asarray(X, float))
    k = np.clip(X[:, IK], 1e-9, None)
    l = np.clip(X[:, IL], 0.0, L_f * 0.999)
    Lt = (L_f - l) / np.maximum(X[:, IQ], 1e-4)
    m = np.minimum(k ** 2, elastica.M_MAX)
    K = special.ellipk(m)
    c = np.clip(-float(kappa0) * Lt / (8.0 * k * K), -1.0, 1.0)
    a = special.ellipkinc(np.arccos(c), m) / (4.0 * K)
    p = X[:, IP]
    d1 = (p - a + 0.5) % 1.0 - 0.5
    d2 = (p - (1.0 - a) + 0.5) % 1.0 - 0.5
    return np.where(np.abs(d1) <= np.abs(d2), d1, d2)


def tip_curvature(X: np.ndarray, L_f: float) -> np.ndarray:
    """Rows X (N, 7) -> the model's curvature at s = 0 (1/m; the tip where l = 0)."""
    X = np.atleast_2d(np.asarray(X, float))
    k = X[:, IK]
    l = np.clip(X[:, IL], 0.0, L_f * 0.999)
    Lt = (L_f - l) / np.maximum(X[:, IQ], 1e-4)
    m = np.minimum(k ** 2, elastica.M_MAX)
    sg = 4.0 * special.ellipk(m) / Lt
    _, cn, _, _ = special.ellipj(sg * X[:, IP] * Lt, m)
    return -2.0 * k * sg * cn


def fit(pb: Problem, x0: np.ndarray, start: str = "", max_nfev: int = 40) -> Fit:
    """Polish one candidate; returns the fit with its RMS point distance."""
    idx = _free_index(pb)
    full = np.asarray(x0, float).copy()
    lo = np.full(NP, -np.inf)
    hi = np.full(NP, np.inf)
    lo[IK], hi[IK] = 0.0, 0.98
    lo[IP], hi[IP] = -1.0, 2.0
    lo[IQ], hi[IQ] = 0.1, 1.2     # L~ <= 10 arc lengths: a flatter arc is a smaller k, not a longer period
    lo[IL], hi[IL] = 0.0, 0.95 * pb.L_f
    full = np.clip(full, lo + 1e-9, hi - 1e-9)
    steps = np.array([1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-4, 1e-5])[idx]

    # one batched call of the closed form gives the residuals and their finite differences: a call
    # costs little more for 8 rows than for 1, and trf asks the Jacobian only at the point it just
    # evaluated (the accepted step), so jac reads it from there (each element is computed by the
    # same elementwise code as a separate call would: the fit is bit-identical, ~30 % fewer calls)
    last: dict = {}

    def batch(z):
        X = np.repeat(full[None], len(idx) + 1, axis=0)
        X[:, idx] = z
        X[np.arange(1, len(idx) + 1), idx] += steps
        R = _residuals_batch(pb, X)
        last["z"], last["R"] = np.array(z, float), R
        return R

    def fun(z):
        return batch(z)[0].copy()

    def jac(z):
        R = last["R"] if "z" in last and np.array_equal(last["z"], z) else batch(z)
        return ((R[1:] - R[0]) / steps[:, None]).T

    # tolerances 1e-6: the same fits as 1e-8 to well under a micrometre (bench frames), ~15 % fewer evaluations
    res = least_squares(fun, full[idx], jac=jac, bounds=(lo[idx], hi[idx]), method="trf",
                        x_scale="jac", max_nfev=max_nfev, xtol=1e-6, ftol=1e-6)
    X = full.copy()
    X[idx] = res.x
    pts = model_points(X[None], pb.s, pb.L_f)[0, :, :2]
    rms = float(np.sqrt(np.mean(np.sum((pts - pb.obs) ** 2, axis=1))))
    return Fit(x=X, rms=rms, cost=float(res.cost), nfev=int(res.nfev), start=start)


def initial_rms(pb: Problem, X: np.ndarray) -> np.ndarray:
    """RMS point distance of candidate rows X (N, 7) before refinement."""
    pts = model_points(X, pb.s, pb.L_f)[..., :2]
    return np.sqrt(np.mean(np.sum((pts - pb.obs[None]) ** 2, axis=-1), axis=-1))


def best_fit(pb: Problem, candidates: dict[str, np.ndarray], n_polish: int = 3, max_nfev: int = 40,
             good_rms: float = 0.0, skip_factor: float = 3.0) -> Fit:
    """Rank candidates by their unrefined RMS and polish them in that order, stopping early
    once a fit explains the points to ``good_rms``, or when the next candidate starts
    ``skip_factor`` times farther from the points than a polished fit ended (on 1 312 protocol
    and live frames that never changed the result, and it halves the cost of the frames no
    candidate explains); return the lowest cost."""
    names = list(candidates)
    X = np.array([candidates[n] for n in names], float)
    r0 = initial_rms(pb, X)
    fits = []
    for i in np.argsort(r0)[:n_polish]:
        if fits and r0[i] > skip_factor * min(f.rms for f in fits):
            break
        fits.append(fit(pb, X[i], names[i], max_nfev))
        if fits[-1].rms <= good_rms:
            break
    return min(fits, key=lambda f: f.cost)
