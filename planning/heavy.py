"""Heavy elastica: equilibria of the inextensible strip under its own weight.

The gravity-free closed form (``planning.elastica``) is exact only when the load ratio
rho A g L^3 / EI is small; meat and fish are one to three orders of magnitude past
where it holds (issue 17). This module solves the planar Kirchhoff rod with a
distributed weight ``w`` (N/m) and a natural curvature ``kappa0(s)``, in the stage
coordinates the planner already searches, so the closed form is its w -> 0 limit.

Conventions (DESIGN.md §4): s = 0 is the free tip, the strip runs to the finger exit at
s = L_f; phi is the tangent angle in the placement plane (y up); ``R`` is the force the
tray applies on the rod at its contact (the tip in stage II, the lift-off point in
stage III). Equilibrium of the arc [s_a, s]:

    F(s)  = -R + w (s - s_a) y_hat               force of the part beyond s on the arc
    EI (kappa - kappa0)' = cos(phi) (R_y - w (s - s_a)) - sin(phi) R_x
    x' = cos(phi),  y' = sin(phi),  phi' = kappa

With w = 0 and R = lambda_r (cos psi, sin psi) this is EI phi'' = -lambda_r sin(phi - psi),
the elastica, so a stage II node (phi0, k, Ltilde) maps to R through the closed form's
lambda_r = EI sigma^2 and psi and the same arc is integrated with its weight on. The
integration is a fixed-step RK4, vectorised over a batch of nodes (the planner checks
nodes in batches).

Boundary value problems (``solve_*``) find the tip reaction (and the tip angle or the
laid length) that puts the clamp at a given gripper pose, warm-started by the previous
node, by Gauss-Newton shooting (scipy.optimize.least_squares). Stability is the
second-order test on the discretised rod (``stability``): the Hessian of bending plus
gravity energy, with the constraint forces' curvature, on the tangent space of the
constraints.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planning import elastica as el

G = 9.81


def weight_per_length(dlo, gravity: float = G) -> float:
    """w = rho A g (N/m) of a strip profile (``planning.job.DLO``)."""
    return float(dlo.density) * float(dlo.width) * float(dlo.thickness) * float(gravity)


def load_ratio(dlo, gravity: float = G) -> float:
    """rho A g L_f^3 / EI: how far gravity bends the free length against its stiffness."""
    return weight_per_length(dlo, gravity) * dlo.free_length ** 3 / float(dlo.EI)


# The largest load ratio w L_f^3 / EI at which the gravity-free plan is still the strip's shape.
# Decided from the rod (bench/heavy.py --threshold): the default job planned once (its shapes do
# not depend on EI) and the simulated rod, gravity on, driven through its stage II and III poses;
# see GRAVITY_FREE_EVIDENCE. The planner refuses a strip beyond it (``gravity_free_refusal``)
# rather than plan shapes the strip does not take; the heavy model for such strips is this module.
GRAVITY_FREE_MAX_LOAD_RATIO = 30.0
GRAVITY_FREE_EVIDENCE = ("bench/heavy.py --threshold (default job, the rod with a 0.03 rad curl that agrees "
                         "with the plan's bow): the rod's largest deviation from the planned stage II shapes "
                         "2.7 mm at load ratio 0.1, 1.7-2.8 mm up to 30, 4.7 mm at 50, 7.4 at 100, 11 at 200, "
                         "28 at 500 (the other bow); the tip slides 1.5-2.4 mm up to 30, 3.5 at 50, 7.8 at 100. "
                         "The mock cell placed the default job at 28 and faulted at 100 (issue 17)")


def gravity_meta(dlo, gravity: float = G, planner: str = "auto") -> dict:
    """What the plan meta says about gravity: the strip's load ratio, the model planned with and
    the threshold it was chosen by (``planner``: PlannerSettings.gravity_model; "gravity-free"
    plans the closed form past the threshold too)."""
    lr = load_ratio(dlo, gravity)
    heavy = lr > GRAVITY_FREE_MAX_LOAD_RATIO and planner != "gravity-free"
    return {"load_ratio": lr, "model": "heavy" if heavy else "gravity-free", "planner_option": planner,
            "gravity_free_max_load_ratio": GRAVITY_FREE_MAX_LOAD_RATIO, "threshold_source": GRAVITY_FREE_EVIDENCE,
            "EI": float(dlo.EI), "EI_source": getattr(dlo, "source", "")}


def gravity_free_refusal(dlo, gravity: float = G) -> str | None:
    """Why the gravity-free planner must not plan this strip (one line), or None."""
    lr = load_ratio(dlo, gravity)
    if lr <= GRAVITY_FREE_MAX_LOAD_RATIO:
        return None
    return (f"dlo.EI: {dlo.EI:.3g} N m^2 gives a load ratio w L_f^3/EI of {lr:.0f}, beyond the "
            f"{GRAVITY_FREE_MAX_LOAD_RATIO:g} the gravity-free planner handles (the strip sags off its "
            f"planned shapes) (fix: plan a strip at least {lr / GRAVITY_FREE_MAX_LOAD_RATIO:.3g}x stiffer, e.g. the "
            f"silicone mock-up config/dlo/stiff_mockup.yaml, or set dlo.EI to the strip's measured EI "
            f"from `dlo-cell measure JOB`)")


@dataclass(frozen=True)
class HeavyArc:
    """Samples of one heavy arc from s_a to L_f (arrays (..., M))."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    phi: np.ndarray
    kappa: np.ndarray

    def xyphi(self) -> np.ndarray:
        return np.stack([self.x, self.y, self.phi], axis=-1)

    def end(self) -> np.ndarray:
        """(..., 3) gripper pose (x, y, phi) at s = L_f."""
        return np.stack([self.x[..., -1], self.y[..., -1], self.phi[..., -1]], axis=-1)


def _zero_kappa0(s):
    return np.zeros_like(s)


def integrate(x0, y0, phi0, kappa_a, R, *, EI: float, w: float, s_a=0.0, L_f: float,
              kappa0=None, n: int = 100) -> HeavyArc:
    """The heavy arc from s_a (pose x0, y0, phi0, curvature kappa_a, tray force R there) to L_f.

    Every argument but EI, w, L_f and n broadcasts over a batch; ``R`` is (..., 2).
    ``kappa0`` is a function of s (arrays) for a naturally curved strip (None: straight).
    """
    k0 = _zero_kappa0 if kappa0 is None else kappa0
    x0, y0, phi0, kappa_a, s_a = (np.asarray(v, dtype=float) for v in (x0, y0, phi0, kappa_a, s_a))
    R = np.asarray(R, dtype=float)
    Rx, Ry = R[..., 0], R[..., 1]
    shape = np.broadcast_shapes(x0.shape, y0.shape, phi0.shape, kappa_a.shape, s_a.shape, Rx.shape)
    x, y, ph = (np.broadcast_to(v, shape).astype(float) for v in (x0, y0, phi0))
    # the moment m = EI (kappa - kappa0) is the smooth state variable
    s_a = np.broadcast_to(s_a, shape)
    m = EI * (np.broadcast_to(kappa_a, shape) - k0(s_a))
    h = (L_f - s_a) / n
    out = np.empty(shape + (n + 1, 4))

    def deriv(s, x, y, ph, m):
        kap = m / EI + k0(s)
        c, sn = np.cos(ph), np.sin(ph)
        return c, sn, kap, c * (Ry - w * (s - s_a)) - sn * Rx

    s = s_a.copy()
    out[..., 0, :] = np.stack([x, y, ph, m], -1)
    for i in range(n):
        a = deriv(s, x, y, ph, m)
        b = deriv(s + h / 2, x + h / 2 * a[0], y + h / 2 * a[1], ph + h / 2 * a[2], m + h / 2 * a[3])
        c = deriv(s + h / 2, x + h / 2 * b[0], y + h / 2 * b[1], ph + h / 2 * b[2], m + h / 2 * b[3])
        d = deriv(s + h, x + h * c[0], y + h * c[1], ph + h * c[2], m + h * c[3])
        x = x + h / 6 * (a[0] + 2 * b[0] + 2 * c[0] + d[0])
        y = y + h / 6 * (a[1] + 2 * b[1] + 2 * c[1] + d[1])
        ph = ph + h / 6 * (a[2] + 2 * b[2] + 2 * c[2] + d[2])
        m = m + h / 6 * (a[3] + 2 * b[3] + 2 * c[3] + d[3])
        s = s + h
        out[..., i + 1, :] = np.stack([x, y, ph, m], -1)
    ss = s_a[..., None] + np.asarray(h)[..., None] * np.arange(n + 1)
    return HeavyArc(s=ss, x=out[..., 0], y=out[..., 1], phi=out[..., 2],
                    kappa=out[..., 3] / EI + k0(ss))


def stage2_arc(tip_x, tip_y, phi0, k, s0, Lt, *, EI: float, w: float, L_f: float, kappa0=None,
               n: int = 100) -> HeavyArc:
    """A stage II node (tip pinned at (tip_x, tip_y), tangent phi0) with the tray force of the
    gravity-free elastica (phi0, k, s0, Ltilde) and the weight on: the heavy counterpart of
    ``elastica.shape`` in the planner's own coordinates (identical when w = 0)."""
    Rx, Ry = el.tip_force(EI, k, s0, Lt, phi0)
    kap0 = el.curvature(k, s0, Lt, 0.0)
    if kappa0 is not None:
        kap0 = kap0 + kappa0(np.asarray(0.0))   # a pinned tip carries no moment: kappa = kappa0
    return integrate(tip_x, tip_y, phi0, kap0, np.stack(np.broadcast_arrays(Rx, Ry), -1), EI=EI, w=w,
                     L_f=L_f, kappa0=kappa0, n=n)


def hanging(gripper, *, EI: float, w: float, L_f: float, kappa0=None, n: int = 100,
            phi0_guess: float | None = None) -> HeavyArc:
    """Stage I: the strip hanging free from the clamp ``gripper`` = (x, y, phi) at L_f.

    The tip carries no force and no moment, so the arc relative to its tip depends on the
    tip angle alone: one scalar shooting for the clamp angle, then a translation."""
    gx, gy, gphi = (float(v) for v in gripper)
    k_tip = 0.0 if kappa0 is None else float(kappa0(np.asarray(0.0)))

    def arc_from(p0, wi):
        return integrate(0.0, 0.0, p0, k_tip, (0.0, 0.0), EI=EI, w=wi, L_f=L_f, kappa0=kappa0, n=n)

    def solve(p0, wi):
        # imported here: scipy.optimize costs ~0.3 s of CPU in every `dlo-cell plan` process
        from scipy.optimize import least_squares

        sol = least_squares(lambda z: [np.angle(np.exp(1j * (arc_from(z[0], wi).phi[-1] - gphi)))], [p0],
                            xtol=1e-13, ftol=1e-13, gtol=1e-13)
        return float(sol.x[0])

    if phi0_guess is not None:
        p0 = solve(float(phi0_guess), w)
    else:
        # continuation from the unloaded strip (its rest shape, solved at w = 0) up to the weight,
        # so a heavy strip lands on the branch connected to its rest shape, not on a looped one
        p0 = solve(gphi, 0.0)
        lo = 1e-3 * EI / L_f ** 3
        if w > lo:
            steps = math.ceil(math.log(w / lo) / math.log(1.25)) + 1   # the weight up 25 % a step
            for wi in np.geomspace(lo, w, steps):
                p0 = solve(p0, float(wi))
        elif w > 0.0:
            p0 = solve(p0, w)
    arc = arc_from(p0, w)
    dx, dy = gx - arc.x[-1], gy - arc.y[-1]
    return HeavyArc(s=arc.s, x=arc.x + dx, y=arc.y + dy, phi=arc.phi, kappa=arc.kappa)


@dataclass(frozen=True)
class Stage2Solution:
    arc: HeavyArc
    phi0: float
    R: np.ndarray           # (2,) tray force on the tip, N
    residual: float         # m / rad, the clamp miss
    nfev: int


def solve_stage2(tip_xy, gripper, *, EI: float, w: float, L_f: float, guess, kappa0=None,
                 n: int = 100, tol: float = 1e-9, max_iter: int = 20, ramp: int = 12) -> Stage2Solution:
    """Stage II boundary value problem (``_newton2``); where Newton from ``guess`` does not
    converge (a soft strip far from the gravity-free guess), the weight is ramped up from
    zero in ``ramp`` geometric steps, each solve warm-started by the last (continuation)."""
    sol = _newton2(tip_xy, gripper, EI=EI, w=w, L_f=L_f, guess=guess, kappa0=kappa0, n=n, tol=tol,
                   max_iter=max_iter)
    if sol.residual <= 1e-6 * L_f or w == 0.0:
        return sol
    g = guess
    nfev = sol.nfev
    lo = 1e-3 * EI / L_f ** 3                      # a load ratio of 1e-3: the closed form's regime
    for wi in np.geomspace(min(lo, w), w, ramp):
        sol = _newton2(tip_xy, gripper, EI=EI, w=float(wi), L_f=L_f, guess=g, kappa0=kappa0, n=n, tol=tol,
                       max_iter=max_iter)
        nfev += sol.nfev
        if sol.residual > 1e-6 * L_f:
            break
        g = (sol.phi0, sol.R[0], sol.R[1])
    return Stage2Solution(arc=sol.arc, phi0=sol.phi0, R=sol.R, residual=sol.residual, nfev=nfev)


def _newton2(tip_xy, gripper, *, EI: float, w: float, L_f: float, guess, kappa0=None,
             n: int = 100, tol: float = 1e-9, max_iter: int = 20) -> Stage2Solution:
    """Stage II boundary value problem: tip pinned at ``tip_xy`` (no moment), clamp at
    ``gripper`` = (x, y, phi); unknowns the tip angle and the tray force.

    ``guess`` = (phi0, Rx, Ry): the previous node's solution, or the gravity-free node's.
    Newton's method on the clamp miss with a forward-difference Jacobian whose three
    perturbed arcs are integrated in one batch with the nominal one (4 arcs per iteration)."""
    tx, ty = (float(v) for v in tip_xy)
    g = np.asarray(gripper, dtype=float)
    scale = max(abs(float(guess[1])), abs(float(guess[2])), EI / L_f ** 2)
    k_tip = 0.0 if kappa0 is None else float(kappa0(np.asarray(0.0)))
    z = np.array([float(guess[0]), float(guess[1]) / scale, float(guess[2]) / scale])
    eps = 1e-7
    nfev = 0

    def misses(Z):
        arc = integrate(tx, ty, Z[:, 0], k_tip, Z[:, 1:] * scale, EI=EI, w=w, L_f=L_f, kappa0=kappa0, n=n)
        e = arc.end()
        return np.stack([(e[:, 0] - g[0]) / L_f, (e[:, 1] - g[1]) / L_f,
                         np.angle(np.exp(1j * (e[:, 2] - g[2])))], -1)

    for _ in range(max_iter):
        Z = np.vstack([z, z + eps * np.eye(3)])
        F = misses(Z)
        nfev += 4
        f0 = F[0]
        if np.max(np.abs(f0)) < tol:
            break
        J = (F[1:] - f0).T / eps
        try:
            step = np.linalg.solve(J, -f0)
        except np.linalg.LinAlgError:
            step = np.linalg.lstsq(J, -f0, rcond=None)[0]
        # damped: never turn the tip by more than 0.3 rad in one step
        step *= min(1.0, 0.3 / max(abs(step[0]), 1e-12))
        z = z + step
    R = z[1:] * scale
    arc = integrate(tx, ty, z[0], k_tip, R, EI=EI, w=w, L_f=L_f, kappa0=kappa0, n=n)
    f = misses(z[None])[0]
    res = float(np.max(np.abs(f) * np.array([L_f, L_f, 1.0])))
    return Stage2Solution(arc=arc, phi0=float(z[0]), R=R, residual=res, nfev=nfev)


def stability(arc: HeavyArc, *, EI: float, w: float, kappa0=None, pinned_tip: bool = True,
              n_seg: int = 60) -> float:
    """Smallest eigenvalue (J/rad^2, scaled by L_f / EI) of the constrained energy Hessian of
    the discretised arc: > 0 is a strict local minimum of bending + gravity energy.

    Unknowns: the segment angles theta_1..theta_n (inextensible by construction) with the clamp
    end fixed in angle (theta_n = phi(L_f)) and, for a pinned tip, the tip-to-clamp vector fixed
    (two constraints whose multipliers are the tray force). The multipliers are fitted from the
    energy gradient at the sampled shape, so the test needs no closed form."""
    s = arc.s
    L = float(s[-1] - s[0])
    h = L / n_seg
    sm = s[0] + h * (np.arange(n_seg) + 0.5)
    th = np.interp(sm, s, np.unwrap(arc.phi))
    k0 = np.zeros(n_seg - 1) if kappa0 is None else kappa0(s[0] + h * np.arange(1, n_seg))
    free = n_seg - 1                     # the last segment's angle is the clamp's
    # energy: sum EI/h (dtheta - h k0)^2 / 2 + sum over nodes w h y_i (y_i from the clamp end down)
    d = np.diff(th)
    grad = np.zeros(n_seg)
    grad[:-1] -= EI / h * (d - h * k0)
    grad[1:] += EI / h * (d - h * k0)
    # y of node i (segments j < i from the tip) measured from the clamp: y_i = -sum_{j>=i} h sin th_j;
    # node weights: half at the ends
    wn = np.full(n_seg + 1, w * h)
    wn[0] = wn[-1] = w * h / 2
    cum = np.cumsum(wn)[:-1]             # weight of nodes 0..j (those below segment j)
    grad += -cum * h * np.cos(th)
    hess = np.zeros((n_seg, n_seg))
    i = np.arange(n_seg - 1)
    hess[i, i] += EI / h
    hess[i + 1, i + 1] += EI / h
    hess[i, i + 1] -= EI / h
    hess[i + 1, i] -= EI / h
    hess[np.arange(n_seg), np.arange(n_seg)] += cum * h * np.sin(th)
    if pinned_tip:
        J = np.stack([-h * np.sin(th), h * np.cos(th)])          # d(tip-to-clamp vector)/d theta
        mu = np.linalg.lstsq(J[:, :free].T, grad[:free], rcond=None)[0]
        # Lagrangian Hessian: minus the multipliers times the constraints' curvature
        hess[np.arange(n_seg), np.arange(n_seg)] -= mu[0] * (-h * np.cos(th)) + mu[1] * (-h * np.sin(th))
        Jf = J[:, :free]
        _, _, vt = np.linalg.svd(Jf)
        Z = vt[2:].T                                             # null space of the constraints
    else:
        Z = np.eye(free)
    Hr = Z.T @ hess[:free, :free] @ Z
    return float(np.linalg.eigvalsh(Hr)[0] * L / EI)
