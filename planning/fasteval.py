"""Per-k tables of the unit-period elastica for fast batched shape evaluation.

An inflectional elastica with its tip at an inflection scales with its period:
(x, y)(s; k, L~) = L~ (x, y)(s / L~; k, 1), phi(s; k, L~) = phi(s / L~; k, 1). So
one table per (k, direction) of the tip-local shape (tip at the origin,
phi(0) = 0) over w = s / L~ in [0, W_MAX] gives every stage II/III shape by a
gather, a linear interpolation, a scale and a rotation: a few hundred ns per point
instead of the closed form's elliptic functions.

Rows are indexed by ik with k = ik * K_STEP (the planner's grid, ik >= 1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from planning import elastica
from planning.stability import K_MAX, K_STEP
from planning.stability import _table as _cpc_table

W_MAX = 1.0        # stability needs s / L~ < c_PC(k) < 0.958
N_W = 1025         # linear interpolation error ~ 2e-6 L~ at k = 0.9
N_SI = 129         # polyline resolution of the self-intersection scan (ratio rounded down by < 1/128)


@dataclass(frozen=True)
class KTable:
    ks: np.ndarray          # (nk,) k per row; row i has k = (i + 1) K_STEP
    x: np.ndarray           # (nk, N_W) tip-local unit-period coordinates
    y: np.ndarray
    phi: np.ndarray
    kappa: np.ndarray       # curvature * L~
    c_pc: np.ndarray        # (nk,) stability ratio
    si_ratio: np.ndarray    # (nk,) s / L~ of the first self-crossing (inf when none below W_MAX)
    dw: float
    xyphi: np.ndarray = None  # (nk, N_W, 3) the same three columns interleaved: one gather per lookup
    kappa_max: np.ndarray = None  # (nk, N_W) max |kappa| L~ over [0, w]: the bend-radius check is one gather

    def max_curvature(self, k, ratio) -> np.ndarray:
        """Upper bound of max |kappa| L~ over w in [0, ratio] for any k between grid rows: the
        next sample at or beyond ``ratio`` and the larger of the two enclosing rows (the prefix
        maximum grows with w by construction, and with k since kappa_max = 8 k K(k) / L~)."""
        # (np.minimum/np.maximum: np.clip's values at a fraction of its call overhead)
        kf = np.minimum(np.maximum(np.asarray(k, dtype=float) / K_STEP - 1.0, 0.0), len(self.ks) - 1.0)
        lo = np.floor(kf + 1e-9).astype(int)
        hi = np.minimum(np.ceil(kf - 1e-9).astype(int), len(self.ks) - 1)
        j = np.minimum(np.maximum(np.ceil(np.asarray(ratio, dtype=float) / self.dw).astype(int), 0), N_W - 1)
        return np.maximum(self.kappa_max[lo, j], self.kappa_max[np.maximum(hi, lo), j])

    def row(self, k) -> np.ndarray:
        """Row index of grid values k (rounded to the grid)."""
        return np.minimum(np.maximum(np.rint(np.asarray(k) / K_STEP).astype(int) - 1, 0), len(self.ks) - 1)

    def sample(self, rows, ratio, n: int = 101):
        """Tip-local unit-period (x, y, phi) at w = ratio * i / (n - 1): arrays (N, n)."""
        rows = np.asarray(rows)
        w = np.asarray(ratio, dtype=float)[:, None] * np.linspace(0.0, 1.0, n)[None, :]
        f = np.clip(w / self.dw, 0.0, N_W - 1 - 1e-9)
        j = f.astype(int)
        t = f - j
        r = rows[:, None]

        def lerp(a):
            return a[r, j] * (1.0 - t) + a[r, j + 1] * t

        return lerp(self.x), lerp(self.y), lerp(self.phi)


def _polyline_first_crossing(x: np.ndarray, y: np.ndarray) -> int | None:
    """Index of the first segment that crosses an earlier non-adjacent one, else None."""
    p = np.stack([x, y], axis=-1)
    a, b = p[:-1], p[1:]
    n = len(a)
    i, j = np.triu_indices(n, k=2)
    d1 = b[i] - a[i]
    d2 = b[j] - a[j]
    r = a[j] - a[i]
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    ok = np.abs(cross) > 1e-15
    t = np.where(ok, (r[:, 0] * d2[:, 1] - r[:, 1] * d2[:, 0]) / np.where(ok, cross, 1.0), -1.0)
    u = np.where(ok, (r[:, 0] * d1[:, 1] - r[:, 1] * d1[:, 0]) / np.where(ok, cross, 1.0), -1.0)
    hit = ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    if not hit.any():
        return None
    return int(j[hit].min())


def first_self_crossing(k: float, direction: str = "right", w_max: float = W_MAX) -> float:
    """s / L~ where the arc from an inflection tip first crosses itself (inf if not before w_max).

    Below k = sin(pi/4) the tangent stays inside an open half-plane (|theta| <= 2 asin k
    < pi/2 around the axis), so the arc is monotone along the axis and cannot cross.
    """
    if k < np.sin(np.pi / 4):
        return float("inf")
    w = np.linspace(0.0, w_max, N_SI)
    sh = elastica.shape(k, elastica.inflection_phase(1.0, direction), 1.0, w)
    # no crossing before the tangent has swept pi (the same half-plane argument along the arc)
    spread = np.maximum.accumulate(sh.phi) - np.minimum.accumulate(sh.phi)
    if spread[-1] < np.pi:
        return float("inf")
    j = _polyline_first_crossing(sh.x, sh.y)
    return float("inf") if j is None else float(w[j])


@lru_cache(maxsize=4)
def table(direction: str) -> KTable:
    """The per-k table for a rolling direction (once per process; kept on disk between processes
    by planning.tablecache: a fresh ``dlo-cell plan`` loads it instead of ~1 s of elliptic functions)."""
    from planning import tablecache
    ks, cpc = _cpc_table(K_STEP, K_MAX)
    w = np.linspace(0.0, W_MAX, N_W)

    def build():
        sh = elastica.shape(ks[:, None], elastica.inflection_phase(1.0, direction), 1.0, w[None, :])
        si = np.array([first_self_crossing(float(k), direction) for k in ks])
        return {"x": sh.x, "y": sh.y, "phi": sh.phi, "kappa": sh.kappa, "si": si}
    t = tablecache.load_or_build(f"ktable-{direction}", (K_STEP, K_MAX, W_MAX, N_W, N_SI), build)
    x, y, phi, kappa = (np.ascontiguousarray(t[n]) for n in ("x", "y", "phi", "kappa"))
    if np.any(x[:, 0] != 0.0) or np.any(y[:, 0] != 0.0) or np.any(phi[:, 0] != 0.0):
        # codes23 takes stage III's flat samples (w = 0) from the table: the tip-local origin
        raise RuntimeError(f"per-k table ({direction}): the w = 0 sample is not the tip-local origin")
    return KTable(ks=ks, x=x, y=y, phi=phi, kappa=kappa, c_pc=cpc, si_ratio=t["si"], dw=w[1] - w[0],
                  xyphi=np.ascontiguousarray(np.stack([x, y, phi], axis=-1)),
                  kappa_max=np.maximum.accumulate(np.abs(kappa), axis=1))


@lru_cache(maxsize=64)
def _grid_s(L_f: float, n: int = 101) -> np.ndarray:
    """The stage builders' arclength samples (stages._s_grid), made once per free length."""
    s = np.linspace(0.0, L_f, n)
    s.flags.writeable = False
    return s


def _local(tab: KTable, kf, w):
    """stages._local(fast=True) on the interleaved table: the same gathers and blends (bit for
    bit), np.clip's values by np.minimum/np.maximum, the between-rows blend only for off-grid k.
    ``kf``: the fractional table row of each k, min(max(k / K_STEP - 1, 0), nk - 1)."""
    nk = len(tab.ks)
    r0 = np.minimum(kf.astype(int), nk - 2)
    tk = kf - r0
    tk[tk < 1e-9] = 0.0
    f = np.minimum(np.maximum(w / tab.dw, 0.0), N_W - 1 - 1e-9)
    j = f.astype(int)
    t = (f - j)[..., None]
    flat = tab.xyphi.reshape(-1, 3)
    idx = r0[:, None] * N_W + j
    out = np.take(flat, idx, axis=0)
    out += (np.take(flat, idx + 1, axis=0) - out) * t
    if tk.any():
        idx += N_W
        hi = np.take(flat, idx, axis=0)
        hi += (np.take(flat, idx + 1, axis=0) - hi) * t
        out += (hi - out) * tk[:, None, None]
    return out[..., 0], out[..., 1], out[..., 2]


def codes23(setup, stage: int, a, k, Lt, tol, tcp_offset: float = 0.174, q1_ref: float | None = -1.7832):
    """The search's evaluation of stage II (``a`` = phi(0)) or III (``a`` = l) configurations in one
    pass: ``(codes, finger heights, gripper (N, 3))``, the same values, bit for bit, as
    ``constraints.batch_codes(setup, stages.stage2/3(setup, a, k, Lt), tol, tcp_offset, q1_ref,
    with_fingers=True)`` and that batch's ``gripper`` (tests/test_elastica.py compares them on
    random grids of every bundled job; planning.planner uses this unless PlannerSettings.fast_eval
    is off).

    Why it is cheaper: the shape stays three (N, 101) arrays (no Batch, no per-node frame rows);
    the finger outline's lowest corner without the (N, 3, 4, 2) polygon; c_PC's conservative
    rounding only for off-grid k; and a check that can no longer change a configuration's code
    (an earlier one failed: the code is the first failing check) is skipped for it: the strip in
    the fingers (N x 100 points), the TCP and reach envelope run on the configurations still OK.
    """
    from planning import constraints as C
    from planning import elastica, stability
    from planning.stages import _base_T_tray
    if not all(isinstance(v, np.ndarray) and v.dtype == np.float64 and v.ndim == 1 for v in (a, k, Lt)) \
            or not len(a) == len(k) == len(Lt):
        a, k, Lt = np.broadcast_arrays(np.atleast_1d(np.asarray(a, dtype=float)),
                                       np.atleast_1d(np.asarray(k, dtype=float)),
                                       np.atleast_1d(np.asarray(Lt, dtype=float)))
        a, k, Lt = a.astype(float), k.astype(float), Lt.astype(float)
    n = len(k)
    job, geom = setup.job, setup.geometry
    L_f, h = setup.L_f, setup.h
    s = _grid_s(L_f)
    direction = setup.direction
    tab = table(direction)
    nk = len(tab.ks)
    # KTable.row's, _local's and KTable.max_curvature's expressions of k, shared
    q = k / K_STEP
    kf = np.minimum(np.maximum(q - 1.0, 0.0), nk - 1.0)
    rows = np.minimum(np.maximum(np.rint(q).astype(int) - 1, 0), nk - 1)
    k_row = tab.ks[rows]
    # theta(0) and 4 K(m) per grid row: elastica's own expressions on the table's k, so a k that is
    # the grid value bit for bit takes them from there (a search node always is)
    theta0, k4 = _row_consts(direction, setup.s0_frac)
    on_grid = bool(np.all(k == k_row))
    # Only sums and products of each sample with per-configuration constants follow, so a row's
    # extremes are the extremes' images (rounding is monotone): the checks on all 101 samples take
    # min / max of the local arrays and the full (N, 101) shape is built for the configurations
    # still OK at the strip-in-fingers check only. The table's w = 0 sample is exactly (0, 0, 0)
    # (asserted in table()), so stage III's flat samples, where w = 0, give its flat Y = h and
    # phi = phi_flat from the same expressions.
    pos = bool(np.all(Lt > 0.0))
    Ltc = Lt[:, None]
    if stage == 2:
        phi0 = a
        w = s[None, :] / Ltc
        lx, ly, lp = _local(tab, kf, w)
        ang = phi0[:, None]
        c, sn = np.cos(ang), np.sin(ang)
        ry = sn * lx + c * ly
        c1, s1 = c[:, 0], sn[:, 0]
        gx = setup.x_tip + Lt * (c1 * lx[:, -1] - s1 * ly[:, -1])
        x0 = setup.x_tip + Lt * (c1 * lx[:, 0] - s1 * ly[:, 0])
        p_off = phi0
        psi = phi0 - theta0[rows] if on_grid else \
            np.asarray(elastica.psi_from_tip(k, setup.s0_frac, 1.0, phi0), dtype=float)
        susp = np.full(n, L_f)
    else:
        l = a
        s2 = s[None, :]
        flat = s2 <= l[:, None]
        w = np.maximum(s2 - l[:, None], 0.0) / Ltc
        lx, ly, lp = _local(tab, kf, w)
        c, sn = np.cos(setup.phi_flat), np.sin(setup.phi_flat)
        ry = sn * lx + c * ly
        x_lift = setup.x_tip + setup.sign * l
        gx = np.where(flat[:, -1], setup.x_tip + setup.sign * s[-1], x_lift + Lt * (c * lx[:, -1] - sn * ly[:, -1]))
        x0 = np.where(flat[:, 0], setup.x_tip + setup.sign * s[0], x_lift + Lt * (c * lx[:, 0] - sn * ly[:, 0]))
        p_off = setup.phi_flat
        psi = np.asarray(setup.phi_flat, dtype=float) - theta0[rows] if on_grid else \
            np.asarray(elastica.psi_from_tip(k, setup.s0_frac, 1.0, setup.phi_flat), dtype=float)
        susp = L_f - l
    gy = h + Lt * ry[:, -1]
    gp = p_off + lp[:, -1]
    # batch_codes' checks in its order; a configuration's code is the first that fails, so the
    # masks are laid down last to first
    d = np.remainder(psi - job.surface.normal_angle + np.pi, 2 * np.pi) - np.pi
    from planning.constraints import friction_margin_at
    bad_fr = (np.abs(d) > math.atan(job.surface.mu) - friction_margin_at(stage, a, L_f, tol) + 1e-12) | (np.cos(d) <= 0)
    off = np.abs(k - k_row) > 1e-9
    cpc = tab.c_pc[rows]
    if off.any():
        cpc = np.where(off, stability.c_pc_conservative(k), cpc)
    bad_st = ~(susp < cpc * Lt)
    si = tab.si_ratio[np.minimum(rows + off.astype(int), len(tab.ks) - 1)]
    bad_si = ~(susp < si * Lt)
    bad_turn = (p_off + lp.max(axis=1)) - (p_off + lp.min(axis=1)) > tol.max_turn + 1e-9
    r_min = tol.bend_radius_factor * job.dlo.thickness
    kap = _max_curvature(tab, kf, susp / Lt) / Lt
    bad_bend = kap * r_min * (1.0 + 1e-4) > 1.0
    y_min = h + Lt * ry.min(axis=1) if pos else (h + Ltc * ry).min(axis=1)
    bad_pen = y_min < h - 0.5 * C.PEN_TOL
    depth = h - (gy - susp * np.sin(gp))
    need = C.anchor_need(L_f, gx - susp * np.cos(gp) - x0, gp, tol)      # C.straight_offset
    bad_anchor = (need > 0.0) & (depth < need + C.SEARCH_MARGIN)
    if on_grid:
        sg = k4[rows] / Lt                                                    # elastica.sigma
        lam = np.asarray(job.dlo.EI, dtype=float) * sg ** 2                   # elastica.force_magnitude
    else:
        lam = elastica.force_magnitude(job.dlo.EI, k, Lt)
    bad_force = ~(lam <= job.dlo.contact_force_limit * (1.0 - 1e-6))
    # the fingers' lowest corner: constraints._outline's 12 corners, y only
    gg = geom.gripper
    thk = job.dlo.thickness
    ty, ny = np.sin(gp), np.cos(gp)          # t = (cos, sin), n = (-sin, cos): y components
    low = (gy[:, None] + _corners(gg, thk, 0) * ty[:, None] + _corners(gg, thk, 1) * ny[:, None]).min(axis=1) - h
    bad_low = low < job.clearance + C.SEARCH_MARGIN
    code = np.zeros(n, dtype=np.int8)
    for cd, bad in ((C.FINGERS, bad_low), (C.FORCE, bad_force), (C.ANCHOR, bad_anchor), (C.PENETRATION, bad_pen),
                    (C.BEND, bad_bend), (C.SELF_INTERSECTION, bad_turn), (C.SELF_INTERSECTION, bad_si),
                    (C.STABILITY, bad_st), (C.FRICTION, bad_fr)):
        np.copyto(code, cd, where=bad)
    lean = (gp - math.pi / 2) * setup.sign
    bad_tilt = (lean > tol.back_tilt + 1e-9) | (np.sin(gp) <= 0.0)
    live = np.flatnonzero(code == C.OK)
    if len(live):
        later = np.zeros(len(live), dtype=np.int8)
        np.copyto(later, C.TILT, where=bad_tilt[live])
        if stage == 2:
            X = setup.x_tip + Ltc[live] * (c[live] * lx[live] - sn[live] * ly[live])
        else:
            X = np.where(flat[live], setup.x_tip + setup.sign * s2,
                         x_lift[live, None] + Ltc[live] * (c * lx[live] - sn * ly[live]))
        Y = h + Ltc[live] * ry[live]
        np.copyto(later, C.FINGERS, where=_strip_in_gripper(X, Y, gx[live], gy[live], gp[live], gg, thk))
        code[live] = later
        live = live[later == C.OK]
    else:
        np.copyto(code, C.TILT, where=bad_tilt & (code == C.OK))
    if len(live):
        g_phi = gp[live]
        t0, t1 = np.cos(g_phi)[:, None], np.sin(g_phi)[:, None]
        bT = _base_T_tray(tuple(geom.base_T_tray))
        ex, origin = _plane_axes(setup.job.plane)
        ey = _EY
        p_tray = origin + (gx[live, None] + gg.tcp_depth * t0) * ex + (gy[live, None] + gg.tcp_depth * t1) * ey
        z_tray = -(t0 * ex + t1 * ey)
        pb = p_tray @ bT[:3, :3].T + bT[:3, 3]
        zb = z_tray @ bT[:3, :3].T
        box = _box(tuple(geom.workspace))
        later = np.zeros(len(live), dtype=np.int8)
        np.copyto(later, C.REACH, where=~C.reach_envelope(pb, zb, tcp_offset, tol.reach_margin,
                                                           2.0 * tol.wrist_margin, q1_ref))
        np.copyto(later, C.WORKSPACE, where=(pb < box[:3]).any(axis=1) | (pb > box[3:]).any(axis=1))
        code[live] = later
    grip = np.empty((n, 3))
    grip[:, 0], grip[:, 1], grip[:, 2] = gx, gy, gp
    return code, low, grip


@lru_cache(maxsize=16)
def _box(workspace: tuple) -> np.ndarray:
    box = np.asarray(workspace, dtype=float)
    box.flags.writeable = False
    return box


_EY = np.array([0.0, 0.0, 1.0])
_EY.flags.writeable = False


def _max_curvature(tab: KTable, kf, ratio) -> np.ndarray:
    """KTable.max_curvature from the fractional rows ``kf`` (the same expressions)."""
    lo = np.floor(kf + 1e-9).astype(int)
    hi = np.minimum(np.ceil(kf - 1e-9).astype(int), len(tab.ks) - 1)
    j = np.minimum(np.maximum(np.ceil(np.asarray(ratio, dtype=float) / tab.dw).astype(int), 0), N_W - 1)
    return np.maximum(tab.kappa_max[lo, j], tab.kappa_max[np.maximum(hi, lo), j])


def _strip_in_gripper(X, Y, gx, gy, gp, gg, thickness: float) -> np.ndarray:
    """constraints._strip_in_gripper on the shape's (X, Y) rows and exit poses (gx, gy, gp), the
    same arithmetic: (N,) True where a sample but the exit point is inside a finger pad or the
    body. A sample can be inside only with its along-exit coordinate in (-r, fl + bl + r) and its
    across one within the widest part: the three regions are tested on those samples alone."""
    t0, t1 = np.cos(gp)[:, None], np.sin(gp)[:, None]
    dx = X[:, :-1] - gx[:, None]
    dy = Y[:, :-1] - gy[:, None]
    a = dx * t0 + dy * t1
    r = 0.5 * thickness
    fl, fw, bl, br = gg.finger_length, gg.finger_width, gg.body_length, gg.body_radius
    near = (a > -r) & (a < fl + bl + r)
    ri, ci = np.nonzero(near)
    if len(ri) == 0:
        return np.zeros(len(X), dtype=bool)
    a = a[ri, ci]
    dxn, dyn = dx[ri, ci], dy[ri, ci]
    b = -dxn * t1[ri, 0] + dyn * t0[ri, 0]
    ab = np.abs(b)
    pad = (a > -r) & (a < fl + r) & (ab > 0.5 * thickness) & (ab < 0.5 * thickness + fw + r)
    gap = (a > 0) & (a < fl + r) & (ab <= 0.5 * thickness)
    body = (a > fl - r) & (a < fl + bl + r) & (ab < br + r)
    out = np.zeros(len(X), dtype=bool)
    out[ri[pad | gap | body]] = True
    return out


@lru_cache(maxsize=16)
def _plane_axes(plane):
    """The placement plane's x axis and origin in the tray frame, (1, 3) each (stages.tcp_poses'
    rows, which are the same for every configuration)."""
    ex = np.stack([np.cos(np.full(1, plane.yaw)), np.sin(np.full(1, plane.yaw)), np.zeros(1)], axis=-1)
    origin = np.array([[plane.x, plane.y, plane.z]])
    ex.flags.writeable = False
    origin.flags.writeable = False
    return ex, origin


@lru_cache(maxsize=8)
def _row_consts(direction: str, s0_frac: float):
    """Per table row: theta(0) of the inflection-tip elastica (k, s0_frac, L~ = 1) and 4 K(k^2)."""
    ks = table(direction).ks
    th = np.asarray(elastica.theta(ks, s0_frac, 1.0, 0.0), dtype=float)
    k4 = 4.0 * elastica.special.ellipk(elastica._m(ks))
    th.flags.writeable = False
    k4.flags.writeable = False
    return th, k4


@lru_cache(maxsize=16)
def _corners(gg, thickness: float, col: int) -> np.ndarray:
    """constraints._outline's corner offsets (along t: col 0, along n: col 1), pads then body."""
    b0, b1 = 0.5 * thickness, 0.5 * thickness + gg.finger_width
    fl, bl, br = gg.finger_length, gg.body_length, gg.body_radius
    ab = np.array([[0, b0], [fl, b0], [fl, b1], [0, b1], [0, -b0], [fl, -b0], [fl, -b1], [0, -b1],
                   [fl, -br], [fl + bl, -br], [fl + bl, br], [fl, br]], dtype=float)
    out = np.ascontiguousarray(ab[:, col])[None, :]
    out.flags.writeable = False
    return out
