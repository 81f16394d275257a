"""The short cross-validation of the two strip engines (bench/cross_validate.py) that CI runs: the
default job's plan driven open loop into the rod and the MuJoCo cable over its first stage II nodes.

What is asserted is what both engines and the plan must share: the touch (the hanging strip set on
the tray) within 3 mm of each other and of the plan, and the rod on the plan without sliding. Past
the touch the engines disagree today -- the straight cable takes the other bow of the pitchfork
(DESIGN §5) and its tip slides -- which the bench reports in full (``bench/cross_validate.py``); the
test prints those rows rather than widen a tolerance around them."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.cross_validate import bow, cross_validate
from drivers.sim.model_error import ModelError
from planning.job import load_job


def test_bow_is_the_signed_distance_from_the_chord():
    xy = np.column_stack([np.zeros(5), np.linspace(0.0, 0.1, 5)])
    xy[2, 0] = -0.01                                # mid-strip 10 mm to the left of the upward chord
    assert bow(xy) == pytest.approx(0.01)
    xy[2, 0] = 0.004
    assert bow(xy) == pytest.approx(-0.004)


def test_both_engines_agree_at_the_touch_and_the_rod_follows_the_plan():
    job = load_job(ROOT / "config" / "jobs" / "default.yaml")
    _, rows, after = cross_validate(job, ModelError(), substeps=2, every=1, max_nodes=3)
    for r in rows:
        print({k: round(v, 2) if isinstance(v, float) else v for k, v in r.items()})
    print(after)
    assert [r["node"] for r in rows] == [0, 1, 2] and all(r["stage"] == 2 for r in rows)
    for r in rows:
        assert all(np.isfinite(v) for v in r.values())
    touch = rows[0]
    assert touch["between_mm"] < 3.0
    assert touch["to_plan_rod_mm"] < 3.0 and touch["to_plan_mujoco_mm"] < 3.0
    for r in rows:
        assert r["to_plan_rod_mm"] < 3.0 and r["slide_rod_mm"] < 1.0
        assert np.sign(r["bow_rod_mm"]) == np.sign(r["bow_plan_mm"])
    assert after["mujoco"]["steps"] > 0 and after["mujoco"]["wall_per_sim_s"] > 0
