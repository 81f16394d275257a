"""`dlo-cell measure` on the mock cell (lock-step, deterministic): the strip's true EI is the job's
profile EI (set inline) times the mock's ``sim.model_error.stiffness_scale``; the measurement
(tilts through the safety gate, the mock camera's frames with their clutter, masks, centrelines,
the heavy-rod fit) must find it within 15 %. The judge is the simulated discrete rod
(drivers/sim/strip.py), which shares no code with the fit (planning/stiffness.py). One shared run
at the soft end of the oracle range; bench/stiffness.py sweeps EI 1e-4 to 1e-1."""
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


EI_TRUE, SCALE = 1e-4, 1.6       # meat-soft (load ratio ~220): the case the camera read +143 % (a wound strip)


@pytest.fixture(scope="module")
def measured_run(tmp_path_factory):
    """One lock-step run shared by the assertions below: CONNECT, HOME, LOAD with
    recovery.measure_stiffness (the two cantilever views through the gate, 5 fps frames, the fit),
    then PLAN gets the job with the measured EI (here a stand-in planner stops the run at once)."""
    from cell.build import build_parts
    from cell.config import load_config
    from cell.runtime import CellRun
    from planning.job import load_job
    from planning.planner import PlanningError
    tmp_path = tmp_path_factory.mktemp("measure")
    job = load_job(_job(tmp_path, EI_TRUE / SCALE))
    cfg_path = write_config(tmp_path, recovery={"measure_stiffness": True},
                            sim={"model_error": {"stiffness_scale": SCALE, "rest_curvature": 0.1}})
    cfg = load_config(cfg_path, dry_run=True)
    parts = build_parts(job, cfg)
    seen = []

    class Refuse:
        def __init__(self, j):
            seen.append((j, np.asarray(parts.robot.state().q, dtype=float)))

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
    t0 = time.perf_counter()
    try:
        cell = CellRun(job, cfg, parts, Log())
        res = cell.run()
    finally:
        parts.close()
    return {"res": res, "m": getattr(cell, "_stiffness", None), "events": events, "seen": seen,
            "seconds": time.perf_counter() - t0}


def test_measured_EI_within_15_percent_of_the_mocks_true_strip(measured_run):
    m = measured_run["m"]
    assert m is not None, measured_run["res"].reason
    f = m.fit
    assert f.EI == pytest.approx(EI_TRUE, rel=0.15), (f, measured_run["seconds"])
    # not the job's EI: the measurement sees the true strip (the profile is 1/scale off)
    assert abs(f.EI / m.EI_profile - 1.0) > 0.2
    assert f.rms < 1.0e-3
    # the stated 1 sigma: frames as the jackknife's blocks, and it covers the error
    assert f.n_blocks == len(m.frames) >= 6 and {fr["view"] for fr in m.frames} == {0, 1}
    assert 0.0 < f.EI_rel_sigma < 0.15 and abs(f.EI / EI_TRUE - 1.0) < 3 * f.EI_rel_sigma + 0.03
    assert not f.curl_resolved                       # meat-soft: the curl does not show
    assert m.views[0].clamp[2] == pytest.approx(0.0, abs=1e-3)
    assert abs(m.views[1].clamp[2]) == pytest.approx(math.pi, abs=1e-3)
    # the plan kept the free length above the tray and the arm was back where LOAD left it
    assert m.plan.lowest_clamp - m.L_f > 0.0
    (_, q_plan), = measured_run["seen"]
    assert np.max(np.abs(q_plan - np.asarray(m.plan.waypoints[-1][1]))) < 1e-3
    print(f"EI_true {EI_TRUE:g}: measured {f.EI:.4g} ({f.EI / EI_TRUE - 1:+.1%}), sigma "
          f"{f.EI_rel_sigma:.1%}, {len(m.frames)} frames, {measured_run['seconds']:.0f} s")


def test_run_plans_with_the_measured_EI(measured_run):
    """recovery.measure_stiffness: LOAD measures and PLAN gets the job with the measured EI (the
    planner stand-in ends the run in ABORT right after PLAN started); the session records it."""
    res, events, seen = measured_run["res"], measured_run["events"], measured_run["seen"]
    assert res.state.value == "ABORT" and "stopped by the test" in res.reason
    meas = [e for e in events if e.get("kind") == "stiffness_measured"]
    assert len(meas) == 1 and meas[0]["planned_with"] == "measured"
    assert meas[0]["EI"] == pytest.approx(EI_TRUE, rel=0.15)
    assert meas[0]["EI_profile"] == pytest.approx(EI_TRUE / SCALE)
    assert meas[0]["n_blocks"] >= 6 and meas[0]["EI_sigma_clamp"] > 0.0
    assert len(seen) == 1 and seen[0][0].dlo.EI == pytest.approx(meas[0]["EI"])


def test_plan_refuses_a_strip_that_would_reach_the_tray(tmp_path):
    """A start height at which no clamp height keeps the free length above the tray and in view:
    refused before anything moves, naming why."""
    from cell.build import mock_camera_model
    from cell.config import load_config
    from cell.measure_stiffness import MeasureError, measuring_height
    from planning.job import load_job
    cfg = load_config(write_config(tmp_path), dry_run=True)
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
