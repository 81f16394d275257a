"""Friction identified from a slip seen in the shape (issue 13 item 4).

In stages II and III the planned tip is pinned on the tray (x_tip): while the gripper holds the
strip, an observed tip that moves along the tray is a slip. The contact force then lay outside the
true friction cone: with the planned force angle d = |psi - alpha(n)| off the surface normal at
the frames where the tip moved, mu_true < tan(d). Every moving frame bounds mu from above; the
smallest bound holds for all of them. The re-plan uses ``safety`` times it (the planner's own
cone margin comes on top), so the next attempt keeps its force inside the cone that slipped.

Pure functions of the samples: the cell feeds one ``TipSample`` per usable stage II/III estimate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MIN_SLIP = 0.003     # m: tip motion along the tray below this is perception's own scatter
STEP_MOVING = 3e-4   # m between frames: the tip is still moving
CONFIRM = 2          # frames past MIN_SLIP in a row before it counts as a slip
SAFETY = 0.8         # identified mu = SAFETY * the smallest upper bound
PUSH_ANGLE = math.radians(0.5)   # a force this close to the normal has no direction to slide in


@dataclass(frozen=True)
class TipSample:
    t: float
    stage: int
    tip_x: float            # m, observed tip along the plane's x
    planned_tip_x: float    # m, where the plan pins it
    psi: float              # rad, planned contact force direction
    normal_angle: float = math.pi / 2
    error: float = math.nan  # the closed loop's accuracy error of that frame (nan: not decided)


@dataclass(frozen=True)
class Slip:
    distance: float              # m, signed along the plane's x (observed motion of the tip)
    onset_t: float
    angles: tuple                # rad, |psi - alpha| at the frames where the tip moved
    signed_angle_onset: float    # rad, psi - alpha at the onset frame
    samples: int = 0
    error_before: float = math.nan   # accuracy error of the last decided frame before the onset


@dataclass(frozen=True)
class FrictionId:
    mu_job: float
    mu_upper: float              # mu_true < this (tan of the smallest slipping angle)
    mu: float                    # what the re-plan uses: min(mu_job, SAFETY * mu_upper)
    angle: float                 # rad, the slipping force angle that bounds it
    slip: float                  # m
    reason: str = ""
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"mu_job": self.mu_job, "mu_upper": self.mu_upper, "mu": self.mu,
                "angle_deg": math.degrees(self.angle), "slip_m": self.slip, "reason": self.reason}


def _angle(s: TipSample) -> float:
    return math.remainder(s.psi - s.normal_angle, 2 * math.pi)


def find_slip(samples, min_slip: float = MIN_SLIP, confirm: int = CONFIRM,
              step_moving: float = STEP_MOVING) -> Slip | None:
    """The tip's motion along the tray relative to its first observations on the tray (their
    median: perception's bias at the touch is not a slip). None when it stays within ``min_slip``
    or exceeds it for fewer than ``confirm`` frames in a row."""
    ss = [s for s in samples if s.stage in (2, 3) and math.isfinite(s.tip_x) and math.isfinite(s.planned_tip_x)]
    if len(ss) < confirm + 1:
        return None
    off = np.array([s.tip_x - s.planned_tip_x for s in ss])
    ref = float(np.median(off[: min(3, len(off))]))
    dev = off - ref
    over = np.abs(dev) > min_slip
    onset = None
    for i in range(len(ss) - confirm + 1):
        if over[i:i + confirm].all() and np.all(np.sign(dev[i:i + confirm]) == np.sign(dev[i])):
            onset = i
            break
    if onset is None:
        return None
    # the frames where the tip moved: the onset and every later frame it moved on from the last
    moving = [onset] + [i for i in range(onset + 1, len(ss))
                        if abs(dev[i] - dev[i - 1]) >= step_moving and np.sign(dev[i] - dev[i - 1]) == np.sign(dev[onset])]
    # the motion began between the last frame within min_slip and the onset: that frame's force
    # angle was outside the cone too unless the slip began after it (kept if it moved already)
    if onset > 0 and abs(dev[onset - 1]) >= step_moving and np.sign(dev[onset - 1]) == np.sign(dev[onset]):
        moving.insert(0, onset - 1)
    angles = tuple(abs(_angle(ss[i])) for i in moving)
    before = [s.error for s in ss[:moving[0]] if math.isfinite(s.error)]
    return Slip(distance=float(dev[-1]), onset_t=float(ss[onset].t), angles=angles,
                signed_angle_onset=_angle(ss[onset]), samples=len(ss),
                error_before=before[-1] if before else math.nan)


def identify(slip: Slip, mu_job: float, safety: float = SAFETY, mu_floor: float = 0.02,
             eps: float = math.inf) -> FrictionId:
    """The friction a slip shows: mu_true < tan(the smallest force angle at which the tip moved);
    the re-plan's mu is ``safety`` times that (never above the job's, never below ``mu_floor``:
    a slip at a nearly normal force is not friction, see ``reason``). The planned force is the
    true one only while the strip follows the plan: a slip that began after the shape had left
    it (the last decided frame before the motion over ``eps``: another bow, a push) shows nothing."""
    if not slip.angles:
        raise ValueError("identify: the slip has no moving frame")
    a = float(min(slip.angles))
    if math.isfinite(slip.error_before) and slip.error_before > eps:
        return FrictionId(mu_job=float(mu_job), mu_upper=math.inf, mu=float(mu_job), angle=a, slip=slip.distance,
                          reason=f"the shape had left the plan (accuracy error {slip.error_before:.1f} > eps "
                                 f"{eps:.1f}) before the tip moved: the planned force is not the strip's")
    upper = math.tan(a)
    mu = min(float(mu_job), safety * upper)
    reason = ""
    d = slip.signed_angle_onset
    if abs(d) > PUSH_ANGLE and math.copysign(1.0, d) != math.copysign(1.0, slip.distance):
        # friction gives way in the direction of the force's tangential part (psi - alpha > 0: +x)
        return FrictionId(mu_job=float(mu_job), mu_upper=math.inf, mu=float(mu_job), angle=a, slip=slip.distance,
                          reason=f"the tip moved {slip.distance * 1e3:+.1f} mm against the tangential part of the "
                                 f"contact force ({math.degrees(d):+.1f} deg): a push, not a slip")
    if mu < mu_floor:
        reason = (f"the tip moved {slip.distance * 1e3:+.1f} mm at a force {math.degrees(a):.1f} deg off the normal: "
                  f"no friction explains that (a push, not a slip)")
        mu = max(mu, mu_floor)
    elif safety * upper >= mu_job:
        reason = (f"the tip moved at {math.degrees(a):.1f} deg off the normal, inside the job's cone "
                  f"(mu {mu_job:g}): the slip bounds nothing below the job's friction")
    return FrictionId(mu_job=float(mu_job), mu_upper=upper, mu=float(mu), angle=a, slip=slip.distance, reason=reason)
