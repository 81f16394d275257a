"""Perception on the model the plan used (issue 17 item 3): for a strip the planner planned on the
heavy elastica (planning/heavy_plan.py), the observed centreline is refitted on that model, starting
from the planned node, instead of on the gravity-free elastica (whose shapes a meat-soft strip does
not take: the gravity-free fit leaves millimetres of residual and reads the wrong parameters).

The heavy family the fit searches: the strip clamped at the gripper's known angle, tip on the tray at
x_tip + dx with tangent a (stage II) or laid flat over [0, l] with its lift-off on the tray (stage
III), and a horizontal tray force R_x (zero on the plan; a strip that is stiffer, heavier or dragged
needs one). Three parameters (a or l, dx, R_x), each residual one collocation solve
(``heavy_plan.solve_arc``) warm-started by the last. The estimate reports the fitted node's
gravity-free limit (k, s0, L~) like a planned heavy node does, so the plan's and the estimate's
elastica parameters compare node coordinate with node coordinate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planning import heavy as hv
from planning import heavy_plan as hp
from vision import characterize as ch

N_FIT = 30
SAME_S_WEIGHT = 0.3


def applies(job) -> bool:
    """The plan for this job is a heavy one (the planner's own test). A job that does not give the
    strip's material (eval-vision's jobs read from dataset labels: length, thickness, colour) was
    not planned heavy."""
    if not all(hasattr(job.dlo, a) for a in ("density", "width", "EI")):
        return False
    return hv.gravity_free_refusal(job.dlo) is not None


@dataclass(frozen=True)
class _Frame:
    """What ``heavy_plan.node_shape`` needs of a stage setup."""

    L_f: float
    sign: float
    x_tip: float
    h: float


@dataclass
class HeavyResult(ch.Result):
    """A ``characterize.Result`` whose refined estimate is the heavy fit (``x`` stays the
    gravity-free 7-vector the fit was checked against; ``params`` of it gives the heavy fit's)."""

    heavy: dict | None = None

    def params(self, L_f: float, x: np.ndarray | None = None) -> dict:
        if x is not None and x is not self.x or self.heavy is None:
            return super().params(L_f, x)
        h = self.heavy
        return {"k": h["k"], "s0": h["Ltilde"] / 4 if h["sign"] > 0 else 3 * h["Ltilde"] / 4, "Ltilde": h["Ltilde"],
                "l": h["l"], "base": list(h["base"]), "lift_off": list(h["lift_off"])}


def refine(obs_xy: np.ndarray, node, ctx: ch.Context, job, res: ch.Result, gripper_known: bool = True,
           max_iter: int = 12) -> ch.Result:
    """The heavy fit of the centreline ``obs_xy`` (tip first, plane metres) from the planned ``node``;
    ``res`` is the gravity-free characterisation (its observed stage is kept). A stage I strip, or a
    fit that does not converge, returns ``res`` unchanged."""
    stage = int(res.stage)
    if stage == 1 or int(node.stage) == 1:
        return res
    d = job.dlo
    EI, w, L_f = float(d.EI), hv.weight_per_length(d), float(d.free_length)
    sign = ctx.sign
    tip_plan = float(np.asarray(node.shape)[0, 0])
    phi_g = float(node.gripper[2]) if sign > 0 else math.pi - float(node.gripper[2])
    if stage == int(node.stage):
        a0 = (float(node.base[2]) if sign > 0 else math.pi - float(node.base[2])) if stage == 2 else float(node.l)
    else:
        p = res.params(L_f)
        a0 = float(p["l"]) if stage == 3 else (float(p["base"][2]) if sign > 0 else math.pi - float(p["base"][2]))
    hi = math.pi / 2 if stage == 2 else L_f - 0.01
    obs = np.asarray(obs_xy, float)
    grip = np.asarray(node.gripper, float)[:2] if gripper_known else None
    pts, L_obs = ch.resample_arclength(obs, N_FIT)
    # a centreline that misses its tip starts ``gap`` up the strip (characterize.tip_gap, from the
    # held end's known position)
    # (only the tip end's arclength matters to this fit's residuals: every other point counts by its
    # distance to the curve, so the gap is taken as measured, with no tolerance below which it is 0)
    gap = ch.tip_gap(obs, L_f, grip, ctx.finger_reach)
    s_obs = np.linspace(gap, min(L_f, gap + L_obs), N_FIT)
    if grip is not None:
        keep = np.hypot(*(pts - grip).T) > ctx.thickness + 0.003     # the fingers cut the mask there
        if keep.sum() >= N_FIT // 2:
            pts, s_obs = pts[keep], s_obs[keep]
    scale_R = w * L_f
    cache = {}

    def model(z):
        a = float(np.clip(z[0], 0.0, hi))
        key = (round(a, 12), round(float(z[2]), 12))
        if key not in cache:
            guess = cache.get("last")
            try:
                arc = hp.solve_arc(stage, a, EI=EI, w=w, L_f=L_f, phi_g=phi_g, Rx=float(z[2]) * scale_R, guess=guess)
            except hp.HeavyError:
                return None
            cache[key] = cache["last"] = arc
        arc = cache[key]
        fr = _Frame(L_f, sign, tip_plan + float(z[1]), ctx.surface_h)
        return arc, hp.node_shape(arc, fr)

    s_shape = np.linspace(0.0, L_f, 101)

    def resid(z):
        m = model(z)
        if m is None:
            return None
        sh = m[1]
        # each observed point's distance to the model curve (no arclength correspondence: a centreline
        # a few mm short at its tip or under the fingers would slide a same-s fit along the strip),
        # and the observed tip end against the model at its arclength (the tip's position along the tray)
        r = [_curve_distance(pts[1:], sh[:, :2]),
             np.array([np.interp(s_obs[0], s_shape, sh[:, 0]) - pts[0, 0],
                       np.interp(s_obs[0], s_shape, sh[:, 1]) - pts[0, 1]])]
        # and a weak same-s term (a third of the weight): the centreline's length does say where
        # along the strip each point is, to a few mm
        r.append(SAME_S_WEIGHT * np.concatenate([np.interp(s_obs[1:], s_shape, sh[:, 0]) - pts[1:, 0],
                                                 np.interp(s_obs[1:], s_shape, sh[:, 1]) - pts[1:, 1]]))
        if grip is not None:
            # the held end (the robot's TCP, known to a few mm: the gravity-free fit's 1.5 mm)
            r.append(np.array([sh[-1, 0] - grip[0], sh[-1, 1] - grip[1]]) / 1.5)
        r.append([float(z[1]) / 20.0])      # the tip where it was planned, a weak 20 mm prior (as there)
        return np.concatenate(r)

    z = np.array([a0, 0.0, 0.0])
    r = resid(z)
    if r is None:
        return res
    cost = float(r @ r)
    lam = 1e-3
    steps = np.array([1e-4 if stage == 2 else 1e-5, 1e-5, 1e-4])
    for _ in range(max_iter):
        J = np.empty((len(r), 3))
        for j in range(3):
            zj = z.copy()
            zj[j] += steps[j]
            rj = resid(zj)
            if rj is None:
                return res
            J[:, j] = (rj - r) / steps[j]
        A, g = J.T @ J, J.T @ r
        done = False
        for _ in range(8):
            dz = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            zn = z + dz
            zn[0] = float(np.clip(zn[0], 0.0, hi))
            rn = resid(zn)
            if rn is not None and float(rn @ rn) < cost:
                done = float(np.max(np.abs(dz / steps))) < 1.0
                z, r, cost, lam = zn, rn, float(rn @ rn), lam / 3
                break
            lam *= 10
        else:
            break
        if done:
            break
    arc, shape = model(z)
    n_pts = len(pts)
    rms = float(np.sqrt(np.mean(r[:n_pts + 1] ** 2)))
    if not rms < res.rms:
        return res                   # the gravity-free fit explains the strip better: keep it
    a = float(np.clip(z[0], 0.0, hi))
    k, Lt = hp.weightless_limit(stage, a, L_f)
    tip_x = tip_plan + float(z[1])
    flat = ctx.phi_flat
    if stage == 2:
        base = (tip_x, ctx.surface_h, a if sign > 0 else math.pi - a)
        lift = base
        l = 0.0
    else:
        base = (tip_x, ctx.surface_h, flat)
        lift = (tip_x + sign * a, ctx.surface_h, flat)
        l = a
    heavy = {"k": max(k, 1e-3), "Ltilde": Lt, "l": l, "base": base, "lift_off": lift, "sign": sign,
             "a": a, "dx": float(z[1]), "Rx": float(z[2]) * scale_R, "Ry": float(arc.R[1]), "rms": rms}
    return HeavyResult(stage=stage, x=res.x, shape=shape, rms=rms, resnet_x=res.resnet_x,
                       resnet_shape=res.resnet_shape, start="heavy from " + res.start, candidates=res.candidates,
                       seen=(float(s_obs[0]), float(s_obs[-1])), heavy=heavy)


def _curve_distance(p: np.ndarray, curve: np.ndarray) -> np.ndarray:
    """(N,) distance of each point to the polyline ``curve`` (M, 2)."""
    a, b = curve[:-1], curve[1:]
    ab = b - a
    t = np.einsum("nmk,mk->nm", p[:, None, :] - a[None], ab) / np.maximum(np.einsum("mk,mk->m", ab, ab), 1e-18)
    q = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.min(np.hypot(*(p[:, None, :] - q).transpose(2, 0, 1)), axis=1)
