"""Bending stiffness (and natural curl) of the held strip from how it sags.

The cell turns the gripper so the held strip sticks out sideways as a cantilever, once
pointing along +x of the placement plane and once, after a wrist yaw of pi, along -x, and the
camera sees its centreline. Under its own weight w (N/m, from the profile's density and
cross-section, or a weighed strip) the sag is set by the bending length (EI / w)^(1/3), and a
natural curl bends the two views in opposite senses of the plane while gravity bends both
down, so one fit of (log EI, curl) to both views separates them.

The model is ``planning.heavy.hanging`` (the heavy, naturally curved Kirchhoff rod): nothing
here is tuned to the simulated strip that judges it in the tests. The uncertainty (1 sigma,
relative in EI) is a block jackknife over the frames plus the clamp pose's doubt (``fit_stiffness``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares



@dataclass(frozen=True)
class SagView:
    """One observation: the clamp pose (x, y, phi at the finger exit, plane frame; phi the
    strip's tangent there, pointing from the tip to the fingers) and the observed centreline
    points (N, 2) in the plane (any order, any spacing). ``mirrored``: the wrist turned by pi
    for this view, so the plane sees the material's curl with the opposite sign."""

    clamp: tuple[float, float, float]
    points: np.ndarray
    mirrored: bool = False
    frame: np.ndarray | None = None   # (N,) the frame each point came from (the jackknife's blocks)


@dataclass(frozen=True)
class StiffnessFit:
    EI: float                  # N m^2
    EI_rel_sigma: float        # 1 sigma, relative
    curl: float                # rad over the strip's length (ModelError.rest_curvature's meaning)
    curl_sigma: float          # rad
    rms: float                 # m, point-to-model distance
    load_ratio: float          # w L_f^3 / EI at the fit
    n_points: int
    EI_sigma_frames: float = 0.0   # relative: the scatter between frames (block jackknife)
    EI_sigma_clamp: float = 0.0    # relative: the clamp pose's doubt carried through the fit
    rms_robust: float = 0.0        # m, 1.4826 x the median point distance (what most points see)
    n_blocks: int = 0              # jackknife blocks (frames, or stretches of a view)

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
                "n_points": self.n_points, "curl_resolved": self.curl_resolved,
                "EI_sigma_frames": self.EI_sigma_frames, "EI_sigma_clamp": self.EI_sigma_clamp,
                "rms_robust_m": self.rms_robust, "n_blocks": self.n_blocks}


def _dist_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of each point to the polyline (M, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    ap = points[:, None, :] - a[None]
    t = np.clip(np.sum(ap * ab[None], axis=2) / L2[None], 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None, :] - proj, axis=2), axis=1)


def hang(phi_c: float, k0: float, *, EI: float, w: float, L_f: float, n: int = 120,
         warm: np.ndarray | None = None, tol: float = 1e-10, max_iter: int = 40) -> tuple[np.ndarray, bool]:
    """The heavy, naturally curved cantilever's tangent angle phi(s) at n+1 nodes s_i = i L_f / n
    (s = 0 the free tip, phi toward the fingers), clamped at angle ``phi_c``: damped Newton on the
    trapezoidal collocation of

        phi' = mu + k0,  mu' = -(w / EI) s cos(phi),  mu(0) = 0 (free tip),  phi(L_f) = phi_c

    (mu = m / EI; the internal force is the weight below s, known since the tip is free). Both
    ends at once: shooting from either end is exponentially ill-conditioned for a meat-soft strip
    (a tensioned rod's boundary layer, e^10 over the free length at EI 1e-4), collocation is not.
    ``warm``: a previous solution (2 (n+1),) to start from (continuation in EI or the curl);
    without it a straight strip at phi_c. Returns (phi, mu) stacked and whether it converged."""
    from scipy.linalg import solve_banded
    h = L_f / n
    sv = np.arange(n + 1) * h
    c = w / EI
    N1 = n + 1
    u = np.r_[np.full(N1, phi_c), np.zeros(N1)] if warm is None else np.array(warm, dtype=float)

    def F(u):
        ph, mu = u[:N1], u[N1:]
        cs = sv * np.cos(ph)
        return np.r_[mu[0], ph[-1] - phi_c,
                     ph[1:] - ph[:-1] - 0.5 * h * (mu[1:] + mu[:-1]) - h * k0,
                     mu[1:] - mu[:-1] + 0.5 * h * c * (cs[1:] + cs[:-1])]

    # the Newton system in banded form: unknowns interleaved (phi_0, mu_0, phi_1, ...), equations
    # (mu_0 = 0, then each interval's two, then the clamp's), so every row spans 2 below to 2 above
    # the diagonal (a small dense solve is slow where BLAS threads fight over a loaded host)
    i = np.arange(n)
    perm_eq = np.r_[0, np.c_[2 + i, 2 + n + i].ravel(), 1]        # banded row r <- F index
    ab = np.zeros((5, 2 * N1))

    def put(r, col, v):
        ab[2 + r - col, col] = v

    put(0, 1, 1.0)
    put(2 * N1 - 1, 2 * n, 1.0)
    rA, rB = 1 + 2 * i, 2 + 2 * i
    put(rA, 2 * i, -1.0)
    put(rA, 2 * i + 2, 1.0)
    put(rA, 2 * i + 1, -0.5 * h)
    put(rA, 2 * i + 3, -0.5 * h)
    put(rB, 2 * i + 1, -1.0)
    put(rB, 2 * i + 3, 1.0)
    f = F(u)
    nf = float(np.max(np.abs(f)))
    for _ in range(max_iter):
        if nf < tol:
            return u, True
        ds = -0.5 * h * c * sv * np.sin(u[:N1])
        put(rB, 2 * i, ds[:-1])
        put(rB, 2 * i + 2, ds[1:])
        st = solve_banded((2, 2), ab, -f[perm_eq])
        step = np.r_[st[0::2], st[1::2]]
        a = 1.0
        while a > 1e-4:
            un = u + a * step
            fn = F(un)
            nn = float(np.max(np.abs(fn)))
            if nn < nf:
                break
            a *= 0.5
        if nn >= nf:
            break                          # no descent left: as converged as it gets
        u, f, nf = un, fn, nn
    return u, nf < 1e-7


def hang_xy(clamp, phi: np.ndarray, L_f: float) -> np.ndarray:
    """(n+1, 2) centreline from the tip to the clamp for the angles ``phi`` (``hang``)."""
    n = len(phi) - 1
    h = L_f / n
    c, sn = np.cos(phi), np.sin(phi)
    # positions from the clamp back toward the tip, trapezoidal in s
    dx = np.r_[0.0, np.cumsum(0.5 * h * (c[1:] + c[:-1]))]
    dy = np.r_[0.0, np.cumsum(0.5 * h * (sn[1:] + sn[:-1]))]
    return np.c_[clamp[0] - (dx[-1] - dx), clamp[1] - (dy[-1] - dy)]


def _continued(phi_c: float, k0: float, *, EI: float, w: float, L_f: float, n: int) -> np.ndarray:
    """``hang`` from the straight strip by continuation in the weight (a quarter more a step from
    a load ratio of 0.1): a soft strip lands on the branch its rest shape bends down into."""
    lr = w * L_f ** 3 / EI
    u, ok = hang(phi_c, k0, EI=EI, w=min(w, 0.1 * EI / L_f ** 3), L_f=L_f, n=n)
    if lr > 0.1:
        for wi in np.geomspace(0.1 * EI / L_f ** 3, w, math.ceil(math.log(lr / 0.1) / math.log(1.25)) + 1)[1:]:
            u, ok = hang(phi_c, k0, EI=EI, w=float(wi), L_f=L_f, n=n, warm=u)
    return u


def model_centreline(clamp, *, EI: float, w: float, L_f: float, length: float, curl: float = 0.0,
                     n: int = 120) -> np.ndarray:
    """(n+1, 2) centreline of the free part hanging from ``clamp`` as the heavy curved rod."""
    u = _continued(float(clamp[2]), curl / length, EI=EI, w=w, L_f=L_f, n=n)
    return hang_xy(clamp, u[: n + 1], L_f)


FIT_SCALE = 5e-4       # m: residuals beyond this count less and less (soft L1): a stray piece of
                       # look-alike clutter in one frame must not pull the rod (it made a 14 mm rms fit)
MAX_POINTS = 600       # per view, after thinning evenly over the frames (neighbouring centreline
                       # pixels carry the same error; more points only cost time)
JACK_CHUNKS = 8        # blocks per view for the jackknife when the points carry no frame labels


def _blocks(views: list[SagView], pts: list[np.ndarray]) -> np.ndarray:
    """Block label per point for the jackknife: (view, frame) where the views label their frames
    and hold at least 3, else contiguous chunks of each view's points."""
    lab, base = [], 0
    for v, p in zip(views, pts):
        f = None if v.frame is None else np.asarray(v.frame).reshape(-1)
        if f is not None and len(f) == len(p) and len(np.unique(f)) >= 3:
            _, b = np.unique(f, return_inverse=True)
        else:
            b = np.minimum((np.arange(len(p)) * JACK_CHUNKS) // max(len(p), 1), JACK_CHUNKS - 1)
        lab.append(b + base)
        base = int(lab[-1].max()) + 1 if len(p) else base
    return np.concatenate(lab)


def fit_stiffness(views: list[SagView], *, w: float, L_f: float, length: float,
                  fit_curl: bool = True, n: int = 120, f_scale: float = FIT_SCALE,
                  clamp_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0),
                  max_points: int = MAX_POINTS) -> StiffnessFit:
    """Robust least squares of (log EI, curl) so the heavy curved rod, hung from each view's
    clamp (``hang``: the equilibrium, both ends at once), explains that view's points.

    The uncertainty (``EI_rel_sigma``, 1 sigma relative) is two parts in quadrature: the scatter
    between frames, a linearised delete-one-block jackknife with the frames as blocks (the points
    of one frame share their error along the strip, so they are not independent samples; the
    frames of a still strip are, up to what they share), and what they share, the clamp pose's own
    doubt ``clamp_sigma`` (x, y in m, phi in rad, per view) carried through the fit's linearisation.
    """
    if not views:
        raise ValueError("fit_stiffness: no views")
    pts = [np.asarray(v.points, dtype=float).reshape(-1, 2) for v in views]
    npts = int(sum(len(p) for p in pts))
    if npts < 8:
        raise ValueError(f"fit_stiffness: {npts} points, need at least 8")
    # thin evenly (the points come frame after frame, so a stride keeps every frame)
    thin = []
    for v, p in zip(views, pts):
        k = max(1, math.ceil(len(p) / max_points))
        f = None if v.frame is None or len(np.asarray(v.frame).reshape(-1)) != len(p) else np.asarray(v.frame)[::k]
        thin.append(SagView(clamp=v.clamp, points=p[::k], mirrored=v.mirrored, frame=f))
    views = thin
    pts = [v.points for v in views]
    nv = len(views)
    sign = np.array([-1.0 if v.mirrored else 1.0 for v in views])
    clamp0 = np.array([v.clamp for v in views], dtype=float)
    warm: list = [None] * nv          # each view's last equilibrium: the next solve starts there

    def resid(z, clamp=clamp0):
        EI = math.exp(z[0])
        r = []
        for i, p in enumerate(pts):
            k0 = sign[i] * (z[1] if fit_curl else 0.0) / length
            u, ok = hang(float(clamp[i, 2]), k0, EI=EI, w=w, L_f=L_f, n=n, warm=warm[i])
            if not ok:                                    # a long step: from the straight strip up
                u = _continued(float(clamp[i, 2]), k0, EI=EI, w=w, L_f=L_f, n=n)
            warm[i] = u
            r.append(_dist_to_polyline(p, hang_xy(clamp[i], u[: n + 1], L_f)))
        return np.concatenate(r)

    def rcost(r):
        return float(np.sum(2.0 * (np.sqrt(1.0 + (r / f_scale) ** 2) - 1.0)))

    # coarse scan of (log EI, curl), EI from stiff to soft (each solve continued from the last),
    # then the least squares from the best: a stiff strip's curl can lift it more than its weight
    # bends it, so a scan at curl 0 alone would take it for stiffer than anything on the grid
    grid = np.log(np.geomspace(3.0, 1e-5, 13))
    curls = (0.0, -0.15, 0.15, -0.4, 0.4) if fit_curl else (0.0,)
    best = (math.inf, None, None)
    for g in grid:
        w0 = list(warm)
        for cu in curls:
            warm[:] = w0
            c = rcost(resid(np.r_[g, cu]))
            if cu == 0.0:
                w_next = list(warm)
            if c < best[0]:
                best = (c, np.r_[g, cu], list(warm))
        warm[:] = w_next
    lo = np.r_[math.log(1e-6), -3.0]
    hi = np.r_[math.log(10.0), 3.0]
    xs = np.r_[1.0, 0.1]
    opts = dict(bounds=(lo, hi), x_scale=xs, loss="soft_l1", f_scale=f_scale, diff_step=1e-6)
    warm[:] = best[2]
    sol = least_squares(resid, best[1], max_nfev=60, **opts)
    if sol.status == 0:                    # the better start, on to convergence
        sol = least_squares(resid, sol.x, max_nfev=200, **opts)
    z = sol.x
    r = resid(z)
    npt = len(r)
    # the robust fit's Gauss-Newton system: J (forward differences) with the soft-L1 weights
    free = [0] + ([1] if fit_curl else [])
    J = np.empty((len(r), len(free)))
    for c, i in enumerate(free):
        h = 1e-5 * xs[i]
        J[:, c] = (resid(z + h * np.eye(len(z))[i]) - r) / h
        resid(z)                           # the warm starts back at the solution
    wt = np.ones(len(r))
    wt[:npt] = 1.0 / np.sqrt(1.0 + (r[:npt] / f_scale) ** 2)
    H = J.T @ (wt[:, None] * J)
    Hi = np.linalg.pinv(H)
    # frames: delete-one-block jackknife, linearised (the block's pull on the solution)
    lab = _blocks(views, pts)
    B = int(lab.max()) + 1
    dz = []
    for b in range(B):
        sel = np.flatnonzero(lab == b)
        if not len(sel):
            continue
        Jb = J[sel]
        Hb = H - Jb.T @ (wt[sel, None] * Jb)
        dz.append(np.linalg.pinv(Hb) @ (Jb.T @ (wt[sel] * r[sel])))
    dz = np.array(dz)
    var_jack = (len(dz) - 1) / len(dz) * np.sum((dz - dz.mean(0)) ** 2, axis=0) if len(dz) > 1 else np.zeros(len(free))
    # the clamp's doubt: each view's clamp x, y, phi moved by its sigma, the solution's response
    var_clamp = np.zeros(len(free))
    for v in range(nv):
        for j, sj in enumerate(clamp_sigma):
            if sj <= 0.0:
                continue
            c = clamp0.copy()
            c[v, j] += sj
            dr = resid(z, c) - r
            resid(z)
            var_clamp += (Hi @ (J.T @ (wt * dr))) ** 2
    sig = np.sqrt(np.maximum(var_jack + var_clamp, 0.0))
    EI = math.exp(z[0])
    return StiffnessFit(EI=EI, EI_rel_sigma=float(sig[0]), curl=float(z[1]) if fit_curl else 0.0,
                        curl_sigma=float(sig[1]) if fit_curl else 0.0,
                        rms=math.sqrt(float(np.mean(r[:npt] ** 2))),
                        load_ratio=w * L_f ** 3 / EI, n_points=npts,
                        EI_sigma_frames=float(math.sqrt(max(var_jack[0], 0.0))),
                        EI_sigma_clamp=float(math.sqrt(max(var_clamp[0], 0.0))),
                        rms_robust=float(np.median(r[:npt])) * 1.4826, n_blocks=len(dz))


def measuring_poses(x: float, y: float) -> list[tuple[tuple[float, float, float], bool]]:
    """The two measuring poses (clamp, mirrored): the strip sticking out along -x (clamp tangent
    0: from the tip toward the fingers is +x) and, after a wrist yaw of pi, along +x (tangent
    pi); the second view sees the material mirrored."""
    return [((x, y, 0.0), False), ((x, y, math.pi), True)]
