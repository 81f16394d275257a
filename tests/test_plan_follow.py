"""The planner's stage II/III path, driven into the independent simulated strip (with gravity
and a stiffness error the planner does not know about), rolls the strip without slipping.

This is the oracle for the planner's physics constraints together: stability, the friction cone
(with its margin), anchoring (the hanging strip must be pressed before the gripper turns, or its
tip swings off the contact) and the contact force bound (a short, strongly bent arc snaps).
"""
from __future__ import annotations

from pathlib import Path

import pytest

from cell.config import RecoveryConfig
from cell.runtime import planned_job_for_length
from drivers.sim.model_error import ModelError
from drivers.sim.strip import SimStrip
from planning.job import load_job
from planning.planner import Planner

ROOT = Path(__file__).resolve().parent.parent


def _roll(job, stiffness: float, length_error: float = 0.0):
    """Plan as the cell's LOAD does (the measured hanging length, off by ``length_error``, less the
    press margin), roll the true strip (the job's, with the stiffness error) along it, release."""
    from cell.release_model import follow
    me = ModelError(stiffness_scale=stiffness)
    true_Lf = SimStrip(job.dlo, job.surface, me).Lf
    planned = planned_job_for_length(job, true_Lf + length_error, RecoveryConfig())[0]
    plan = Planner(planned).plan()
    s, held = follow(planned, plan, me, true_job=job)
    return plan, s, held


@pytest.mark.parametrize("name,stiffness,length_error", [("default", 1.6, 0.0), ("salmon_left", 0.7, 0.0006),
                                                         ("bass_fillet", 1.0, -0.0006)])
def test_planned_roll_does_not_slip_in_the_simulated_strip(name, stiffness, length_error):
    job = load_job(ROOT / "config" / "jobs" / f"{name}.yaml")
    plan, s, held = _roll(job, stiffness, length_error)
    assert held <= 1e-3, [(e.kind, e.t, e.value) for e in s.events]
    assert not s.folded()
    # pressing the straight strip by the LOAD margin buckles it (a snap to the bowed column, before
    # the tip is down); after the touchdown nothing may jump
    kinds = [e.kind for e in s.events]
    assert "touchdown" in kinds and "snap" not in kinds[kinds.index("touchdown"):], s.events
    assert abs(float(s.pre_release_tip[0]) - job.target.x) <= 3e-3
    assert abs(s.final_placement_error(job.target.x)) <= 5e-3
    assert s.is_flat()


def test_load_plans_the_measured_length_less_the_press_margin():
    job = load_job(ROOT / "config" / "jobs" / "default.yaml")
    rc = RecoveryConfig()
    j, cause = planned_job_for_length(job, 0.17, rc)
    assert j.dlo.free_length == pytest.approx(0.17 * (1 - rc.press_margin))
    assert "corrected" in cause                      # 0.17 vs 0.18: more than 2 % off
    j, cause = planned_job_for_length(job, None, rc)
    assert j.dlo.free_length == pytest.approx(job.dlo.free_length * (1 - rc.press_margin))
    assert "not measured" in cause and j.dlo.grasp_length == job.dlo.grasp_length


def test_release_compensation_moves_the_target_against_the_predicted_shift():
    from cell.release_model import compensated_job
    job = load_job(ROOT / "config" / "jobs" / "default.yaml")
    plan = Planner(job).plan()
    moved, comp = compensated_job(job, plan)
    # the low-arc stage III leaves the fingers at the clearance, so the predicted shift is small
    # (about 0.6 mm for this job) but not nil: the move must still be applied, never beyond 1 cm
    assert comp.applied and 1e-4 < abs(comp.offset) < 1e-2, comp
    assert moved.target.x == pytest.approx(job.target.x - comp.offset)
    # a prediction outside the plausible range is not trusted
    same, comp2 = compensated_job(job, plan, max_shift=1e-4)
    assert same is job and not comp2.applied and "implausible" in comp2.reason


def test_transport_ends_above_the_first_stage2_node_and_the_press_bows_the_planned_way():
    """With ``touch_lift`` the last transport node is the first stage II node raised by it (same
    x and tilt), and the strip hanging from there, lowered along the plan, rolls as planned."""
    from cell.release_model import follow
    from planning.planner import PlannerSettings
    job = load_job(ROOT / "config" / "jobs" / "default.yaml")
    true_Lf = SimStrip(job.dlo, job.surface, ModelError(stiffness_scale=1.6)).Lf
    rc = RecoveryConfig()
    planned = planned_job_for_length(job, true_Lf, rc)[0]
    lift = rc.press_margin * planned.dlo.free_length + 0.001
    plan = Planner(planned, settings=PlannerSettings(touch_lift=lift)).plan()
    last1 = [n for n in plan.nodes if n.stage == 1][-1]
    first2 = [n for n in plan.nodes if n.stage == 2][0]
    assert last1.gripper[0] == pytest.approx(first2.gripper[0], abs=1e-9)
    assert last1.gripper[2] == pytest.approx(first2.gripper[2], abs=1e-9)
    assert last1.gripper[1] - first2.gripper[1] == pytest.approx(lift, abs=1e-9)
    s, held = follow(planned, plan, ModelError(stiffness_scale=1.6), true_job=job, from_transport=True)
    assert held <= 1e-3
    assert abs(float(s.pre_release_tip[0]) - job.target.x) <= 3e-3
