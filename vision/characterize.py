"""Characterization: observed centreline (plane metres) -> elastica estimate.

Algorithm 1 lines 2-5 relative to the given base frame (the planned tip, or in
stage III the planned lift-off point): the arc beyond the base is rotated by
-phi(0) and drawn as the skeleton image; the ResNet regresses (L_arc/L~, k,
s0/L~); the inverse is multi-valued, so several candidates are formed (the
regression, its phase snapped to the inflection the contact forces, its
mirror, the planned node itself) and a least-squares elastica fit to the
centreline (vision.refine) picks and polishes the best. A centreline that reaches the
fingers but is short lacks its tip end (tip_gap): it is matched from where it starts on the
strip, and the stage is read at the extrapolated tip. The ResNet-only
estimate (the paper's method) is kept beside the refined one.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vision import refine
from vision.regressor import Params, Regressor, decode
from vision.skeleton_image import ImageSpec, skeleton_image

N_FIT = 24        # centreline samples the fit uses
N_SHAPE = 101     # samples of the estimated shape, s = 0 .. L_f
# a polished fit left farther than CONTINUE_FACTOR x the good residual from the points goes on
# for CONTINUE_NFEV more evaluations from where it stopped (kept when that lowers its cost): from
# an aimed touch's first stage II node (a straight column's parameters, the strip bowed, k 0.005
# -> 0.1) 12 evaluations ended with the tip slid 5-6 mm at 2.2 mm residual; 40 reached it
CONTINUE_FACTOR = 2.0
CONTINUE_NFEV = 30


@dataclass(frozen=True)
class Context:
    """What the strip and the job tell the characterization."""

    L_f: float                 # free length, tip to the fingers
    surface_h: float = 0.0     # tray height in the plane
    direction: str = "right"
    thickness: float = 0.01    # strip thickness seen in the plane (m)
    kappa0: float = 0.0        # 1/m: the strip's rest curvature in the plane (vision.refine.Problem)

    @property
    def phi_flat(self) -> float:
        return 0.0 if self.direction == "right" else np.pi

    @property
    def sign(self) -> float:
        return 1.0 if self.direction == "right" else -1.0

    @property
    def p_inflection(self) -> float:
        return 0.25 if self.direction == "right" else 0.75

    @property
    def tip_tol(self) -> float:
        """Strip length that may be missing at the tip of a centreline that is still read as whole:
        the tip's rounding, the mask's blur, the measured length's noise."""
        return 0.5 * self.thickness + 0.003

    @property
    def finger_reach(self) -> float:
        """Distance from the gripper point within which a centreline's end counts as reaching the
        fingers (the points next to them are cut by the fingers; see characterize.solve)."""
        return self.thickness + 0.003

    @property
    def contact_tol(self) -> float:
        """Centreline height above the tray that still counts as lying on it (the plan puts the
        centreline, the elastica, on the surface)."""
        return 0.0025


@dataclass
class Result:
    stage: int
    x: np.ndarray              # refined 7-vector (k, p, q, bx, by, bphi, l)
    shape: np.ndarray          # (101, 3) refined estimate, s = 0 .. L_f
    rms: float                 # m, fit residual
    resnet_x: np.ndarray | None   # the regression alone (planned base), same layout
    resnet_shape: np.ndarray | None
    start: str                 # candidate the winning fit started from
    candidates: dict = field(default_factory=dict)
    seen: tuple = (0.0, 0.0)   # arclength span [s_a, s_b] of the strip the centreline covers

    def params(self, L_f: float, x: np.ndarray | None = None) -> dict:
        """k, s0, Ltilde, l, base (tip pose), lift_off (elastica base) of a 7-vector."""
        x = self.x if x is None else x
        l = float(x[refine.IL])
        Lt = (L_f - l) / max(float(x[refine.IQ]), 1e-9)
        s0 = (float(x[refine.IP]) % 1.0) * Lt
        shp = refine.model_points(x[None], np.array([0.0]), L_f)[0, 0]
        return {"k": float(x[refine.IK]), "s0": s0, "Ltilde": Lt, "l": l, "base": shp.tolist(),
                "lift_off": x[[refine.IBX, refine.IBY, refine.IBF]].tolist()}


def resample_arclength(xy: np.ndarray, n: int) -> tuple[np.ndarray, float]:
    """Polyline (N, 2) -> n points uniform in arclength, and its length."""
    xy = np.asarray(xy, float)
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1), float(s[-1])


def elastica_base(node, ctx: Context) -> np.ndarray:
    """The planned base frame of the elastica part: the tip, or in stage III the lift-off point."""
    tip = np.asarray(node.base, float)[:3]
    if int(node.stage) == 3:
        l = float(node.l)
        shp = np.asarray(node.shape, float)
        # plan nodes give the tip as base; tolerate a planner that already gives the lift-off
        if shp.ndim == 2 and np.hypot(*(tip[:2] - shp[0, :2])) > 1e-6:
            return tip.copy()
        return np.array([tip[0] + ctx.sign * l, tip[1], ctx.phi_flat])
    return tip.copy()


def flat_length(obs: np.ndarray, ctx: Context, gap: float = 0.0) -> float:
    """Arclength from the tip over which the centreline lies on the tray; ``gap``: strip length
    missing before the centreline's first point (it lies on the tray too when that point does)."""
    pts, L = resample_arclength(obs, 200)
    on = np.abs(pts[:, 1] - ctx.surface_h) <= ctx.contact_tol
    if not on[0]:
        return 0.0
    n_on = int(np.argmin(on)) if not on.all() else len(on)
    return L * max(0, n_on - 1) / (len(pts) - 1) + gap


def tip_gap(obs: np.ndarray, L_f: float, gripper, reach: float) -> float:
    """Strip length (m) missing at the tip end of a centreline (tip first) that reaches the fingers.

    When the centreline's last point is within ``reach`` of the gripper, what it lacks of L_f
    beyond that short straight stretch is missing at the tip: a mask cut short there must not
    be read as a tip further up the strip (a lifted tip, a shorter flat part). A centreline
    ending farther from the fingers may lack either end (the hidden stretch there is no
    chord); then 0, as without a gripper."""
    if gripper is None:
        return 0.0
    g = np.asarray(gripper, float)[:2]
    obs = np.asarray(obs, float)
    if not np.all(np.isfinite(g)) or len(obs) < 2:
        return 0.0
    d_g = float(np.hypot(*(obs[-1] - g)))
    if d_g > reach:
        return 0.0
    L_obs = float(np.hypot(*np.diff(obs, axis=0).T).sum())
    return float(max(0.0, L_f - L_obs - d_g))


def _tip_point(obs: np.ndarray, gap: float) -> np.ndarray:
    """The centreline's first point moved back by ``gap`` along its tangent (the unseen tip)."""
    if gap <= 0:
        return obs[0]
    pts, L = resample_arclength(obs, 200)
    j = max(1, min(199, round(0.01 / max(L, 1e-9) * 199)))   # tangent over the first ~1 cm
    d = pts[j] - pts[0]
    return pts[0] - gap * d / max(np.hypot(*d), 1e-12)


def observed_stage(obs: np.ndarray, planned_stage: int, ctx: Context, gap: float = 0.0) -> tuple[int, float]:
    """(stage, flat length) the observation shows: tip off the tray -> I, a flat tail -> III."""
    tip_h = float(_tip_point(obs, gap)[1]) - ctx.surface_h
    if tip_h > ctx.contact_tol + 0.002:
        return 1, 0.0
    lf = flat_length(obs, ctx, gap)
    if planned_stage == 3 or lf > 0.1 * ctx.L_f:
        return 3, lf
    return 2, 0.0


def _vec(k, p, q, base, l) -> np.ndarray:
    x = np.zeros(refine.NP)
    x[refine.IK], x[refine.IP], x[refine.IQ] = k, p, q
    x[[refine.IBX, refine.IBY, refine.IBF]] = base
    x[refine.IL] = l
    return x


def node_vector(node, ctx: Context) -> np.ndarray:
    """The planned node as a refine 7-vector."""
    base = elastica_base(node, ctx)
    l = float(node.l) if int(node.stage) == 3 else 0.0
    Lt = max(float(node.Ltilde), 1e-6)
    return _vec(float(node.k), (float(node.s0) / Lt) % 1.0, (ctx.L_f - l) / Lt, base, l)


def characterize(obs_xy: np.ndarray, node, ctx: Context, regressor: Regressor | None = None,
                 spec: ImageSpec | None = None, n_polish: int = 3, max_nfev: int = 12,
                 gripper_known: bool = True, continue_nfev: int = CONTINUE_NFEV) -> Result:
    """Estimate the elastica of the observed centreline ``obs_xy`` (tip first, plane metres).

    ``gripper_known``: the node's gripper pose is where the robot holds the strip (it tracks the
    plan), an anchor for the end the fingers hide."""
    obs = np.asarray(obs_xy, float)
    grip = np.asarray(node.gripper, float)[:2] if gripper_known else None
    # a short centreline that still reaches the fingers lacks its tip end: the correspondence
    # starts that much up the strip. A gap within the tip tolerance is the length's own noise
    # (the gap's estimate is itself a few mm off: the hidden end near the fingers is no chord)
    gap = tip_gap(obs, ctx.L_f, grip, ctx.finger_reach)
    gap = gap if gap > ctx.tip_tol else 0.0
    stage, l_obs = observed_stage(obs, int(node.stage), ctx, gap)
    # correspondence by arclength from the tip (seen whole); the gripper end may be hidden by the
    # fingers, so the observed length is not stretched onto L_f
    # (a whole centreline is matched by normalised arclength: noise and a slightly long or short
    # measurement then cost nothing; one shorter than 97 % is taken as cut at the gripper end)
    pts, L_obs = resample_arclength(obs, N_FIT)
    if gap > 0:
        s_fit = np.linspace(gap, min(ctx.L_f, gap + L_obs), N_FIT)
    else:
        s_fit = np.linspace(0.0, ctx.L_f if L_obs >= 0.97 * ctx.L_f else L_obs, N_FIT)
    planned = node_vector(node, ctx)
    base_plan = planned[[refine.IBX, refine.IBY, refine.IBF]]
    l_plan = float(planned[refine.IL])
    cands: dict[str, np.ndarray] = {}
    resnet_x = None
    if stage == 3:
        l0 = l_obs if int(node.stage) != 3 else l_plan
    else:
        l0 = 0.0
    if regressor is not None:
        # Algorithm 1: the arc beyond the planned base, rotated by phi(0), as a skeleton image
        sp = spec or ImageSpec(regressor.img_size, regressor.line_px)
        # the arc beyond the base; the centreline starts ``gap`` up the strip and spans L_obs
        frac = np.clip((l0 - gap) / max(L_obs if gap > 0 else ctx.L_f, 1e-9), 0.0, 1.0)
        arc_pts, _ = resample_arclength(obs, 200)
        arc = arc_pts[round(frac * 199):]
        base_img = base_plan if int(node.stage) == stage else _observed_base(obs, stage, l0, ctx, gap)
        img = skeleton_image(arc, base_img, ctx.L_f - l0, sp)
        y = regressor.predict(img[None])[0]
        if np.all(np.isfinite(y)):
            pr: Params = decode(y[None])[0]
            resnet_x = _vec(pr.k, pr.p, pr.q, base_img, l0)
            cands["resnet"] = resnet_x
            cands["resnet_inflection"] = _vec(pr.k, ctx.p_inflection, pr.q, base_img, l0)
            cands["resnet_mirror"] = _vec(pr.k, (pr.p + 0.5) % 1.0, pr.q, base_img, l0)
    cands["plan"] = planned.copy()
    turned = _turned_to_gripper(planned, grip, ctx.L_f) if stage == 2 == int(node.stage) else None
    if turned is not None:
        cands["plan_to_gripper"] = turned
    if stage != int(node.stage):
        ob = _observed_base(obs, stage, l0, ctx, gap)
        cands["plan_observed_base"] = _vec(planned[refine.IK], ctx.p_inflection, planned[refine.IQ], ob, l0)
        if stage == 1:
            cands["straight"] = _vec(0.01, ctx.p_inflection, 0.5, ob, 0.0)
    prior = base_plan.copy() if stage == int(node.stage) else _observed_base(obs, stage, l0, ctx, gap)
    # contact: a stage II tip and a stage III lift-off point lie on the tray; the lift-off
    # tangent is the tray's. Stage I's tip is free.
    sig_y = None if stage == 1 else 0.001
    sig_phi = 0.03 if stage == 3 else 0.5
    if stage != 1:
        prior[1] = ctx.surface_h
    if stage == 3:
        prior[2] = ctx.phi_flat
    good = max(0.0006, 0.06 * ctx.thickness)

    def solve(s_obs: np.ndarray, tag: str):
        p_, s_ = pts, s_obs
        if grip is not None:
            # next to the fingers the mask is cut by them: those points say little; the anchor says more
            keep = np.hypot(*(pts - grip).T) > ctx.thickness + 0.003
            if keep.sum() >= N_FIT // 2:
                p_, s_ = pts[keep], s_obs[keep]
        pb = refine.Problem(obs=p_, s=s_, L_f=ctx.L_f, base_prior=prior, sigma_y=sig_y, sigma_phi=sig_phi,
                            free_l=(stage == 3), l_prior=l0, sigma_l=0.5 * ctx.L_f, gripper=grip,
                            kappa0=float(ctx.kappa0))
        # a fit within a fraction of the strip's thickness needs no second opinion
        f = refine.best_fit(pb, cands, n_polish=n_polish, max_nfev=max_nfev, good_rms=good)
        if f.rms > CONTINUE_FACTOR * good and continue_nfev > 0:
            # a fit that ended far from the points may still be on its way from a distant start
            g = refine.fit(pb, f.x, f.start, continue_nfev)
            f = g if g.cost < f.cost else f
        return f, (float(s_obs[0]), float(s_obs[-1])), tag

    fits = [solve(s_fit, "tip")]
    if grip is not None and gap == 0 and stage != 3 and L_obs < 0.97 * ctx.L_f and fits[0][0].rms > good:
        # a short centreline may miss the tip (a segmenter that drops the last centimetres)
        # instead of the end at the fingers: the anchored gripper end lets the fit tell which
        fits.append(solve(np.linspace(ctx.L_f - L_obs, ctx.L_f, N_FIT), "gripper"))
    best, seen, _ = min(fits, key=lambda f: f[0].cost)
    s_out = np.linspace(0.0, ctx.L_f, N_SHAPE)
    shape = refine.model_points(best.x[None], s_out, ctx.L_f)[0]
    rshape = refine.model_points(resnet_x[None], s_out, ctx.L_f)[0] if resnet_x is not None else None
    return Result(stage=stage, x=best.x, shape=shape, rms=best.rms, resnet_x=resnet_x,
                  resnet_shape=rshape, start=best.start, candidates=cands, seen=seen)


GRIPPER_MISS = 0.001   # m: a planned node's elastica whose end misses its own gripper by more


def _turned_to_gripper(x: np.ndarray, grip, L_f: float) -> np.ndarray | None:
    """The planned 7-vector turned about its tip so that its end meets the node's gripper, where
    it misses it by more than GRIPPER_MISS (else None). An aimed touch's first stage II nodes
    (planning.planner.Planner._touch_return) have the gripper moved off the pose their (k, s0, L~,
    base) describe, by up to the curled tip's offset (8-23 mm): from the plan's vector alone the
    fit starts that far from its gripper anchor and within its evaluations ended with the tip slid
    by 5-6 mm, which the slip watch read as the tip's position at the touch."""
    if grip is None:
        return None
    g = np.asarray(grip, float)[:2]
    pts = refine.model_points(x[None], np.array([0.0, L_f]), L_f)[0, :, :2]
    if not np.all(np.isfinite(g)) or np.hypot(*(pts[1] - g)) <= GRIPPER_MISS:
        return None
    a = np.arctan2(*(g - pts[0])[::-1]) - np.arctan2(*(pts[1] - pts[0])[::-1])
    out = x.copy()
    out[refine.IBF] += (a + np.pi) % (2 * np.pi) - np.pi
    return out


def _cut(xy: np.ndarray, length: float) -> np.ndarray:
    """The polyline's first ``length`` metres."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    i = int(np.searchsorted(s, length))
    if i >= len(xy):
        return xy
    t = (length - s[i - 1]) / max(seg[i - 1], 1e-12)
    return np.vstack([xy[:i], xy[i - 1] + t * (xy[i] - xy[i - 1])])


def _observed_base(obs: np.ndarray, stage: int, l: float, ctx: Context, gap: float = 0.0) -> np.ndarray:
    """A base frame read off the centreline: the tip (or the lift-off point) and its tangent.
    ``gap``: strip length missing before the centreline's first point."""
    pts, L = resample_arclength(obs, 200)
    if stage == 3:
        i = int(np.clip(round((l - gap) / max(L, 1e-9) * 199), 0, 199))
        return np.array([pts[i, 0], ctx.surface_h, ctx.phi_flat])
    d = pts[8] - pts[0]
    tip = _tip_point(obs, gap)
    return np.array([tip[0], tip[1], np.arctan2(d[1], d[0])])
