"""`dlo-cell measure` on the mock cell (lock-step, deterministic): the strip's true EI is the job's
profile EI (set inline) times the mock's ``sim.model_error.stiffness_scale``; the measurement
(tilts through the safety gate, the mock camera's frames with their clutter, masks, centrelines,
the heavy-rod fit) must find it within 15 %. The judge is the simulated discrete rod
(drivers/sim/strip.py), which shares no code with the fit (planning/heavy.py)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
import yaml

from tests._cell_util import JOBS, write_config


def _job(tmp_path, EI: float, name: str = "measure"):
    doc = yaml.safe_load((JOBS / "default.yaml").read_text())
    doc["name"] = name
    doc["dlo"] = {"profile": "steak", "EI": float(EI)}
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def _cfg(tmp_path, scale: float, curl: float = 0.0):
    return write_config(tmp_path, camera={"fps": 10},
                        sim={"model_error": {"stiffness_scale": float(scale), "rest_curvature": float(curl)}})


def _measure(tmp_path, EI_true: float, scale: float, curl: float = 0.0, session=None):
    from cell.build import build_parts
    from cell.config import load_config
    from cell.measure_stiffness import run_measurement
    from cell.runtime import CellRun
    from planning.job import load_job
    job = load_job(_job(tmp_path, EI_true / scale))
    cfg = load_config(_cfg(tmp_path, scale, curl), dry_run=True)
    parts = build_parts(job, cfg)
    try:
        cell = CellRun(job, cfg, parts, session)
        res = run_measurement(cell, hold_s=1.0)
        q0 = np.asarray(cell._start[0])
        q_end = np.asarray(parts.robot.state().q)
    finally:
        parts.close()
    return res, q0, q_end, parts


@pytest.mark.parametrize("EI_true, scale", [(1e-3, 1.6), (3e-2, 0.7)])
def test_measured_EI_within_15_percent_of_the_mocks_true_strip(tmp_path, EI_true, scale):
    t0 = time.perf_counter()
    res, q0, q_end, _ = _measure(tmp_path, EI_true, scale)
    m = res.measurement
    assert m is not None, res.reason
    assert m.fit.EI == pytest.approx(EI_true, rel=0.15), (m.fit, res.elapsed)
    # not the job's EI: the measurement sees the true strip (the profile is 1/scale off)
    assert abs(m.fit.EI / m.EI_profile - 1.0) > 0.2
    assert m.fit.rms < 1.5e-3
    assert len(m.frames) >= 6 and {f["view"] for f in m.frames} == {0, 1}
    assert m.views[0].clamp[2] == pytest.approx(0.0, abs=1e-3)
    assert abs(m.views[1].clamp[2]) == pytest.approx(math.pi, abs=1e-3)
    # the plan kept the free length above the tray and the arm ends where LOAD left it
    assert m.plan.lowest_clamp - m.L_f > 0.0
    assert np.max(np.abs(q_end - q0)) < 1e-3
    print(f"EI_true {EI_true:g}: measured {m.fit.EI:.4g} ({m.fit.EI / EI_true - 1:+.1%}), sigma "
          f"{m.fit.EI_rel_sigma:.1%}, {len(m.frames)} frames, {time.perf_counter() - t0:.0f} s")


def test_plan_refuses_a_strip_that_would_reach_the_tray(tmp_path):
    """A start height at which no clamp height keeps the free length above the tray and in view:
    refused before anything moves, naming why."""
    from cell.build import mock_camera_model
    from cell.config import load_config
    from cell.measure_stiffness import MeasureError, measuring_height
    from planning.job import load_job
    cfg = load_config(_cfg(tmp_path, 1.0), dry_run=True)
    job = load_job(JOBS / "default.yaml")
    cam = mock_camera_model(job, cfg)             # the view framed for the default 0.18 m strip
    with pytest.raises(MeasureError, match="above the tray"):
        measuring_height(job, 0.5, cam)           # 0.5 m hanging from any height in view reaches the tray
    assert measuring_height(job, job.dlo.free_length, cam) - job.dlo.free_length > job.clearance


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    from cell.cli import main
    rc = main(["measure", str(JOBS / "default.yaml"), "--dry-run", "--hold", "0", "--log",
               str(tmp_path / "s.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--hold" in err[0]
    rc = main(["measure", str(tmp_path / "missing.yaml"), "--dry-run"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1


def test_run_plans_with_the_measured_EI(tmp_path):
    """recovery.measure_stiffness: LOAD measures and PLAN gets the job with the measured EI (here the
    planner is stopped at once: a PlanningError ends the run in ABORT right after PLAN started)."""
    from cell.build import build_parts
    from cell.config import load_config
    from cell.runtime import CellRun
    from planning.job import load_job
    from planning.planner import PlanningError
    EI_true, scale = 3e-3, 1.6
    job = load_job(_job(tmp_path, EI_true / scale))
    cfg_path = write_config(tmp_path, camera={"fps": 10}, recovery={"measure_stiffness": True},
                            sim={"model_error": {"stiffness_scale": scale, "rest_curvature": 0.0}})
    cfg = load_config(cfg_path, dry_run=True)
    assert cfg.recovery.measure_stiffness
    parts = build_parts(job, cfg)
    seen = []

    class Refuse:
        def __init__(self, j):
            seen.append(j)

        def plan(self):
            raise PlanningError("stopped by the test after PLAN got its job")

    parts.planner_factory = Refuse
    events = []

    class Log:                     # the session's interface, kept in memory
        path = tmp_path / "s.mcap"

        def write(self, topic, t, doc):
            events.append(doc)

        def log(self, *a, **k):
            pass

        def image(self, *a, **k):
            pass

        def transform(self, *a, **k):
            pass

        def shapes(self, *a, **k):
            pass
    try:
        res = CellRun(job, cfg, parts, Log()).run()
    finally:
        parts.close()
    assert res.state.value == "ABORT" and "stopped by the test" in res.reason
    meas = [e for e in events if e.get("kind") == "stiffness_measured"]
    assert len(meas) == 1 and meas[0]["planned_with"] == "measured"
    assert meas[0]["EI"] == pytest.approx(EI_true, rel=0.15)
    assert meas[0]["EI_profile"] == pytest.approx(EI_true / scale)
    assert len(seen) == 1 and seen[0].dlo.EI == pytest.approx(meas[0]["EI"])
