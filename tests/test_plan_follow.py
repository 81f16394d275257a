"""The planner's stage II/III path, driven into the independent simulated strip (with gravity
and a stiffness error the planner does not know about), rolls the strip without slipping.

This is the oracle for the planner's physics constraints together: stability, the friction cone
(with its margin), anchoring (the hanging strip must be pressed before the gripper turns, or its
tip swings off the contact) and the contact force bound (a short, strongly bent arc snaps).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.sim.model_error import ModelError
from drivers.sim.strip import SimStrip
from planning.job import load_job
from planning.planner import Planner

ROOT = Path(__file__).resolve().parent.parent


def _roll(job, stiffness: float):
    plan = Planner(job).plan()
    nodes = [n for n in plan.nodes if n.stage >= 2]
    s = SimStrip(job.dlo, job.surface, ModelError(stiffness_scale=stiffness))
    g0 = np.asarray(nodes[0].gripper, dtype=float)
    s.reset(g0 + np.array([0.0, 0.01, 0.0]))     # hanging 1 cm above the touch
    s.update(g0)
    prev = g0
    for n in nodes:
        g = np.asarray(n.gripper, dtype=float)
        for f in np.linspace(0.0, 1.0, 5)[1:]:
            s.update(prev + f * (g - prev))
        prev = g
    return plan, s


@pytest.mark.parametrize("name,stiffness", [("default", 1.6), ("salmon_left", 0.7)])
def test_planned_roll_does_not_slip_in_the_simulated_strip(name, stiffness):
    job = load_job(ROOT / "config" / "jobs" / f"{name}.yaml")
    plan, s = _roll(job, stiffness)
    assert s.slip_total <= 1e-3, [(e.kind, e.t, e.value) for e in s.events]
    assert not s.folded()
    assert not any(e.kind == "snap" for e in s.events)
    assert abs(float(s.tip_position()[0]) - job.target.x) <= 3e-3
    s.release()
    assert abs(s.final_placement_error(job.target.x)) <= 5e-3
    assert s.is_flat()
