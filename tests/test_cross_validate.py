"""The short cross-validation of the two strip engines (bench/cross_validate.py) that CI runs: the
default job's plan driven open loop into the rod and the MuJoCo cable over its first stage II nodes.

Asserted is what issue 14 asks of every node: both engines within 3 mm of each other and of the
plan, the tip sliding <= 1 mm in each, the same bow as the plan. The strip is bowed 1 mm the plan's
way (``--bow-agree``, as the cell's LOAD turn leaves a curled strip): a perfectly straight strip's
bow at the touch is a pitchfork that each engine resolves by its own sub-mrad imperfections
(drivers/sim/mujoco_strip.py; the bench shows salmon_left taking the other bow when straight).
The full plans and the release are the bench's (``bench/cross_validate.py``)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.cross_validate import agreeing_curl, bow, cross_validate, plan_job, planned_bow_sign
from drivers.sim.model_error import ModelError
from planning.job import load_job


def test_bow_is_the_signed_distance_from_the_chord():
    xy = np.column_stack([np.zeros(5), np.linspace(0.0, 0.1, 5)])
    xy[2, 0] = -0.01                                # mid-strip 10 mm to the left of the upward chord
    assert bow(xy) == pytest.approx(0.01)
    xy[2, 0] = 0.004
    assert bow(xy) == pytest.approx(-0.004)


def test_both_engines_follow_the_first_stage_ii_nodes_together():
    job = load_job(ROOT / "config" / "jobs" / "default.yaml")
    plan = plan_job(job)
    sign = planned_bow_sign(plan)
    assert sign == -1.0 and agreeing_curl(plan, 0.1) == pytest.approx(0.1)   # default bows right; + curls bow right
    _, rows, after = cross_validate(job, ModelError(initial_bow=sign * 1e-3), substeps=2, every=1, max_nodes=3,
                                    plan=plan, release=False)
    for r in rows:
        print({k: round(v, 2) if isinstance(v, float) else v for k, v in r.items()})
    print(after)
    assert [r["node"] for r in rows] == [0, 1, 2] and all(r["stage"] == 2 for r in rows)
    for r in rows:
        assert all(np.isfinite(v) for v in r.values())
        assert r["between_mm"] < 3.0, r
        assert r["to_plan_rod_mm"] < 3.0 and r["to_plan_mujoco_mm"] < 3.0, r
        assert r["slide_rod_mm"] < 1.0 and r["slide_mujoco_mm"] < 1.0, r
    for r in rows[1:]:                               # node 0 is the touch: straight within the bow of 1 mm
        assert np.sign(r["bow_rod_mm"]) == np.sign(r["bow_mujoco_mm"]) == np.sign(r["bow_plan_mm"]), r
    assert after["mujoco"]["steps"] > 0 and after["mujoco"]["wall_per_sim_s"] > 0
