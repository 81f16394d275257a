"""The strip's natural curl, measured at LOAD, and the tool turn that makes it agree with the plan.

Real food is never straight. Pressed on its end at the touch, a strip takes the bow its natural
curl (rest curvature) favours (DESIGN §5: the touch is a pitchfork; planning/continuation.py
measures it: with the curl agreeing with the planned bow every bundled plan holds, with the
opposing curl every one bows the other way and slides). The curl shows before the touch: the
hanging strip's tip sits off the gripper's vertical (0.1 rad over the length: about 8 mm for the
steak). ``estimate`` inverts that with the rod model (drivers.sim.strip.SimStrip: gravity
straightens a hanging curl a little) by a least-squares fit of the whole observed centreline.

A wrist turn of pi about the approach axis mirrors the strip in the placement plane (the curl
belongs to the material; the fingers' jaw axis is the in-plane normal, so turning the tool by pi
shows the plane the mirrored curl). The cell represents the turned tool by the mirrored job
(``mirror_job``): the same vertical plane with its x axis reversed (yaw + pi), the target at -x,
the rolling direction swapped and the start yaw turned by pi: physically the same placement,
with the TCP turned by pi about its z axis (planning/frames.plane_T_tcp puts the jaw axis on
the plane's in-plane normal, which reverses with the plane's x).

``decide`` keeps the job where the measured curl agrees with the bow the plan will take, mirrors
it where it disagrees, and says "unresolved" where the curl is within ``z`` sigma of straight.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

RESOLVE_Z = 2.5         # a curl this many sigma from zero has a sign
TOUCH_SHIFT_MIN = 0.001  # m: a hanging tip closer than this to the gripper's vertical is aimed as straight
STRAIGHT_BOW = 0.001    # m: the imperfection a strip too straight to measure is checked with (either sign)
TIP_SIGMA = 0.0015      # m: LOAD's tip position error per frame (the fit's floor; the spread adds to it)
CURL_MAX = 3.0          # rad: ModelError's own bound


@dataclass(frozen=True)
class CurlEstimate:
    curl: float           # rad over the strip's length, counter-clockwise in the placement plane
    sigma: float          # rad
    tip_offset: float     # m: the hanging tip across the gripper's tangent (plane x for a vertical gripper)
    frames: int
    rms: float = math.nan   # m: residual of the fit over the centreline

    @property
    def resolved(self) -> bool:
        return math.isfinite(self.curl) and abs(self.curl) > RESOLVE_Z * self.sigma

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"resolved": self.resolved}


@dataclass(frozen=True)
class BowDecision:
    action: str           # keep | mirror | unresolved | unmeasured
    curl_in_plane: float  # rad: the curl the plan will meet (after a mirror: the negated one)
    planned_bow: int      # +1 / -1: the curl sign that agrees with the plan's bow
    reason: str


def expected_bow(direction: str) -> int:
    """The curl sign that agrees with the stage II bow of a plan rolling ``direction``: the stage II
    shapes (tip at an inflection, s0 = L~/4 rightward, 3 L~/4 leftward) bow toward the rolling side
    (planning.continuation.planned_bow reads it from a plan; tests check they agree)."""
    return 1 if direction == "right" else -1


def hanging_shape(dlo, surface, curl: float, gripper, gravity_scale: float = 1.0, n_segments: int = 40):
    """The rod's hanging free part (N+1, 3) for a strip of ``curl`` clamped at ``gripper``."""
    from drivers.sim.model_error import ModelError
    from drivers.sim.strip import SimStrip
    s = SimStrip(dlo, surface, ModelError(gravity_scale=gravity_scale, rest_curvature=float(curl)), n_segments)
    # well above anything: the tray must not touch the hanging strip
    g = np.asarray(gripper, dtype=float)
    s.reset(np.array([g[0], surface.height + 2.0 * s.Lf + 1.0, g[2]]))
    p = s.shape()
    p[:, 1] += g[1] - (surface.height + 2.0 * s.Lf + 1.0)
    return p


def hang_offset(dlo, surface, curl: float, gravity_scale: float = 1.0) -> tuple[float, float]:
    """(dx, dz), m: where a strip of ``curl`` hanging from a vertical gripper has its tip, less where
    the straight strip has it (plane x, up; the rod with gravity): the planner aims the touch with
    it (PlannerSettings.touch_offset). A curl of 0.3 rad puts the steak's tip ~23 mm over and ~2 mm up."""
    g = (0.0, 0.0, math.pi / 2)
    a = hanging_shape(dlo, surface, curl, g, gravity_scale)[0]
    b = hanging_shape(dlo, surface, 0.0, g, gravity_scale)[0]
    return float(a[0] - b[0]), float(a[1] - b[1])


def _across(shape_xy, gripper) -> np.ndarray:
    """Signed distance of each point from the line through the gripper along its tangent, > 0 on
    the tangent's right (plane +x for a vertical gripper; a positive curl swings the tip to < 0)."""
    g = np.asarray(gripper, dtype=float)
    t = np.array([math.cos(g[2]), math.sin(g[2])])
    d = np.asarray(shape_xy, dtype=float)[:, :2] - g[:2]
    return d[:, 0] * t[1] - d[:, 1] * t[0]


def fit_curl(shape_xy, gripper, dlo, surface, gravity_scale: float = 1.0) -> tuple[float, float, float]:
    """(curl, tip offset, rms): the rest curvature whose hanging rod best explains an observed
    free-part shape (tip first, points evenly spaced in arclength) held at ``gripper``."""
    from scipy.optimize import minimize_scalar
    obs = np.asarray(shape_xy, dtype=float)
    u_obs = np.linspace(0.0, 1.0, len(obs))
    a_obs = _across(obs, gripper)

    def model(c):
        p = hanging_shape(dlo, surface, c, gripper, gravity_scale)
        return np.interp(u_obs, np.linspace(0.0, 1.0, len(p)), _across(p, gripper))

    # the curl is nearly linear in the offset: a secant guess, then a bounded polish
    a1 = model(0.1)
    w = a1 - model(0.0)
    c0 = float(np.dot(w, a_obs) / max(float(np.dot(w, w)), 1e-30)) * 0.1
    lo, hi = max(-CURL_MAX, c0 - 0.1 - 0.2 * abs(c0)), min(CURL_MAX, c0 + 0.1 + 0.2 * abs(c0))
    res = minimize_scalar(lambda c: float(np.sum((model(c) - a_obs) ** 2)), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-4})
    c = float(res.x)
    rms = float(np.sqrt(np.mean((model(c) - a_obs) ** 2)))
    return c, float(a_obs[0]), rms


def estimate(shapes, grippers, dlo, surface, gravity_scale: float = 1.0, tip_sigma: float = TIP_SIGMA) -> CurlEstimate:
    """The curl from LOAD's hanging frames: the median of the per-frame fits; sigma from the tip's
    position error (``tip_sigma`` per frame, through the rod's offset per radian) and the spread."""
    fits = []
    for sh, g in zip(shapes, grippers):
        sh = np.asarray(sh, dtype=float)
        if sh.ndim != 2 or len(sh) < 3 or not np.all(np.isfinite(sh[:, :2])) or not np.all(np.isfinite(g)):
            continue
        fits.append(fit_curl(sh, g, dlo, surface, gravity_scale) + (np.asarray(g, dtype=float),))
    if not fits:
        return CurlEstimate(math.nan, math.inf, math.nan, 0)
    curls = np.array([f[0] for f in fits])
    offs = np.array([f[1] for f in fits])
    g0 = fits[0][3]
    # tip offset per radian of curl at this strip (gravity included)
    slope = abs(_across(hanging_shape(dlo, surface, 0.1, g0, gravity_scale)[:1], g0)[0]
                - _across(hanging_shape(dlo, surface, 0.0, g0, gravity_scale)[:1], g0)[0]) / 0.1
    n = len(fits)
    sigma = math.hypot(tip_sigma / max(slope, 1e-9) / math.sqrt(n),
                       float(np.std(curls, ddof=1)) / math.sqrt(n) if n > 1 else 0.0)
    return CurlEstimate(float(np.median(curls)), sigma, float(np.median(offs)), n,
                        float(np.median([f[2] for f in fits])))


def decide(est: CurlEstimate | None, direction: str) -> BowDecision:
    bow = expected_bow(direction)
    if est is None or not math.isfinite(est.curl):
        return BowDecision("unmeasured", math.nan, bow, "no usable hanging frame at LOAD")
    if not est.resolved:
        return BowDecision("unresolved", est.curl, bow,
                           f"curl {est.curl:+.3f} rad is within {RESOLVE_Z:g} sigma ({est.sigma:.3f}) of straight")
    if est.curl * bow > 0:
        return BowDecision("keep", est.curl, bow, f"curl {est.curl:+.3f} rad agrees with the planned bow")
    return BowDecision("mirror", -est.curl, bow,
                       f"curl {est.curl:+.3f} rad opposes the planned bow: the wrist turns by pi")


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def mirror_job(job):
    """The job seen through the tool turned by pi (module doc): the same placement in the tray."""
    yaw = _wrap(job.plane.yaw + math.pi)
    start_yaw = yaw + (job.start.yaw - job.plane.yaw)       # the transport turns as much as before
    target = dataclasses.replace(job.target, x=-job.target.x,
                                 direction="left" if job.target.direction == "right" else "right")
    return dataclasses.replace(job, plane=dataclasses.replace(job.plane, yaw=yaw),
                               start=dataclasses.replace(job.start, yaw=start_yaw), target=target)


def touch_shifted(job, tip_offset_x: float):
    """The job whose straight-strip plan lands a curled strip's tip on the job's target: the
    hanging tip sits ``tip_offset_x`` (plane x) off the gripper's vertical, so the plan aims the
    gripper that much the other way."""
    return dataclasses.replace(job, target=dataclasses.replace(job.target, x=job.target.x - float(tip_offset_x)))


def aimed_factory(factory, offset):
    """A planner factory whose planners aim the touch for the curled strip: ``offset()`` gives
    (dx, dz) (planning.planner.PlannerSettings.touch_offset), read as each planner is made (the
    wrist turn mirrors it); the same planner where it already has that offset or no such setting."""
    def make(job):
        p = factory(job)
        off = tuple(float(v) for v in offset())
        s = getattr(p, "settings", None)
        if s is None or not hasattr(s, "touch_offset") or off == tuple(s.touch_offset):
            return p
        return type(p)(job, p.geometry, p.kin, settings=dataclasses.replace(s, touch_offset=off))
    return make


def turned_factory(factory, geometry):
    """A planner factory whose planners plan for ``geometry`` (the turned tool), with the same
    kinematics and settings as ``factory``'s."""
    def make(job):
        p = factory(job)
        return type(p)(job, geometry, p.kin, settings=p.settings)
    return make
