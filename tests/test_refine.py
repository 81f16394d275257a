"""vision.refine.fit's batched residuals/Jacobian and medial_axis's vectorised boundary walk give
bit for bit what the one-call-each forms give (they exist to be cheaper, not different)."""
import numpy as np
from scipy.optimize import least_squares

from vision import medial_axis, refine


def _problem(seed: int, free_l: bool):
    rng = np.random.default_rng(seed)
    L = 0.2
    x_true = np.array([rng.uniform(0.3, 0.9), 0.25 + rng.normal(0, 0.03), rng.uniform(0.5, 0.9),
                       0.0, 0.0, rng.uniform(-0.2, 0.2), rng.uniform(0.02, 0.06) if free_l else 0.0])
    s = np.linspace(0.0, L, 24)
    obs = refine.model_points(x_true[None], s, L)[0, :, :2] + rng.normal(0, 3e-4, (24, 2))
    grip = refine.model_points(x_true[None], np.array([L]), L)[0, 0, :2]
    pb = refine.Problem(obs=obs, s=s, L_f=L, base_prior=x_true[[3, 4, 5]], sigma_y=0.001, free_l=free_l,
                        l_prior=x_true[6], gripper=grip)
    x0 = x_true + np.array([0.05, 0.02, -0.05, 0.002, 0.001, 0.05, 0.0])
    return pb, x0


def _separate_calls_fit(pb, x0, max_nfev):
    """refine.fit as written before the batching: fun and jac each their own closed-form call."""
    idx = refine._free_index(pb)
    full = np.asarray(x0, float).copy()
    lo, hi = np.full(refine.NP, -np.inf), np.full(refine.NP, np.inf)
    lo[refine.IK], hi[refine.IK] = 0.0, 0.98
    lo[refine.IP], hi[refine.IP] = -1.0, 2.0
    lo[refine.IQ], hi[refine.IQ] = 0.1, 1.2
    lo[refine.IL], hi[refine.IL] = 0.0, 0.95 * pb.L_f
    full = np.clip(full, lo + 1e-9, hi - 1e-9)
    steps = np.array([1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-4, 1e-5])[idx]

    def fun(z):
        X = full.copy()
        X[idx] = z
        return refine._residuals_batch(pb, X[None])[0]

    def jac(z):
        X = np.repeat(full[None], len(idx) + 1, axis=0)
        X[:, idx] = z
        X[np.arange(1, len(idx) + 1), idx] += steps
        R = refine._residuals_batch(pb, X)
        return ((R[1:] - R[0]) / steps[:, None]).T

    res = least_squares(fun, full[idx], jac=jac, bounds=(lo[idx], hi[idx]), method="trf", x_scale="jac",
                        max_nfev=max_nfev, xtol=1e-6, ftol=1e-6)
    X = full.copy()
    X[idx] = res.x
    return X, float(res.cost), int(res.nfev)


def test_the_batched_fit_is_the_separate_calls_fit_bit_for_bit():
    for seed in range(6):
        for free_l in (False, True):
            pb, x0 = _problem(seed, free_l)
            for nfev in (3, 12):
                f = refine.fit(pb, x0, "t", nfev)
                X, cost, n = _separate_calls_fit(pb, x0, nfev)
                assert np.array_equal(f.x, X) and f.cost == cost and f.nfev == n, (seed, free_l, nfev)


def _walk_step_by_step(pts, mask, max_px, fit_px, max_deg=2):
    """medial_axis._extend_to_boundary's walk one half-pixel step at a time (its former loop)."""
    rev = pts[::-1]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(rev, axis=0).T))])
    n = max(4, int(np.searchsorted(s, min(fit_px, s[-1]))) + 1)
    if len(rev) < 4:
        return pts
    sw, w = s[:n], rev[:n]
    deg = min(max_deg, 2 if n >= 8 else 1)
    cu, cv = np.polyfit(sw, w[:, 0], deg), np.polyfit(sw, w[:, 1], deg)
    H, W = mask.shape
    out, d = [], 0.5
    while d <= max_px:
        u, v = np.polyval(cu, -d), np.polyval(cv, -d)
        iu, iv = int(round(u)), int(round(v))
        if not (0 <= iv < H and 0 <= iu < W) or not mask[iv, iu]:
            break
        out.append((u, v))
        d += 0.5
    if not out:
        return pts
    return np.vstack([pts[:-1], [[np.polyval(cu, 0.0), np.polyval(cv, 0.0)]], out])


def test_the_vectorised_boundary_walk_is_the_step_by_step_walk():
    import cv2

    rng = np.random.default_rng(0)
    for k in range(40):
        mask = np.zeros((60, 90), np.uint8)
        t = np.linspace(0, 1, 50)
        a, b = rng.uniform(-20, 20, 2)
        line = np.stack([10 + 70 * t, 30 + a * t * (1 - t) + b * (t - 0.5) * 0.3], axis=1)
        cv2.polylines(mask, [np.round(line).astype(np.int32).reshape(-1, 1, 2)], False, 1, int(rng.integers(3, 9)))
        inner = line[5:-5] + rng.normal(0, 0.2, line[5:-5].shape)
        if k % 5 == 0:                       # running off the frame's edge
            inner = inner + np.array([15.0, 0.0])
        for max_px in (0.4, 3.0, 7.25, 20.0):
            for deg in (1, 2):
                got = medial_axis._extend_to_boundary(inner, mask.astype(bool), max_px, 16.0, max_deg=deg)
                want = _walk_step_by_step(inner, mask.astype(bool), max_px, 16.0, max_deg=deg)
                assert np.array_equal(got, want), (k, max_px, deg)
