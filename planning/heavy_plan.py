"""Stages II and III for a strip whose weight shapes it (load ratio beyond
``heavy.GRAVITY_FREE_MAX_LOAD_RATIO``): the heavy-elastica planner the gravity-free one hands over to.

Why not the gravity-free grid's coordinates: a node (phi0, k, L~) maps to a tray force through the
closed form, and the heavy arc shot from the tip with that force is an initial value problem whose
sensitivity grows like exp(L_f sqrt(w L_f / EI)) (about e^12 for raw steak): useless as a planner's
coordinates. Here a node is a boundary value problem instead, solved by trapezoidal collocation
(``solve_arc``: both ends at once, Newton on a dense 2M+3 system, warm-started by the previous node):

    stage II: tip pinned at the target with tangent a = phi(0), no moment there;
    stage III: flat [0, l] on the tray, lift-off at s = l with phi = 0 and no moment (a concentrated
               reaction there, the flat part's weight carried by the tray);
    both:      the clamp angle phi(L_f) = phi_g (vertical: the strip hangs from the fingers) and no
               horizontal tray force (R_x = 0: the contact needs no friction at all).

So each stage has one coordinate (a, then l) and the path runs a = pi/2 -> 0, then l = 0 -> as far
as the fingers allow: the planner's own stage order (DESIGN §5), with the gripper pose the result of
each node's solve. With w -> 0 a node is the gravity-free elastica with the force axis vertical
(psi = pi/2), modulus k = sin((pi/2 - a)/2) and period L~ = 4 (L_f - l) (the clamp at the first
vertical tangent): that limit is what the node's k, s0, L~, psi carry in the plan JSON (so the
gravity-free readers of a plan see the shape the node tends to), the heavy data is in
``meta.gravity.heavy``.

Constraints per node: the tray force pushes (R_y > 0) and lies in the friction cone with the flat
part's weight added to the normal force; stability from the discrete energy Hessian
(``heavy.stability``, pinned tip and clamp); no penetration (min y over the arc); no self-crossing
and no curl; the smallest bend radius; the contact force limit; fingers, tilt, workspace and the
reach envelope as the gravity-free planner checks them; then the exact IK along the whole path.
Deterministic: fixed steps and Newton iteration counts, no clock.
"""
from __future__ import annotations

import math
import time
import dataclasses
from dataclasses import dataclass

import numpy as np

from planning import constraints as C
from planning import heavy as hv
from planning import stages as S

M_DEFAULT = 100         # collocation intervals per arc
NEWTON_MAX = 30
# the largest gripper move between heavy nodes, in grid steps dxyz (a longer step is halved)
HEAVY_STEP_DXYZ = 3.0
HEAVY_V_PLACE = 0.01     # m/s, the TCP speed in stages II and III (``plan`` says why)


class HeavyError(RuntimeError):
    pass


@dataclass(frozen=True)
class Arc:
    """One solved node in the rightward frame relative to its contact: s from s_a to L_f."""

    stage: int
    a: float                 # phi(0) (stage II) or l (stage III)
    s: np.ndarray            # (M+1,)
    phi: np.ndarray
    m: np.ndarray            # bending moment EI kappa, N m
    x: np.ndarray            # relative to the contact point (tip or lift-off)
    y: np.ndarray
    R: np.ndarray            # (2,) tray force on the rod at the contact, N
    residual: float
    iterations: int

    @property
    def kappa_max(self) -> float:
        return float(np.max(np.abs(self.m)))


def _residual(z, a, phi_g, wb, rx, M):
    """Nondimensional collocation residual. z = (phi_0..M, m_0..M, Ry); s in [0, 1], m in EI / L_s,
    R in EI / L_s^2, w in EI / L_s^3. Returns (F, parts for the Jacobian)."""
    h = 1.0 / M
    ph, m, ry = z[:M + 1], z[M + 1:2 * M + 2], z[-1]
    sb = np.linspace(0.0, 1.0, M + 1)
    c, sn = np.cos(ph), np.sin(ph)
    f = c * (ry - wb * sb) - sn * rx
    df_dph = -sn * (ry - wb * sb) - c * rx
    F = np.empty(2 * M + 3)
    F[:M] = ph[1:] - ph[:-1] - h / 2 * (m[1:] + m[:-1])
    F[M:2 * M] = m[1:] - m[:-1] - h / 2 * (f[1:] + f[:-1])
    F[2 * M] = ph[0] - a
    F[2 * M + 1] = m[0]
    F[2 * M + 2] = ph[M] - phi_g
    return F, (df_dph, c)


def _newton_step(F, parts, M):
    """The Newton step of the collocation system: a banded solve (unknowns interleaved per node,
    bandwidths 3 and 1) bordered by the tray force's column and the clamp angle's row. Dense BLAS
    would be ~100x slower on a shared host (its threads) and is no faster alone."""
    from scipy.linalg import solve_banded

    df, c = parts
    h = 1.0 / M
    n = 2 * M + 2
    ab = np.zeros((5, n))            # ab[1 + i - j, j] = A[i, j] (lower 3, upper 1)

    def put(i, j, v):
        ab[1 + i - j, j] = v
    rhs = np.zeros((n, 2))
    put(0, 0, 1.0)
    rhs[0, 0] = -F[2 * M]
    put(1, 1, 1.0)
    rhs[1, 0] = -F[2 * M + 1]
    i = np.arange(M)
    rp, rm = 2 + 2 * i, 3 + 2 * i      # the interval's phi and m equations
    cp0, cm0, cp1, cm1 = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
    ab[1 + rp - cp0, cp0] = -1.0
    ab[1 + rp - cp1, cp1] = 1.0
    ab[1 + rp - cm0, cm0] = -h / 2
    ab[1 + rp - cm1, cm1] = -h / 2
    ab[1 + rm - cm0, cm0] = -1.0
    ab[1 + rm - cm1, cm1] = 1.0
    ab[1 + rm - cp0, cp0] = -h / 2 * df[:-1]
    ab[1 + rm - cp1, cp1] = -h / 2 * df[1:]
    rhs[rp, 0] = -F[:M]
    rhs[rm, 0] = -F[M:2 * M]
    rhs[rm, 1] = -h / 2 * (c[1:] + c[:-1])       # the column of Ry
    u = solve_banded((3, 1), ab, rhs)
    # clamp row: d(phi_M) + 0 = -F_end, with u = u1 - r u2
    r = (u[2 * M, 0] + F[2 * M + 2]) / u[2 * M, 1]
    du = u[:, 0] - r * u[:, 1]
    return np.concatenate([du[0::2], du[1::2], [r]])


def _newton(z, a, phi_g, wb, rx, M, tol=1e-11, max_iter=NEWTON_MAX):
    F, parts = _residual(z, a, phi_g, wb, rx, M)
    nrm = float(np.max(np.abs(F)))
    it = 0
    while nrm > tol and it < max_iter:
        it += 1
        dz = _newton_step(F, parts, M)
        if not np.all(np.isfinite(dz)):
            break
        # damped: no tangent turns by more than 0.5 rad in one step; halve while the residual grows
        t = min(1.0, 0.5 / max(float(np.max(np.abs(dz[:M + 1]))), 1e-12))
        for _ in range(12):
            z1 = z + t * dz
            F1, p1 = _residual(z1, a, phi_g, wb, rx, M)
            n1 = float(np.max(np.abs(F1)))
            if n1 < nrm or t < 1e-3:
                break
            t *= 0.5
        z, F, parts, nrm = z1, F1, p1, n1
    return z, nrm, it


def _arc_from(z, stage, a, s_a, L_f, EI, M, rx) -> Arc:
    Ls = L_f - s_a
    ph, mb, ry = z[:M + 1], z[M + 1:2 * M + 2], z[-1]
    h = Ls / M
    c, sn = np.cos(ph), np.sin(ph)
    x = np.concatenate([[0.0], np.cumsum(h / 2 * (c[1:] + c[:-1]))])
    y = np.concatenate([[0.0], np.cumsum(h / 2 * (sn[1:] + sn[:-1]))])
    return Arc(stage=stage, a=a, s=s_a + np.linspace(0.0, Ls, M + 1), phi=ph.copy(), m=mb * EI / Ls,
               x=x, y=y, R=np.array([rx * EI / Ls ** 2, ry * EI / Ls ** 2]), residual=0.0, iterations=0)


def solve_arc(stage: int, a: float, *, EI: float, w: float, L_f: float, phi_g: float = math.pi / 2,
              Rx: float = 0.0, guess: Arc | None = None, M: int = M_DEFAULT, ramp: int = 10) -> Arc:
    """The heavy node (stage, a) with the clamp at angle ``phi_g`` (rightward frame).

    Newton from ``guess`` (the previous node); without a guess, or where that fails, from the
    weightless strip (a linear tangent) with the weight ramped up in ``ramp`` geometric steps."""
    s_a = 0.0 if stage == 2 else float(a)
    a_ang = float(a) if stage == 2 else 0.0
    Ls = L_f - s_a
    if Ls <= 0.0:
        raise HeavyError(f"stage III: laid length {a:.4f} m leaves no suspended arc")
    wb = w * Ls ** 3 / EI
    rxb = Rx * Ls ** 2 / EI
    tol = 1e-11
    if guess is not None:
        Lg = guess.s[-1] - guess.s[0]
        z0 = np.concatenate([np.interp(np.linspace(0, 1, M + 1), (guess.s - guess.s[0]) / Lg, guess.phi),
                             np.interp(np.linspace(0, 1, M + 1), (guess.s - guess.s[0]) / Lg, guess.m) * Ls / EI,
                             [guess.R[1] * Ls ** 2 / EI]])
        z0[:M + 1] += np.linspace(a_ang - z0[0], phi_g - z0[M], M + 1)   # the new end angles
        z, nrm, it = _newton(z0, a_ang, phi_g, wb, rxb, M)
        if nrm <= tol * 10:
            arc = _arc_from(z, stage, a, s_a, L_f, EI, M, rxb)
            return _with(arc, nrm, it)
    z = np.concatenate([np.linspace(a_ang, phi_g, M + 1), np.full(M + 1, phi_g - a_ang), [1.0]])
    its = 0
    # the weight up by at most 50 % a step (a meat-soft strip's w is 10^3-10^4 EI / L_s^3)
    ramp = max(ramp, math.ceil(math.log(max(wb, 1e-3) / 1e-3) / math.log(1.5)) + 1)
    reached = 0.0
    for wi in ([0.0] + list(np.geomspace(1e-3, wb, ramp)) if wb > 1e-3 else [wb]):
        z, nrm, it = _newton(z, a_ang, phi_g, float(wi), rxb, M)
        its += it
        if nrm > tol * 10:
            break
        reached = float(wi)
    if nrm > tol * 10:
        # the family (clamp at phi_g, R_x fixed, tip moment-free) folds in the weight: on the
        # vertical-clamp stage II family at load ratio ~3200-3600 for every tip angle tried (finer
        # weight steps and 2-3x the intervals move it by < 10 %), so no continuation gets past it
        raise HeavyError(f"stage {'II' if stage == 2 else 'III'} node {a:.4f}: the heavy arc did not converge "
                         f"(residual {nrm:.2g}; the weight continuation stopped at load ratio "
                         f"{reached * (L_f / Ls) ** 3:.0f} of {w * L_f ** 3 / EI:.0f}: past its fold this node "
                         f"family has no equilibrium)")
    return _with(_arc_from(z, stage, a, s_a, L_f, EI, M, rxb), nrm, its)


def _with(arc: Arc, res: float, it: int) -> Arc:
    return Arc(**{**arc.__dict__, "residual": float(res), "iterations": int(it)})


def weightless_limit(stage: int, a: float, L_f: float) -> tuple[float, float]:
    """(k, L~) of the gravity-free elastica a node tends to as w -> 0 (module doc)."""
    if stage == 2:
        return math.sin((math.pi / 2 - float(a)) / 2), 4.0 * L_f
    return math.sin(math.pi / 4), 4.0 * (L_f - float(a))


# ------------------------------------------------------------------ shapes and checks

def node_shape(arc: Arc, setup: S.Setup) -> np.ndarray:
    """(101, 3) samples s = 0..L_f in the job's plane (flat part included, mirrored for left)."""
    L_f, sg = setup.L_f, setup.sign
    s = np.linspace(0.0, L_f, S.N_SHAPE)
    l = 0.0 if arc.stage == 2 else arc.a
    flat = (s <= l) if arc.stage == 3 else np.zeros(len(s), dtype=bool)   # stage II: the tip's own angle
    x = np.where(flat, s, l + np.interp(s, arc.s, arc.x))
    y = np.where(flat, 0.0, np.interp(s, arc.s, arc.y))
    ph = np.where(flat, 0.0, np.interp(s, arc.s, arc.phi))
    out = np.empty((S.N_SHAPE, 3))
    out[:, 0] = setup.x_tip + sg * x
    out[:, 1] = setup.h + y
    out[:, 2] = ph if sg > 0 else math.pi - ph
    return out


def batch_of(arcs: list, setup: S.Setup) -> S.Batch:
    """The nodes as a stage batch (gravity-free-limit k, L~, psi; the heavy shapes)."""
    n = len(arcs)
    st = arcs[0].stage
    lim = [weightless_limit(a.stage, a.a, setup.L_f) for a in arcs]
    k = np.array([max(v[0], 1e-3) for v in lim])
    Lt = np.array([v[1] for v in lim])
    shape = np.stack([node_shape(a, setup) for a in arcs])
    l = np.array([a.a if a.stage == 3 else 0.0 for a in arcs])
    return S.Batch(stage=st, k=k, Lt=Lt, l=l, phi0=shape[:, 0, 2], shape=shape,
                   psi=np.full(n, math.pi / 2), suspended=setup.L_f - l,
                   frame=np.tile(setup.plane_frame(), (n, 1)), s0=setup.s0_frac * Lt)


def node_check(arc: Arc, shape: np.ndarray, setup: S.Setup, *, EI: float, w: float, tol: C.Tolerances,
               contact_force_limit: float, mu: float) -> str | None:
    """The model's own constraints of one heavy node (the geometric cell checks are ``cell_codes``)."""
    Rx, Ry = (float(v) for v in arc.R)
    laid = arc.a if arc.stage == 3 else 0.0
    normal = Ry + w * laid
    if arc.stage == 2 and not Ry > 0.0:
        return f"friction: the tip does not push on the tray (R_y {Ry:.3g} N)"
    if arc.stage == 3 and Ry < 0.0:
        return f"friction: the tray would pull the strip down at the lift-off (R_y {Ry:.3g} N): it lifts off earlier"
    cone = math.tan(max(math.atan(mu) - tol.friction_margin, 0.0))
    if abs(Rx) > cone * normal + 1e-12:
        return f"friction: |R_x| {abs(Rx):.3g} N beyond the cone's {cone * normal:.3g} N"
    if math.hypot(Rx, Ry) > contact_force_limit:
        return f"contact force: {math.hypot(Rx, Ry):.3g} N beyond the food's {contact_force_limit:.3g} N"
    pen = float(np.min(shape[:, 1])) - setup.h
    if pen < -C.PEN_TOL:
        return f"penetration: the heavy arc dips {-pen * 1e3:.2f} mm into the tray"
    r = C.self_intersection(shape) or C.curl(shape, tol.max_turn)
    if r:
        return r
    r_min = tol.bend_radius_factor * float(setup.job.dlo.thickness)
    kmax = arc.kappa_max / EI
    if kmax * r_min > 1.0:
        return f"bend radius: {1.0 / kmax * 1e3:.1f} mm, below {r_min * 1e3:.1f} mm"
    ha = hv.HeavyArc(s=arc.s, x=arc.x, y=arc.y, phi=arc.phi, kappa=arc.m / EI)
    lam = hv.stability(ha, EI=EI, w=w, pinned_tip=True)
    if not lam > 1e-6:
        return f"stability: the heavy arc is not a local energy minimum (lowest Hessian eigenvalue {lam:.3g})"
    return None


def cell_codes(setup: S.Setup, batch: S.Batch, tol: C.Tolerances, tcp_offset: float,
               q1_ref: float | None = -1.7832) -> tuple[np.ndarray, np.ndarray]:
    """Fingers, tool tilt, workspace and reach envelope (as ``constraints.batch_codes`` checks them):
    (codes, finger heights)."""
    job, geom = setup.job, setup.geometry
    code = np.zeros(len(batch), dtype=np.int8)

    def mark(bad, c):
        nonlocal code
        code = np.where((code == C.OK) & bad, c, code).astype(np.int8)

    low = C._outline(batch.gripper, geom.gripper, job.dlo.thickness)[..., 1].min(axis=(1, 2)) - setup.h
    mark(low < job.clearance + C.SEARCH_MARGIN, C.FINGERS)
    mark(C._strip_in_gripper(batch.shape, geom.gripper, job.dlo.thickness), C.FINGERS)
    gphi = batch.gripper[:, 2]
    lean = (gphi - math.pi / 2) * setup.sign
    mark((lean > tol.back_tilt + 1e-9) | (np.sin(gphi) <= 0.0), C.TILT)
    p, z = S.tcp_positions_axes(setup, batch)
    box = np.asarray(geom.workspace, dtype=float)
    mark(np.any(p < box[:3], axis=1) | np.any(p > box[3:], axis=1), C.WORKSPACE)
    mark(~C.reach_envelope(p, z, tcp_offset, tol.reach_margin, 2.0 * tol.wrist_margin, q1_ref), C.REACH)
    return code, low


# ------------------------------------------------------------------ the path

@dataclass
class HeavyPath:
    arcs: list               # Arc per node, in path order
    reasons: list            # why the path ended (str)
    solve_s: list            # process time per node solve, s
    solves: int


def heavy_path(setup: S.Setup, *, EI: float, w: float, dphi: float, dl: float, tol: C.Tolerances,
               tcp_offset: float, contact_force_limit: float, mu: float, a_from: float | None = None,
               l_from: float | None = None, phi_g: float = math.pi / 2, M: int = M_DEFAULT,
               max_step: float | None = None, dl_min: float | None = None) -> HeavyPath:
    """The heavy nodes from the touch to as far as the strip can be laid.

    Stage II from a = pi/2 (or ``a_from``) down to 0 in steps of ``dphi``, then stage III from l = 0
    (or ``l_from``) in steps of ``dl``; a step whose gripper moves more than ``max_step`` is halved
    (the arm follows the nodes in straight lines). The path stops at the first node that fails a
    check (a stage II node that fails stops the plan: ``HeavyError``). The branch starts at
    a = pi/4, solved by continuation in the weight, and is continued up toward the touch."""
    L_f = setup.L_f
    max_step = max_step or 0.01 * setup.job.dlo.length
    dl_min = dl_min or dl / 16
    times, solves = [], 0

    def solve(stage, a, guess):
        nonlocal solves
        t0 = time.process_time()
        arc = solve_arc(stage, a, EI=EI, w=w, L_f=L_f, phi_g=phi_g, guess=guess, M=M)
        times.append(time.process_time() - t0)
        solves += 1
        return arc

    def check(arc):
        sh = node_shape(arc, setup)
        r = node_check(arc, sh, setup, EI=EI, w=w, tol=tol, contact_force_limit=contact_force_limit, mu=mu)
        if r:
            return r
        b = batch_of([arc], setup)
        code, _ = cell_codes(setup, b, tol, tcp_offset)
        return None if code[0] == C.OK else C.CODES[int(code[0])]

    def grip(arc):
        return np.array([arc.x[-1] + (arc.a if arc.stage == 3 else 0.0), arc.y[-1], arc.phi[-1]])

    arcs2 = []
    if l_from is None:
        # the branch's middle, then up toward the touch (the straight column is the pitchfork: stop
        # at the first a whose solve fails or whose node is invalid) and down to a = 0
        a_top = math.pi / 2 if a_from is None else float(a_from)
        mid = min(math.pi / 4, a_top)
        start = solve(2, mid, None)
        up = []
        a, g = mid, start
        while a + dphi < a_top - 1e-9:
            a += dphi
            try:
                g = solve(2, a, g)
            except HeavyError:
                break
            if check(g):
                break
            up.append(g)
        arcs2 = up[::-1]
        r = check(start)
        if r:
            raise HeavyError(f"stage II at phi(0) = {mid:.3f}: {r}")
        arcs2.append(start)
        a, g = mid, start
        while a > 1e-12:
            a_next = max(a - dphi, 0.0)
            while True:
                nxt = solve(2, a_next, g)
                if np.linalg.norm(grip(nxt)[:2] - grip(g)[:2]) <= max_step or a - a_next < dphi / 16:
                    break
                a_next = (a + a_next) / 2
            r = check(nxt)
            if r:
                raise HeavyError(f"stage II at phi(0) = {a_next:.3f}: {r}")
            arcs2.append(nxt)
            a, g = a_next, nxt
        # the top of the path in the same step control, from the touch side
        if not arcs2:
            raise HeavyError("stage II: no heavy node")
        guess3 = arcs2[-1]
        l = 0.0
    else:
        guess3 = None
        l = float(l_from)
    arcs3, reasons = [], []
    g = guess3
    step = 0.0                 # the first stage III node is l itself (the last stage II shape, or l_from)
    while True:
        l_next = l + step
        r, nxt = None, None
        if l_next >= L_f - 1e-6:
            r = "no suspended arc left"
        else:
            try:
                nxt = solve(3, l_next, g)
                if g is not None and step > dl_min and np.linalg.norm(grip(nxt)[:2] - grip(g)[:2]) > max_step:
                    step = max(step / 2, dl_min)          # the arm moves in straight lines between nodes
                    continue
                r = check(nxt)
            except HeavyError as e:
                r = str(e)
        if r:
            if step > dl_min * (1 + 1e-9):
                step = max(step / 2, dl_min)              # close in on the end: the goal band is thin
                continue
            reasons.append(f"stage III at l = {l_next:.4f} m: {r}")
            break
        arcs3.append(nxt)
        g, l = nxt, l_next
        step = dl if step == 0.0 else min(dl, 2 * step)
    if l_from is None:
        arcs3 = arcs3[1:]      # l = 0 is the last stage II node's shape (a = 0)
    return HeavyPath(arcs=arcs2 + arcs3, reasons=reasons, solve_s=times, solves=solves)


# ------------------------------------------------------------------ the plan

def plan(planner, obs, replan: bool, t0: float | None = None):
    """The whole plan for a heavy strip, in the gravity-free planner's types and JSON keys
    (``Planner._plan`` hands a strip past the gravity-free threshold here). Stage I is the planner's
    own search (the hanging strip is straight under its weight too); stages II and III are
    ``heavy_path``; IK, timing and the meta as the planner makes them, ``meta.gravity.heavy`` added."""
    from planning.plan import Plan
    from planning.planner import PlanningError, _boundaries, _Stage1

    t0 = time.perf_counter() if t0 is None else t0
    c0 = time.process_time()
    job, setup, st = planner.job, planner.setup, planner.settings
    d = job.dlo
    EI, w = float(d.EI), hv.weight_per_length(d)
    a_from = l_from = None
    if obs.stage == 2:
        a_from = float(obs.phi0) if setup.sign > 0 else math.pi - float(obs.phi0)
    elif obs.stage == 3:
        l_from = float(obs.l)
    # the hanging part's boundary layer at the clamp is L_f / sqrt(load ratio) long: three intervals in it
    M = max(M_DEFAULT, math.ceil(3.0 * math.sqrt(w * setup.L_f ** 3 / EI)))
    try:
        path = heavy_path(setup, EI=EI, w=w, M=M, dphi=st.dphi, dl=st.dl * d.length, tol=st.tol,
                          max_step=HEAVY_STEP_DXYZ * st.dxyz * d.length, dl_min=st.finish_dl * d.length / 2,
                          tcp_offset=planner.tcp_offset, contact_force_limit=float(d.contact_force_limit),
                          mu=float(job.surface.mu), a_from=a_from, l_from=l_from)
    except HeavyError as e:
        raise PlanningError(f"heavy elastica: {e}") from None
    if not path.arcs:
        raise PlanningError(f"heavy elastica: no stage III node ({'; '.join(path.reasons)})")
    heavy_cpu = time.process_time() - c0
    nodes1 = []
    stats = {"expansions": {}, "evaluated": {}, "repairs": 0}
    if obs.stage == 1:
        s1 = _Stage1(planner, np.asarray(obs.gripper, dtype=float), setup.touch_gripper_tray())
        cfgs1 = planner._smooth1(s1, planner._search1(s1))
        nodes1 = S.nodes_from_batch(setup, S.stage1(setup, np.array(cfgs1)), 4.0 * setup.L_f)
        stats["expansions"]["I"], stats["evaluated"]["I"] = s1.expansions, s1.evaluated
    n23 = []
    for stage in (2, 3):
        arcs = [a for a in path.arcs if a.stage == stage]
        if arcs:
            n23 += S.nodes_from_batch(setup, batch_of(arcs, setup))
    nodes = nodes1 + n23
    q_start, pinned = planner._ik_seed(obs, replan)
    bad = planner._ik_branches(nodes, q_start, pinned)   # the model's checks were made per node
    if bad is not None:
        i, reason = bad
        n = nodes[i]
        raise PlanningError(reason, f"stage {n.stage} node {i} of the heavy plan (gripper "
                                    f"{', '.join(f'{v:.3f}' for v in n.gripper)})")
    # a soft strip follows a moving clamp with a lag (its slowest bending mode is ~1 rad/s for meat):
    # stages II and III at HEAVY_V_PLACE (the MuJoCo cable, which has the dynamics the quasi-static rod
    # lacks, driven through the steak's plan: at 0.05 m/s its tip slid 3.3 mm by stage II node 24, at
    # 0.03 m/s it lagged 2-3 mm, at 0.01 m/s it stayed within 0.6 mm and did not slide)
    kept = planner.settings
    planner.settings = dataclasses.replace(kept, v_place=min(kept.v_place, HEAVY_V_PLACE))
    try:
        planner._assign_times(nodes)
    finally:
        planner.settings = kept
    stats["expansions"]["II+III"] = stats["evaluated"]["II+III"] = path.solves
    ts = np.array(path.solve_s) if path.solve_s else np.zeros(1)
    grav = hv.gravity_meta(d)
    grav["heavy"] = {
        "model": "heavy elastica, trapezoidal collocation (planning/heavy_plan.py): tip pinned (II) or "
                 "lift-off on the tray (III), clamp angle fixed, no horizontal tray force",
        "clamp_angle": math.pi / 2, "collocation_intervals": M, "v_place_m_per_s": min(st.v_place, HEAVY_V_PLACE), "w_N_per_m": w,
        "solves": path.solves, "solve_cpu_s_p50": float(np.percentile(ts, 50)),
        "solve_cpu_s_p95": float(np.percentile(ts, 95)), "cpu_s": heavy_cpu,
        "ended_by": path.reasons[-1] if path.reasons else "",
        "nodes": [{"index": len(nodes1) + j, "stage": a.stage, "a": float(a.a), "R": [float(v) for v in a.R],
                   "normal_N": float(a.R[1] + w * (a.a if a.stage == 3 else 0.0)),
                   "min_bend_radius_m": float(EI / max(a.kappa_max, 1e-12)), "residual": a.residual}
                  for j, a in enumerate(path.arcs)],
    }
    last = nodes[-1]
    fh = float(C.finger_height(last.gripper, planner.geometry.gripper, d.thickness, setup.h)[0])
    laid = float(last.l) if last.stage == 3 else 0.0
    fmax = max(float(np.hypot(*a.R)) for a in path.arcs)
    end = {"goal_reached": bool(last.stage == 3 and fh <= job.clearance + st.goal_tol * d.length),
           "finger_height_m": fh, "laid_length_m": laid, "suspended_m": setup.L_f - laid,
           "min_bend_radius_m": st.tol.bend_radius_factor * d.thickness,
           "max_contact_force_N": fmax, "contact_force_limit_N": float(d.contact_force_limit),
           "contact_force_source": d.contact_force_source, "crush_force_N": d.crush_force}
    if d.crush_force is not None:
        end["crush_pressure_Pa"] = float(d.crush_pressure)
        end["contact_area_m2"] = float(d.contact_area)
        end["crush_ratio"] = fmax / d.crush_force
    if path.reasons:
        end["blocked_by"] = path.reasons[-1]
    fing = [float(C.finger_height(n.gripper, planner.geometry.gripper, d.thickness, setup.h)[0]) - job.clearance
            for n in nodes]
    cone = math.atan(job.surface.mu) - st.tol.friction_margin
    meta = {
        "planning_time_s": time.perf_counter() - t0, "replan": replan, "from_stage": obs.stage,
        "nodes_per_stage": {str(s_): sum(1 for n in nodes if n.stage == s_) for s_ in (1, 2, 3)},
        # stability_m is the gravity-free rule's length margin (c_PC L~ - suspended), which a heavy arc has
        # not: its own margin is the discrete Hessian's lowest eigenvalue (scaled by L / EI, > 0 stable)
        "margins": {"stability_m": float("nan"),
                    "stability_heavy_min_eigenvalue": min(
                        hv.stability(hv.HeavyArc(s=a.s, x=a.x, y=a.y, phi=a.phi, kappa=a.m / EI), EI=EI, w=w)
                        for a in path.arcs),
                    "friction_rad": min(cone - math.atan2(abs(a.R[0]), a.R[1] + w * (a.a if a.stage == 3 else 0.0))
                                        for a in path.arcs),
                    "finger_clearance_m": min(fing),
                    "penetration_m": min(float(np.min(n.shape[:, 1])) - setup.h for n in n23)},
        "search": stats,
        "grid": {"dxyz": st.dxyz * d.length, "dyaw": st.dyaw, "dphi": st.dphi, "dLt": st.dLt * d.length,
                 "dk": st.dk, "dl": st.dl * d.length,
                 "heavy_max_gripper_step": HEAVY_STEP_DXYZ * st.dxyz * d.length},
        "weight": st.weight, "observed": None, "goal": "", "end": end,
        "stage_boundaries": _boundaries(nodes), "gravity": grav,
    }
    planner._last_nodes = nodes
    return Plan(job=job, nodes=nodes, direction=job.direction, meta=meta)
