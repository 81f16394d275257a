"""The simulated strip: the true quasi-static shape of the DLO the mock gripper holds.

Independent of the planner's closed form on purpose: a discretised inextensible
rod whose unknowns are the segment angles (so inextensibility is exact), with

    bending   sum_joints EI / h_q * (theta_{q+1} - theta_q - b_q)^2 / 2   (h_q: midpoint spacing;
              b_q: the natural turning between the two segment centres, the integral of the rest
              curvature kappa0 (ModelError.rest_kappa) plus the initial bow's half-sine imperfection)
    gravity   sum_nodes  w_i y_i                                   (w_i: lumped rho A g ds)
    contact   sum_nodes  Kc/2 min(0, y_i - h)^2                    (unilateral tray, penalty)
    friction  sum_contact Huber(x_i - a_i; Kt, mu N_i)              (stick spring, capped at mu N)

minimised by a modified Newton method (exact Hessian, Levenberg shift when it is
not positive definite, Armijo backtracking), warm-started from the previous frame
by an Euler predictor along the equilibrium path. A saddle (a perfectly straight
column pushed onto the tray) is left along its negative-curvature direction, so
the rod buckles as imperfect food would. Node positions are built from the clamp
node (s = L_f, the finger exit) so the gripper clamp (position and tangent) is
exact; the tangent at s = L_f enters as a half-cell bending term.

Coulomb friction with stick/slip: a node that touches down is anchored where it
crossed the surface. Its friction is an elastic-plastic potential about the anchor:
the stick spring while its force is inside mu N, then a constant mu N against the
slide (N frozen per pass and iterated to consistency), so friction resists motion
and never drives it. A node pulled past its elastic range has slid; its anchor
follows (return mapping). Slip is how far a contact point moved along the tray (per
node, accumulated; ``slip_total`` is the largest). Events: touchdown, slip (every
``slip_event_threshold``), fold (self-overlap, a crease tighter than half the
thickness, or the laid part doubling back), snap (a jump to another equilibrium)
and release.

Arclength s = 0 is the free tip; nodes 0..N span the free part [0, L_f], nodes
N..M the grasped part [L_f, L] (rigid at the gripper angle while held).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve, eigh

from drivers.sim import outcome
from drivers.sim.model_error import ModelError
from planning.job import DLO, Surface

CONTACT_TOL = 1e-5          # m: a node this close to the surface counts as touching
_STICK_TOL = 1e-7           # m: a node must reach the surface this close to stick


@dataclass(frozen=True)
class StripEvent:
    kind: str        # touchdown | slip | fold | snap | release | finger_contact
    t: float         # time of the update that found it (s)
    s: float         # arclength where it happened (m)
    value: float     # slip: total slip (m); fold: measure (m or rad); snap: jump (m)
    detail: str = ""


@dataclass
class _Solve:
    iterations: int = 0
    energy: float = 0.0
    grad_norm: float = 0.0


class SimStrip:
    """Quasi-static discretised rod held by the gripper, resting on a horizontal tray."""

    engine = "rod"   # drivers.sim.engine

    def __init__(self, dlo: DLO, surface: Surface, model_error: ModelError | None = None,
                 n_segments: int = 40, *, gripper=None, slip_event_threshold: float = 5e-4,
                 penalty: float = 1e7):
        if n_segments < 4:
            raise ValueError(f"n_segments must be >= 4, got {n_segments}")
        self.model_error = ModelError() if model_error is None else model_error
        self.dlo, self.surface = self.model_error.apply(dlo, surface)
        self.EI = self.dlo.EI
        self.h = float(self.surface.height)
        self.mu = self.surface.mu
        self.N = int(n_segments)
        self.L = self.dlo.length
        self.Lf = self.dlo.free_length
        dsf = self.Lf / self.N
        self.Ng = max(1, round(self.dlo.grasp_length / dsf))
        self.M = self.N + self.Ng
        self.ds = np.concatenate([np.full(self.N, dsf), np.full(self.Ng, self.dlo.grasp_length / self.Ng)])
        self.s_nodes = np.concatenate([[0.0], np.cumsum(self.ds)])
        # node i = root + sum_j A[i, j] ds_j (cos theta_j, sin theta_j); root = node N (finger exit)
        M, N = self.M, self.N
        A = np.zeros((M + 1, M))
        for i in range(M + 1):
            if i < N:
                A[i, i:N] = -1.0
            else:
                A[i, N:i] = 1.0
        self._A = A
        mid = 0.5 * (self.ds[1:] + self.ds[:-1])
        self._c_release = self.EI / mid
        self._c_clamp = self._c_release.copy()
        self._c_clamp[N - 1] = self.EI / (0.5 * dsf)      # half cell from the last midpoint to s = L_f
        self._c_clamp[N:] = 0.0                            # the grasped part is rigid
        # natural turning per joint: exact integrals of kappa0 between the segment centres (and
        # from the last free centre to s = L_f for the clamp's half cell), so the unloaded shape
        # is exact at the centres
        centres = self.s_nodes[:-1] + 0.5 * self.ds
        self._b_release = np.diff(self.rest_turning(centres))
        self._b_clamp = self._b_release.copy()
        self._b_clamp[N - 1] = self.rest_turning(self.Lf) - self.rest_turning(centres[N - 1])
        self._b_clamp[N:] = 0.0
        self._centres = centres
        lump = np.zeros(M + 1)
        lump[:-1] += 0.5 * self.ds
        lump[1:] += 0.5 * self.ds
        rho_a = self.dlo.density * self.dlo.width * self.dlo.thickness
        self.q = rho_a * self.model_error.gravity          # N/m, weight per length
        self._w = self.q * lump
        self._hb_clamp = self._bending_hessian(self._c_clamp)
        self._hb_release = self._bending_hessian(self._c_release)
        self._stick_key = None
        # penalty stiffness: penetration ~1e-5 L_f under the largest elastica forces (~70 EI/L^2),
        # yet only ~(1e7 / N^3) times the discrete bending stiffness, so Newton stays well conditioned
        self.Kc = penalty * self.EI / self.Lf ** 3
        self.Kt = self.Kc
        self.slip_event_threshold = float(slip_event_threshold)
        self._gtol = 1e-10 * self.EI / self.Lf
        self.events: list[StripEvent] = []
        self.t = 0.0
        self.held = True
        self.theta = np.full(M, math.pi / 2)
        self.root = np.array([0.0, self.h + self.Lf])
        self.gripper = np.array([0.0, self.h + self.Lf, math.pi / 2])
        self.anchor = np.full(M + 1, np.nan)
        self._fn = np.zeros(M + 1)             # normal force capping each contact's friction
                                                # (frozen per pass; inf = stick first, just touched)
        self.slip = np.zeros(M + 1)
        self.slip_total = 0.0
        self.release_slip = 0.0             # part of slip_total that happened while laying down
        self.pre_release_tip = None         # tip position when the fingers opened (where the roll left it)
        self.finger_contact = 0.0           # m the released strip swept into the open fingers (release(fingers=))
        self.laid_before_release = math.nan  # fraction of the free part's nodes on the tray when they opened
        self._slip_reported = 0.0
        self._latched: set[str] = set()
        self._touched = False
        self._initialised = False
        self.last_solve = _Solve()
        if gripper is not None:
            self.reset(gripper)

    def rest_turning(self, s):
        """Integral of the natural curvature from the tip to arclength ``s`` (rad): the rest
        curvature of the model error over the whole strip, plus the initial bow: a stress-free
        offset ``initial_bow`` sin^2(pi s / L_f) of the free part along the tangent's left normal
        (the classic column imperfection, so it stays while the strip is held; the squared
        half-sine is zero at the tip and the clamp and level at the clamp, which holds it straight)."""
        s = np.asarray(s, dtype=float)
        me, L, Lf = self.model_error, self.L, self.Lf
        a, g = me.rest_curvature, me.rest_curvature_gradient
        turn = (a * s + g * (s * s / L - s)) / L          # int_0^s ModelError.rest_kappa
        b = me.initial_bow
        if b:
            # w = b sin^2(pi s / Lf): the turning is w' = b (pi / Lf) sin(2 pi s / Lf), none net
            sc = np.minimum(s, Lf)
            turn = turn + b * (math.pi / Lf) * np.sin(2.0 * math.pi * sc / Lf)
        return turn

    def rest_shape(self, gripper_xyphi) -> np.ndarray:
        """The unloaded strip (no gravity, no tray) clamped at ``gripper_xyphi``: segment angles (M,)."""
        g = np.asarray(gripper_xyphi, dtype=float).reshape(3)
        th = np.full(self.M, g[2])
        th[: self.N] = g[2] - (self.rest_turning(self.Lf) - self.rest_turning(self._centres[: self.N]))
        return th

    @staticmethod
    def _bending_hessian(c) -> np.ndarray:
        n = len(c) + 1
        H = np.zeros((n, n))
        d = np.zeros(n)
        d[:-1] += c
        d[1:] += c
        H.flat[:: n + 1] = d
        i = np.arange(n - 1)
        H[i, i + 1] = H[i + 1, i] = -c
        return H

    # -- set-up ---------------------------------------------------------------------
    def reset(self, gripper_xyphi, shape_xy=None) -> None:
        """Start held at ``gripper_xyphi`` in the equilibrium reached from the unloaded strip
        (straight along the gripper tangent for a straight strip, hanging when the gripper is
        vertical; curved by its natural curvature and initial bow otherwise), or from a given
        free-part polyline (N+1, 2), tip first."""
        g = np.asarray(gripper_xyphi, dtype=float).reshape(3)
        self.held = True
        self.gripper = g.copy()
        self.root = g[:2].copy()
        self.theta = self.rest_shape(g)              # Newton starts from the unloaded curved strip
        if shape_xy is not None:
            p = np.asarray(shape_xy, dtype=float).reshape(-1, 2)
            if p.shape[0] != self.N + 1:
                raise ValueError(f"shape_xy must have {self.N + 1} points (n_segments + 1), got {p.shape[0]}")
            d = np.diff(p, axis=0)
            self.theta[: self.N] = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.anchor[:] = np.nan
        self._fn[:] = 0.0
        self.slip[:] = 0.0
        self.slip_total = 0.0
        self.release_slip = 0.0
        self.finger_contact = 0.0
        self.laid_before_release = math.nan
        self._slip_reported = 0.0
        self.events.clear()
        self._latched.clear()
        self._touched = False
        self._initialised = True
        self._equilibrate()
        self._check_events(0.0)

    # -- geometry -------------------------------------------------------------------
    def _xy(self, theta, root):
        return (root[0] + self._A @ (self.ds * np.cos(theta)),
                root[1] + self._A @ (self.ds * np.sin(theta)))

    def nodes(self) -> np.ndarray:
        x, y = self._xy(self.theta, self.root)
        return np.column_stack([x, y])

    def _node_phi(self, upto: int) -> np.ndarray:
        th = self.theta
        phi = np.empty(upto + 1)
        phi[0] = th[0]                                   # zero curvature at the free tip
        phi[1:upto] = 0.5 * (th[: upto - 1] + th[1:upto])
        if upto == self.N and self.held:
            phi[upto] = self.gripper[2]
        else:
            phi[upto] = th[upto - 1] if upto == self.M else 0.5 * (th[upto - 1] + th[upto])
        return phi

    def shape(self) -> np.ndarray:
        """Free part, (N+1, 3) rows [x, y, phi] from the tip s = 0 to the fingers s = L_f."""
        p = self.nodes()[: self.N + 1]
        return np.column_stack([p, self._node_phi(self.N)])

    def full_shape(self) -> np.ndarray:
        """Whole strip, (M+1, 3) from the tip to s = L (the grasped part included)."""
        return np.column_stack([self.nodes(), self._node_phi(self.M)])

    @property
    def s(self) -> np.ndarray:
        """Arclengths of the free-part nodes (N+1,)."""
        return self.s_nodes[: self.N + 1]

    @property
    def contact_mask(self) -> np.ndarray:
        """Free-part nodes (N+1,) touching the tray (the whole strip once released)."""
        y = self.nodes()[:, 1]
        n = self.N + 1 if self.held else self.M + 1
        return y[:n] <= self.h + CONTACT_TOL

    def tip_position(self) -> np.ndarray:
        return self.nodes()[0].copy()

    def curvature(self) -> np.ndarray:
        """Discrete curvature at the interior joints (M-1,), 1/m."""
        mid = 0.5 * (self.ds[1:] + self.ds[:-1])
        return np.diff(self.theta) / mid

    def bending_energy(self) -> float:
        c = self._c_clamp if self.held else self._c_release
        b = self._b_clamp if self.held else self._b_release
        th = self.theta.copy()
        if self.held:
            th[self.N:] = self.gripper[2]
        return float(0.5 * np.sum(c * (np.diff(th) - b) ** 2))

    def is_flat(self, tol: float = 1e-3) -> bool:
        """Every node of the strip within ``tol`` of the tray, no fold, tangents level."""
        n = self.N + 1 if self.held else self.M + 1
        return outcome.is_flat(self.nodes()[:n], self.theta[: n - 1], self.h, self.ds[0], tol, self.folded())

    def folded(self) -> bool:
        return any(k.startswith("fold") for k in self._latched)

    def final_placement_error(self, target_x: float) -> float:
        """|tip x - target x| in the placement plane (m)."""
        return float(abs(self.tip_offset(target_x)))

    def tip_offset(self, target_x: float) -> float:
        """tip x - target x in the placement plane (m, signed)."""
        return float(self.tip_position()[0] - float(target_x))

    # -- energy ---------------------------------------------------------------------
    def _energy(self, theta, root, free_root, c, drag, order: int = 2):
        """Energy, gradient over (root?, theta) and its Hessian, all terms analytic
        (``order=0``: the energy alone, for the line search). ``c`` is one of the two
        joint-stiffness arrays (clamped or released)."""
        A, ds = self._A, self.ds
        ct, st = np.cos(theta), np.sin(theta)
        x = root[0] + A @ (ds * ct)
        y = root[1] + A @ (ds * st)
        pen = np.minimum(0.0, y - self.h)
        has, anc, cap, dlt, dlt_fin = self._stick
        # Coulomb friction as an elastic-plastic (Huber) potential about the anchor: the stick
        # spring Kt until its force reaches mu N, then a constant mu N against the slide, so
        # friction resists motion and never drives it
        u = np.where(has, x - anc, 0.0)
        inside = np.abs(u) <= dlt
        dth = theta[1:] - theta[:-1] - (self._b_clamp if c is self._c_clamp else self._b_release)
        E = (0.5 * np.sum(c * dth * dth) + self._w @ y + 0.5 * self.Kc * pen @ pen
             + np.sum(np.where(inside, 0.5 * self.Kt * u * u, cap * (np.abs(u) - 0.5 * dlt_fin))))
        if drag is not None:
            kd, px, py = drag
            ex, ey = x - px, y - py
            E += 0.5 * np.sum(kd * (ex * ex + ey * ey))
        if order == 0:
            return E
        fx = np.where(inside, self.Kt * u, cap * np.sign(u))
        fy = self._w + self.Kc * pen
        kx = self.Kt * (has & inside)
        ky = self.Kc * (pen < 0.0)
        if drag is not None:
            fx = fx + kd * ex
            fy = fy + kd * ey
            kx = kx + kd
            ky = ky + kd
        Afx, Afy = A.T @ fx, A.T @ fy
        g_th = -ds * st * Afx + ds * ct * Afy
        cd = c * dth
        g_th[:-1] -= cd
        g_th[1:] += cd
        sx, sy = -ds * st, ds * ct
        ix, iy = np.flatnonzero(kx), np.flatnonzero(ky)   # only loaded nodes add stiffness
        Jx, Jy = A[ix] * sx, A[iy] * sy
        H = self._hb_clamp.copy() if c is self._c_clamp else self._hb_release.copy()
        H += (Jx.T * kx[ix]) @ Jx + (Jy.T * ky[iy]) @ Jy
        H.flat[:: len(theta) + 1] += -ds * ct * Afx - ds * st * Afy
        if not free_root:
            return E, g_th, H
        n = len(theta)
        G = np.concatenate([[fx.sum(), fy.sum()], g_th])
        HH = np.zeros((n + 2, n + 2))
        HH[0, 0], HH[1, 1] = kx.sum(), ky.sum()
        HH[0, 2:] = HH[2:, 0] = kx[ix] @ Jx
        HH[1, 2:] = HH[2:, 1] = ky[iy] @ Jy
        HH[2:, 2:] = H
        return E, G, HH

    @property
    def _stick(self):
        """(in contact, anchors (0 where not), friction caps mu N, elastic ranges mu N / Kt (inf:
        stick), the same finite), cached until the contact states change."""
        key = self.anchor.tobytes() + self._fn.tobytes()
        if self._stick_key != key:
            self._stick_key = key
            has = ~np.isnan(self.anchor)
            fresh = has & np.isinf(self._fn)
            cap = np.where(has & ~fresh, self.mu * np.where(fresh, 0.0, self._fn), 0.0)
            dlt = np.where(fresh, np.inf, cap / self.Kt)
            self._stick_val = (has, np.where(has, self.anchor, 0.0), cap, dlt, np.where(fresh, 0.0, dlt))
        return self._stick_val

    def _pack(self):
        """Free unknowns z and how to evaluate the energy on them for the current mode."""
        N = self.N
        if self.held:
            th_fixed = self.theta.copy()
            th_fixed[N:] = self.gripper[2]
            root = self.gripper[:2].copy()

            def unpack(z):
                th = th_fixed.copy()
                th[:N] = z
                return th, root

            def fun(z, drag, order=2):
                th, r = unpack(z)
                if order == 0:
                    return self._energy(th, r, False, self._c_clamp, drag, 0)
                E, g, H = self._energy(th, r, False, self._c_clamp, drag)
                return E, g[:N], H[:N, :N]

            return self.theta[:N].copy(), unpack, fun

        def unpack(z):
            return z[2:].copy(), z[:2].copy()

        def fun(z, drag, order=2):
            th, r = unpack(z)
            return self._energy(th, r, True, self._c_release, drag, order)

        return np.concatenate([self.root, self.theta]), unpack, fun

    def _minimise(self, drag=None, max_iter: int = 80) -> _Solve:
        """Modified Newton to a local minimum; a saddle (e.g. a perfectly straight column
        under compression) is left along its negative-curvature direction, as any
        imperfection of real food would, so the rod buckles instead of sinking into the tray."""
        z, unpack, fun = self._pack()
        info = _Solve()
        escapes = 0
        E, g, H = fun(z, drag)
        it = 0
        budget = max_iter
        while it < budget:
            it += 1
            converged = float(np.max(np.abs(g))) <= self._gtol
            if not converged:
                lam = 0.0
                diag_scale = max(float(np.max(np.abs(np.diag(H)))), 1e-12)
                while True:
                    try:
                        cf = cho_factor(H + lam * np.eye(len(z)), check_finite=False)
                        break
                    except LinAlgError:
                        lam = max(1e-6 * diag_scale, 30.0 * lam)
                p = -cho_solve(cf, g, check_finite=False)
                slope = g @ p
                alpha = 1.0
                full = fun(z + p, drag)                 # the full step is usually taken: evaluate it all
                En = full[0]
                for _ in range(40):
                    zn = z + alpha * p
                    if En <= E + 1e-4 * alpha * slope or abs(En - E) <= 1e-14 * max(abs(E), 1e-30):
                        break
                    alpha *= 0.5
                    full = None
                    En = fun(z + alpha * p, drag, 0)
                converged = float(np.max(np.abs(zn - z))) < 1e-13
                z = zn
                E, g, H = full if full is not None else fun(z, drag)
                if not converged:
                    continue
            try:
                cho_factor(H, check_finite=False)
                break                                   # a local minimum
            except LinAlgError:
                pass
            if escapes >= 3 or self._pending_contact(z, unpack):
                break                                   # stick new contacts first, then buckle
            escapes += 1
            budget = it + max_iter
            _, V = eigh(H)
            v = V[:, 0] * (1e-2 / max(float(np.max(np.abs(V[:, 0]))), 1e-12))
            # the lower side of the saddle; ties (a symmetric column) go to the +v side
            e_plus, e_minus = fun(z + v, drag, 0), fun(z - v, drag, 0)
            z = z + v if e_plus <= e_minus else z - v
            E, g, H = fun(z, drag)
        info.iterations = it
        th, r = unpack(z)
        self.theta, self.root = th, r
        info.energy = float(E)
        info.grad_norm = float(np.max(np.abs(g)))
        return info

    def _pending_contact(self, z, unpack) -> bool:
        """A node below the tray that has no stick anchor yet (it touched down in this pass)."""
        th, r = unpack(z)
        _, y = self._xy(th, r)
        n = self.N + 1 if self.held else self.M + 1
        return bool(np.any((y[:n] < self.h - _STICK_TOL) & np.isnan(self.anchor[:n])))

    # -- friction -------------------------------------------------------------------
    def _equilibrate(self, drag=None, before=None, max_outer: int = 30) -> None:
        """Minimise, then update the contact states until they are consistent.

        Each contact node has an anchor (where it touched down) and a friction cap mu N with
        N frozen per pass: every contact sticks (no cap) in the first pass, then the cap
        follows its normal force until that settles. At the end a node pulled past its
        elastic range has slid: its anchor moves with it (return mapping). ``before`` (node
        positions at the start of the step) places a touchdown anchor where the node crossed
        the surface, not where the frictionless trial slid it.
        """
        n_contact = self.N + 1 if self.held else self.M + 1
        h, mu = self.h, self.mu
        tiny = 1e-9 * self.EI / self.Lf ** 2
        x, y = self._xy(self.theta, self.root)
        touching = (y <= h + _STICK_TOL) & np.isnan(self.anchor)
        touching[n_contact:] = False
        self.anchor[touching] = x[touching]            # already down: stick before the first pass
        # every contact sticks in the first pass (its load may have grown since the last step);
        # the passes after cap its friction at mu N until N settles
        self._fn[~np.isnan(self.anchor)] = np.inf
        a0 = self.anchor.copy()                        # contact points at the start of the step
        gone_slide = np.zeros(self.M + 1)
        last_x = np.full(self.M + 1, np.nan)
        for _ in range(max_outer):
            self.last_solve = self._minimise(drag)
            x, y = self._xy(self.theta, self.root)
            changed = False
            known = ~np.isnan(self.anchor)
            touching = y <= h + _STICK_TOL
            touching[n_contact:] = False
            new = touching & ~known
            if np.any(new):
                ax = x[new]
                if before is not None:
                    bx, by = before[new, 0], before[new, 1]
                    f = np.clip((by - h) / np.maximum(by - y[new], 1e-300), 0.0, 1.0)
                    ax = np.where(by > h, bx + f * (ax - bx), ax)
                self.anchor[new] = ax
                self._fn[new] = np.inf
                changed = True
            lift = known & (y > h + CONTACT_TOL)
            if np.any(lift):
                # slid, then left the tray: the slide up to where it was last on the tray counts
                gone = lift & ~np.isnan(last_x) & ~np.isnan(a0)
                gone_slide[gone] = np.maximum(gone_slide[gone], np.abs(last_x[gone] - a0[gone]))
                self.anchor[lift] = np.nan
                self._fn[lift] = 0.0
                changed = True
            known = ~np.isnan(self.anchor)
            last_x = np.where(known, x, np.nan)          # where each contact node was last on the tray
            fn = self.Kc * np.maximum(0.0, h - y)
            upd = known & ~(np.abs(fn - self._fn) <= 1e-3 * fn + tiny)    # inf (fresh) always updates
            if np.any(upd):
                self._fn[upd] = fn[upd]
                changed = True
            if not changed:
                break
        known = ~np.isnan(self.anchor)
        if np.any(known):
            x, _ = self._xy(self.theta, self.root)
            u = x - np.where(known, self.anchor, 0.0)
            dlt = mu * np.where(np.isinf(self._fn), 0.0, self._fn) / self.Kt
            out = known & (np.abs(u) > dlt)
            self.anchor[out] = x[out] - np.sign(u[out]) * dlt[out]
        # slip of this step, booked once per node: how far its contact point moved along the tray
        # (a hop that lands again within the step included), or how far it slid before leaving
        both = ~np.isnan(a0) & ~np.isnan(self.anchor)
        step = np.where(both, np.abs(np.where(both, self.anchor, 0.0) - np.where(both, a0, 0.0)), gone_slide)
        step[step < 1e-9] = 0.0                        # the stick springs' own stretch, not slip
        if np.any(step):
            self.slip += step
            self.slip_total = float(np.max(self.slip))

    def _predict(self, dg) -> None:
        """Euler predictor of the equilibrium path: H dtheta = -(dg/dR dR + dg/dphi dphi).

        With stiff stick and contact springs, warm-starting from the old angles would
        drag stuck nodes by the whole gripper motion; the tangent step avoids that.
        """
        N = self.N
        th = self.theta.copy()
        th[N:] = self.gripper[2]
        _, _, HH = self._energy(th, self.gripper[:2], True, self._c_clamp, None)
        try:
            cf = cho_factor(HH[2:2 + N, 2:2 + N], check_finite=False)
        except LinAlgError:
            return                          # at or past a stability limit: no reliable tangent
        rhs = HH[2:2 + N, :2] @ dg[:2]
        rhs[N - 1] -= self._c_clamp[N - 1] * dg[2]
        dth = -cho_solve(cf, rhs, check_finite=False)
        big = float(np.max(np.abs(dth)))
        if big > 0.3:
            dth *= 0.3 / big
        self.theta[:N] += dth

    def _project_stuck(self, targets, iters: int = 3) -> None:
        """Gauss-Newton min-norm correction putting stuck nodes back on ``targets`` (k, 2).

        The tangent predictor is first order; the pinned tip's second-order drift would
        otherwise load the stiff stick spring with thousands of times the bending energy.
        """
        N = self.N
        stuck = np.flatnonzero(~np.isnan(self.anchor[: N + 1]))
        if stuck.size == 0:
            return
        A = self._A[stuck, :N]
        ds = self.ds[:N]
        for _ in range(iters):
            th = self.theta.copy()
            th[N:] = self.gripper[2]
            x, y = self._xy(th, self.gripper[:2])
            r = np.concatenate([x[stuck] - targets[:, 0], y[stuck] - targets[:, 1]])
            if float(np.max(np.abs(r))) < 1e-10:
                return
            st, ct = np.sin(self.theta[:N]), np.cos(self.theta[:N])
            C = np.vstack([A * (-ds * st), A * (ds * ct)])
            # min-norm least squares: a laid part makes the rows redundant (rank deficient)
            dth = -np.linalg.lstsq(C, r, rcond=1e-10)[0]
            if float(np.max(np.abs(dth))) > 0.2:
                return                      # not a small correction: leave it to the minimiser
            self.theta[:N] += dth

    def update(self, gripper_xyphi, t: float | None = None) -> np.ndarray:
        """Move the clamp to the gripper pose (x, y, phi) at s = L_f; returns ``shape()``.

        Large moves are split into sub-steps (<= ds/2, <= 2 deg, and cut at a touchdown) so
        contact, stick and slip follow the path rather than jump to its end.
        """
        g = np.asarray(gripper_xyphi, dtype=float).reshape(3)
        if not np.all(np.isfinite(g)):
            raise ValueError(f"gripper pose must be finite, got {g}")
        self.t = float(t) if t is not None else self.t
        if not self._initialised:
            self.reset(g)
            return self.shape()
        if not self.held:
            self.gripper = g.copy()        # the empty gripper moves on (the renderer draws it)
            return self.shape()
        start = self.gripper.copy()
        d = g - start
        if not np.any(d):
            self._check_events(self.t)
            return self.shape()
        n_sub = min(200, max(1, math.ceil(max(np.hypot(d[0], d[1]) / (0.5 * self.ds[0]),
                                                     abs(d[2]) / math.radians(2.0)))))
        done, step = 0.0, 1.0 / n_sub
        n = self.N + 1
        while done < 1.0 - 1e-12:
            f = min(step, 1.0 - done)
            before = self.nodes()
            saved = (self.theta.copy(), self.gripper.copy())
            for _ in range(14):
                self._predict(d * f)
                self.gripper = start + d * (done + f)
                self.root = self.gripper[:2].copy()        # held: the clamp node is the gripper
                stuck = ~np.isnan(self.anchor[:n])
                self._project_stuck(before[:n][stuck])
                # a node must not arrive deep in the tray unanchored: a stiff column would store
                # the penetration as penalty energy and fly off. Shorten the step to the touchdown.
                y = self.nodes()[:n, 1]
                deep = np.isnan(self.anchor[:n]) & (y < self.h - 2e-5) & (before[:n, 1] > self.h - 1e-9)
                if not np.any(deep) or f < 1e-4 * step:
                    break
                self.theta, self.gripper = saved[0].copy(), saved[1].copy()
                self.root = self.gripper[:2].copy()
                f *= 0.5
            self._equilibrate(before=before)
            done += f
            jump = float(np.max(np.linalg.norm(self.nodes() - before, axis=1)))
            moved = f * (float(np.hypot(d[0], d[1])) + abs(d[2]) * self.Lf)
            if jump > 5.0 * moved + 0.5 * self.ds[0]:
                self._event("snap", float(self.s_nodes[int(np.argmax(np.linalg.norm(
                    self.nodes() - before, axis=1)))]), jump, "the strip jumped to another equilibrium")
        self._check_events(self.t)
        return self.shape()

    def release(self, t: float | None = None, step: float = 2e-3, max_steps: int = 600, watch=None,
                fingers=None) -> np.ndarray:
        """Open the gripper: the clamp goes, the strip lays itself down (overdamped flow under
        gravity and elasticity; nodes stick where they touch down). Returns ``full_shape()``.
        ``watch(nodes)`` is called with the node positions (M+1, 2) after every flow step.
        ``fingers`` = (GripperGeometry, open width m): the open pads are no obstacle here, so the
        flow is watched for them: ``finger_contact`` is how deep (m) the strip swept into them
        (planning.constraints.open_pad_penetration; event ``finger_contact``), 0 when it laid down
        clear of them -- a strip that would have hit a pad is reported, not laid through it."""
        self.t = float(t) if t is not None else self.t
        if not self.held:
            return self.full_shape()
        self.held = False
        self.laid_before_release = float(np.mean(self.contact_mask[:self.N + 1]))
        self.release_heights = self.nodes()[:self.N + 1, 1] - self.h     # the free part when they opened
        self.finger_contact = 0.0
        if fingers is not None:
            from planning.constraints import open_pad_penetration
            geom, width = fingers
            pose, inner = self.gripper.copy(), watch

            def watch(nodes, inner=inner):
                self.finger_contact = max(self.finger_contact, open_pad_penetration(
                    nodes, pose, geom, width, self.dlo.thickness))
                if inner is not None:
                    inner(nodes)
        slip_held = self.slip_total
        self.pre_release_tip = self.tip_position().copy()
        self.theta[self.N:] = self.gripper[2]
        self._event("release", float(self.Lf), 0.0, "gripper opened")
        # viscous drag per node: a free node moves ~``step`` per flow step under its load
        load = np.maximum(self._w, (self.EI / self.Lf ** 2) / self.M)
        kd = load / step
        for _ in range(max_steps):
            before = self.nodes()
            saved = (self.theta.copy(), self.root.copy(), self.anchor.copy(), self.slip.copy(), self.slip_total,
                     self._fn.copy())
            for _ in range(12):
                self._equilibrate(drag=(kd, before[:, 0], before[:, 1]), before=before)
                moved = float(np.max(np.linalg.norm(self.nodes() - before, axis=1)))
                if moved <= 2.0 * step:
                    break
                # the stored bending energy drove it further than one flow step: stiffer drag
                self.theta, self.root, self.anchor, self.slip, self.slip_total, self._fn = (
                    saved[0].copy(), saved[1].copy(), saved[2].copy(), saved[3].copy(), saved[4],
                    saved[5].copy())
                kd = kd * 4.0
            if watch is not None:
                watch(self.nodes())
            if moved < 1e-7:
                break
            if moved < 0.25 * step:
                kd = np.maximum(kd * 0.5, load / step)
        self._equilibrate()
        if self.finger_contact > 0.0:
            self._event("finger_contact", float(self.Lf), self.finger_contact,
                        f"the strip swept {self.finger_contact * 1e3:.1f} mm into the open fingers")
        self.release_slip = self.slip_total - slip_held
        self._check_events(self.t)
        return self.full_shape()

    # -- events ---------------------------------------------------------------------
    def _event(self, kind, s, value, detail=""):
        self.events.append(StripEvent(kind, self.t, float(s), float(value), detail))

    def _latch(self, key: str, active: bool, s: float, value: float, detail: str) -> None:
        if active and key not in self._latched:
            self._latched.add(key)
            self._event("fold" if key.startswith("fold") else key, s, value, detail)
        elif not active:
            self._latched.discard(key)

    def _far_pairs(self, n: int):
        cache = self.__dict__.setdefault("_far_cache", {})
        if n not in cache:
            cache[n] = outcome.far_pairs(self.s_nodes[:n], self.dlo.thickness, self.ds[0])
        return cache[n]

    def fold_checks(self) -> dict[str, tuple[bool, float, float]]:
        """Each fold test -> (active, s where, measure): ``drivers.sim.outcome.fold_checks``."""
        n = self.N + 1 if self.held else self.M + 1
        return outcome.fold_checks(self.nodes()[:n], self.s_nodes[:n], self.theta[: n - 1],
                                   self.curvature()[: n - 2], self.dlo.thickness, self.h, CONTACT_TOL,
                                   self._far_pairs(n))

    def _check_events(self, t: float) -> None:
        self.t = t
        tip_on = self.nodes()[0, 1] <= self.h + CONTACT_TOL
        if tip_on and not self._touched:
            self._touched = True
            self._event("touchdown", 0.0, 0.0, "tip touched the tray")
        if self.slip_total - self._slip_reported >= self.slip_event_threshold:
            self._slip_reported = self.slip_total
            where = float(self.s_nodes[int(np.argmax(self.slip))])
            self._event("slip", where, self.slip_total, f"total slip {self.slip_total * 1e3:.2f} mm")
        for key, (active, where, value) in self.fold_checks().items():
            self._latch(key, active, where, value, key.replace("fold_", "fold: "))

    def info(self) -> dict:
        """Summary for logs: contact span, slip, energy, fold state, solver effort."""
        cm = self.contact_mask
        return {
            "held": self.held,
            "tip": self.tip_position().tolist(),
            "contact_nodes": int(cm.sum()),
            "contact_length": float(np.sum(self.ds[: len(cm) - 1][cm[:-1] & cm[1:]])),
            "slip_total": self.slip_total,
            "bending_energy": self.bending_energy(),
            "folded": self.folded(),
            "newton_iterations": self.last_solve.iterations,
        }
