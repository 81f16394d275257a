"""cell/friction_id.py: the friction a slip seen in the shape shows (against a Coulomb oracle)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cell.friction_id import MIN_SLIP, TipSample, find_slip, identify


def coulomb_track(mu_true, angles_deg, rate=0.002, noise=0.0, bias=0.0, seed=0):
    """An independent oracle: the tip sticks while the planned force is inside the true cone
    (|d| <= atan mu_true) and slides ``rate`` m per frame, in the direction of the force's
    tangential part, while it is outside."""
    rng = np.random.default_rng(seed)
    x, out = 0.0, []
    for i, a in enumerate(angles_deg):
        d = math.radians(a)
        if abs(d) > math.atan(mu_true):
            x += math.copysign(rate, d)
        out.append(TipSample(t=0.2 * i, stage=2, tip_x=x + bias + noise * rng.standard_normal(),
                             planned_tip_x=0.0, psi=math.pi / 2 + d))
    return out


def test_no_slip_and_a_constant_bias_are_not_a_slip():
    assert find_slip(coulomb_track(0.5, np.linspace(0, 10, 40), bias=0.004, noise=0.0005)) is None


@pytest.mark.parametrize("mu_true", [0.05, 0.1, 0.15, 0.3])
def test_identified_bound_holds_and_is_tight(mu_true):
    angles = np.linspace(0.0, 25.0, 120)          # the plan's force angle grows through the cone
    slip = find_slip(coulomb_track(mu_true, angles, noise=0.0003))
    assert slip is not None and slip.distance > MIN_SLIP
    fid = identify(slip, mu_job=0.5)
    assert fid.mu_upper > mu_true                  # an upper bound: the tip moved at those angles
    assert fid.mu_upper < 1.15 * mu_true + 0.01    # and a tight one (fine sampling)
    assert fid.mu < mu_true                        # the re-plan's friction is below the true one
    assert fid.mu <= 0.5


def test_the_job_friction_is_never_raised():
    slip = find_slip(coulomb_track(0.45, np.linspace(0.0, 40.0, 120)))
    fid = identify(slip, mu_job=0.3)
    assert fid.mu <= 0.3 and fid.reason


def test_a_push_at_a_normal_force_is_no_friction():
    # the tip jumps 8 mm while the plan pressed straight down: no cone explains it
    s = [TipSample(t=0.2 * i, stage=3, tip_x=(0.008 if i >= 10 else 0.0) + 1e-4 * i, planned_tip_x=0.0,
                   psi=math.pi / 2) for i in range(20)]
    slip = find_slip(s)
    assert slip is not None
    fid = identify(slip, mu_job=0.5)
    assert "not a slip" in fid.reason and fid.mu >= 0.02


def test_stage_one_samples_are_ignored():
    s = [TipSample(t=0.2 * i, stage=1, tip_x=0.01 * i, planned_tip_x=0.0, psi=math.pi / 2) for i in range(10)]
    assert find_slip(s) is None


def test_motion_against_the_tangential_force_is_a_push():
    # the plan's force leans to -x (psi < pi/2): friction would give way toward -x, the tip went +x
    s = [TipSample(t=0.2 * i, stage=3, tip_x=0.001 * max(0, i - 5), planned_tip_x=0.0,
                   psi=math.pi / 2 - math.radians(6.0)) for i in range(20)]
    fid = identify(find_slip(s), mu_job=0.5)
    assert "push" in fid.reason and fid.mu == 0.5


def test_the_slip_direction_follows_the_force():
    fid = identify(find_slip(coulomb_track(0.1, -np.linspace(0.0, 25.0, 120))), mu_job=0.5)
    assert not fid.reason and 0.1 < fid.mu_upper < 0.125


def test_a_slip_after_the_shape_left_the_plan_shows_no_friction():
    # the strip took another shape (error over eps) and only then did the tip move: the planned
    # force direction is not the strip's, so the job's friction stands
    s = coulomb_track(0.1, np.linspace(0.0, 25.0, 120))
    s = [dataclasses.replace(x, error=20.0 if i > 10 else 1.0) for i, x in enumerate(s)]
    fid = identify(find_slip(s), mu_job=0.5, eps=8.0)
    assert "left the plan" in fid.reason and fid.mu == 0.5
    ok = [dataclasses.replace(x, error=1.0) for x in s]
    assert not identify(find_slip(ok), mu_job=0.5, eps=8.0).reason
