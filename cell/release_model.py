"""Feed-forward compensation of the release: where the strip comes to rest once the fingers open.

A stiff strip stores bending energy in the arc the fingers hold at the end of stage III; when
they open it springs back and lays itself down, and the laid part moves with it (2-5 mm for
the bundled mock-up profiles, always the same way for a given job). Nothing can correct that
afterwards -- the camera sees it only when it is over -- so the cell predicts it before it
moves: the planned stage II/III gripper poses drive the rod model of ``drivers.sim.strip``
with the job's nominal strip (the planner's EI, length and friction, with gravity), the fingers
open, and the tip's offset from the target is the predicted release shift. The job is then
re-planned with the target moved against it. On the dry run the true strip is that model with
model error; on the lab cell it is food, for which the rod model is a prediction to be checked
(``recovery.release_compensation: false`` turns it off).
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np


def follow(job, plan, model_error=None, substeps: int = 4, true_job=None, from_transport: bool = False,
           engine: str = "rod", on_release=None):
    """The plan's stage II/III gripper poses driven into a simulated strip, then released:
    (strip after release, slip while held). ``true_job``: the job the strip is made from (the
    planned one otherwise), e.g. when LOAD changed the planned hanging length. The strip starts
    hanging 1 cm above the first stage II node, or with ``from_transport`` as the transport
    leaves it: hanging straight from the transport's last pose (then on along the plan).
    ``engine``: the physics of the strip (drivers.sim.engine); ``on_release(strip)`` is called
    with the held strip just before the fingers open (what lies on the tray then)."""
    from drivers.sim.engine import make_strip
    from drivers.sim.model_error import ModelError
    true_job = job if true_job is None else true_job
    s = make_strip(engine, true_job.dlo, true_job.surface, ModelError() if model_error is None else model_error)
    nodes = [n for n in plan.nodes if n.stage >= 2]
    if not nodes:
        raise ValueError("the plan has no stage II/III node to follow")
    touch = [n for n in plan.nodes if n.stage == 1]
    g0 = np.asarray(nodes[0].gripper, dtype=float)
    if from_transport and touch:
        g0 = np.asarray(touch[-1].gripper, dtype=float)     # the transport's last pose
    s.reset(g0 + np.array([0.0, 0.01, 0.0]))    # hanging 1 cm above the touch
    s.update(g0)
    prev = g0
    for n in nodes:
        g = np.asarray(n.gripper, dtype=float)
        for f in np.linspace(0.0, 1.0, substeps + 1)[1:]:
            s.update(prev + f * (g - prev))
        prev = g
    held = s.slip_total
    if on_release is not None:
        on_release(s)
    s.release()
    return s, held


@dataclasses.dataclass(frozen=True)
class Compensation:
    offset: float       # m, predicted tip x - target x after the release, along the placement plane
    seconds: float
    applied: bool       # the target was moved (|offset| above the threshold)
    reason: str = ""    # why not, when not


def compensated_job(job, plan, threshold: float = 3e-4, max_shift: float = 0.01, follow_tol: float = 0.002,
                    model_error=None):
    """(the job with its target moved against the predicted release shift, Compensation).

    The prediction is trusted only when the model's strip followed the plan (no slip, the tip
    within ``follow_tol`` of the planned one before the release: a strip that bowed the other
    way at the press says nothing about the release) and the shift is below ``max_shift``.
    ``model_error``: the strip the cell measured (its curl: a plan aimed for a curled strip,
    meta.touch_return, pins the tip where that strip lands, dx past the job's target; a straight
    model strip would touch dx off it and be dragged).
    """
    t0 = time.perf_counter()
    s, held = follow(job, plan, model_error=model_error)
    aim = float(((plan.meta or {}).get("touch_return") or {}).get("offset_m", [0.0])[0])
    ref = job.target.x + aim               # the plan's pinned tip
    off, dt = s.tip_offset(ref), time.perf_counter() - t0
    roll_err = abs(float(s.pre_release_tip[0]) - ref)
    why = ""
    if held > 1e-3:
        why = f"the model's strip slipped {held * 1e3:.1f} mm while rolling"
    elif roll_err > follow_tol:
        why = f"the model's strip left the plan (tip {roll_err * 1e3:.1f} mm off before the release)"
    elif abs(off) > max_shift:
        why = f"predicted shift {off * 1e3:+.1f} mm is implausible (> {max_shift * 1e3:.0f} mm)"
    if why:
        return job, Compensation(off, dt, False, why)
    if not abs(off) > threshold:
        return job, Compensation(off, dt, False, "below the threshold")
    moved = dataclasses.replace(job, target=dataclasses.replace(job.target, x=job.target.x - off))
    return moved, Compensation(off, dt, True)
