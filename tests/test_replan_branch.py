"""planning/replan_branch.py (the touch's two bows) and cell/recovery_placement.py (the laid tip)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cell.recovery_placement import TIP_TOLERANCE, laid_check
from planning import stages as S
from planning.frames import CellGeometry
from planning.job import load_job
from planning.replan_branch import bow, on_other_branch, other_branch_node, planned_bow_sign

JOB = "config/jobs/default.yaml"


def _setups():
    from _cell_util import ROOT
    job = load_job(ROOT / JOB)
    left = dataclasses.replace(job, target=dataclasses.replace(job.target, direction="left"))
    return S.Setup(job, CellGeometry()), S.Setup(left, CellGeometry())


def test_bow_of_an_arc_is_its_sagitta_with_the_side():
    t = np.linspace(0.0, math.pi / 3, 200)
    R = 0.1
    arc = np.column_stack([R * np.sin(t), R * (1 - np.cos(t))])     # turns left: lies right of its chord
    sag = R * (1 - math.cos(math.pi / 6))
    assert bow(arc) == pytest.approx(-sag, rel=1e-3)
    assert bow(arc * [1, -1]) == pytest.approx(sag, rel=1e-3)
    assert bow(np.column_stack([np.linspace(0, 1, 10), np.zeros(10)])) == pytest.approx(0.0)


@pytest.mark.parametrize("phi0,k,Lt", [(math.pi / 2 - 0.02, 0.02, 0.6), (math.pi / 2 - 0.3, 0.3, 0.4),
                                      (1.0, 0.6, 0.3)])
def test_the_other_branch_is_the_left_rolling_closed_form(phi0, k, Lt):
    """An independent oracle: the mirror of a right-rolling stage II node is the closed-form node
    of the same job rolling left with phi0 mirrored (s0 = 3 L~/4)."""
    right, left = _setups()
    nr = S.nodes_from_batch(right, S.stage2(right, phi0, k, Lt, fast=False))[0]
    nl = S.nodes_from_batch(left, S.stage2(left, math.pi - phi0, k, Lt, fast=False))[0]
    m = other_branch_node(nr)
    assert np.max(np.abs(m.shape - nl.shape)) < 1e-9
    assert m.s0 == pytest.approx(nl.s0) and m.psi == pytest.approx(nl.psi)
    assert np.allclose(m.base, nl.base) and m.gripper == nr.gripper      # the arm still holds it there
    assert bow(m.shape) == pytest.approx(-bow(nr.shape))
    assert on_other_branch(m.shape, planned_bow_sign([nr])) == (abs(bow(nr.shape)) > 0.003)
    assert not on_other_branch(nr.shape, planned_bow_sign([nr]))


def test_only_stage_two_nodes_have_another_branch():
    right, _ = _setups()
    n3 = S.nodes_from_batch(right, S.stage3(right, [0.05], [0.3], [0.4], fast=False))[0]
    with pytest.raises(ValueError):
        other_branch_node(n3)


def test_laid_check():
    assert laid_check([0.001, 0.002, 0.0015], 0.0).ok is True
    off = laid_check([0.009, 0.008, 0.0085, float("nan")], 0.0)
    assert off.ok is False and off.seen == 3 and "+8.5 mm" in off.reason
    assert laid_check([], 0.0).ok is None
    assert laid_check([0.0, TIP_TOLERANCE * 1.01], 0.0).ok is True        # the median decides
