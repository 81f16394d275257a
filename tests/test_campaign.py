"""The campaign runner (bench/campaign_runner.py) and the two campaign benches that use it.

Without Ray: a job's draws depend on (seed, index) alone (any subset, any length, any other
bounds), ``--draws sequential`` is the older single stream (reference values from the bench as
it was), results stream to JSON lines and a torn or partial file resumes without re-running what
it holds, bad options exit 2 with one line, and a real open-loop job runs on the sequential path.
With Ray (``pip install -e '.[scale]'``): the same campaign through a local Ray gives the
sequential path's row for the same job, and the same seed plans the same jobs to the bit
sequentially and on 1 and 2 local Ray workers.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench import campaign_runner as cr
from bench.campaign import job_specs
from drivers.sim.model_error import ModelErrorBounds
from planning.validate import ConfigError

# config/mock.yaml's sim.bounds when the runner was written (the references below were drawn
# with them by the bench's code before the runner)
BOUNDS = {"stiffness_scale": [0.7, 1.6], "length_scale": [0.98, 1.02], "gravity_scale": 1.0,
          "grasp_offset": [-0.003, 0.003], "friction_scale": [0.9, 1.2]}


def _bounds(**over):
    return ModelErrorBounds.from_config({**BOUNDS, **over})


def test_a_jobs_draws_depend_on_seed_and_index_only():
    b = _bounds()
    full = job_specs(3, 6, b)
    assert job_specs(3, 9, b)[:6] == full                       # a longer campaign begins with the same jobs
    assert job_specs(3, 6, b, only=[4, 1]) == [full[1], full[4]]
    assert job_specs(4, 6, b) != full
    # bounds that draw more (a rest curvature) leave the geometry and the older errors as they were
    curved = job_specs(3, 6, _bounds(rest_curvature=[-0.3, 0.3]))
    for a, c in zip(full, curved):
        assert a["job"] == c["job"]
        older = [k for k in a["model_error"] if k != "rest_curvature"]
        assert [c["model_error"][k] for k in older] == [a["model_error"][k] for k in older]
        assert c["model_error"]["rest_curvature"] != 0.0
    # the job's, the model error's and plan_follow's length-error streams are distinct streams
    first = [cr.job_rng(3, 2, cr.STREAM_JOB).random(), cr.job_rng(3, 2, cr.STREAM_MODEL_ERROR).random(),
             np.random.default_rng([3, 2]).random(), np.random.default_rng(3).random(), cr.job_rng(3, 0, 0).random()]
    assert len(set(first)) == len(first)
    # the spec is the whole job: plain data that a worker on another machine rebuilds it from
    assert json.loads(json.dumps(full)) == full


def test_sequential_draws_are_the_older_benchs_stream():
    specs = job_specs(11, 3, _bounds(), draws="sequential")
    ref = [("campaign-000-steak-right", -0.10408295661690177, 0.4746472016539689, 1.0320938113568119, 0.9825926447283388),
           ("campaign-001-salmon-right", -0.08733054256121368, 0.7933197737540569, 1.0179473695544032, 1.140660805133545),
           ("campaign-002-bass_fillet-left", 0.0633246799094097, 0.6004820422167424, 1.5112879708193594,
            0.9602306862483658)]
    for s, (name, x, mu, ei, fr) in zip(specs, ref):
        assert s["name"] == name
        assert s["job"]["target"]["x"] == pytest.approx(x, abs=1e-15)
        assert s["job"]["surface"]["mu_dlo_tray"] == pytest.approx(mu, abs=1e-15)
        assert s["model_error"]["stiffness_scale"] == pytest.approx(ei, abs=1e-15)
        assert s["model_error"]["friction_scale"] == pytest.approx(fr, abs=1e-15)
    # the per-job draws (the default) are other jobs than the older stream's (the bench's help says so)
    assert job_specs(11, 3, _bounds())[0]["job"] != specs[0]["job"]


def _args(**kw):
    base = {"rest_curvature": None, "friction_scale": None}
    return SimpleNamespace(**{**base, **kw})


def test_rest_curvature_draws_both_signs_and_the_friction_bound_overrides():
    doc = cr.bounds_doc(BOUNDS, _args(rest_curvature=0.3, friction_scale=[0.45, 0.6]))
    assert doc["rest_curvature"] == [-0.3, 0.3] and doc["friction_scale"] == [0.45, 0.6]
    specs = job_specs(0, 40, ModelErrorBounds.from_config(doc))
    k0 = np.array([s["model_error"]["rest_curvature"] for s in specs])
    mu = np.array([s["model_error"]["friction_scale"] for s in specs])
    assert (k0 < -0.05).sum() >= 5 and (k0 > 0.05).sum() >= 5 and np.all(np.abs(k0) <= 0.3)
    assert np.all((mu >= 0.45) & (mu <= 0.6))
    with pytest.raises(ConfigError, match="rest-curvature"):
        cr.bounds_doc(BOUNDS, _args(rest_curvature=-0.1))
    with pytest.raises(ConfigError, match="friction_scale"):
        cr.bounds_doc(BOUNDS, _args(friction_scale=[0.6, 0.4]))


@pytest.mark.parametrize("argv,field", [
    (["--friction-scale", "0.6", "0.4"], "friction_scale"),
    (["--rest-curvature", "5"], "rest_curvature"),
    (["--engine", "bullet"], "--engine"),
    (["--workers", "-1"], "--workers"),
    (["--compare", "--resume"], "--compare"),
    (["--address", "127.0.0.1:1"], "--address"),
])
def test_bad_options_exit_2_with_one_line(argv, field, capsys, tmp_path):
    from bench import plan_follow
    rc = plan_follow.main(["--n", "1", "--out", str(tmp_path / "r.jsonl"), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and field in err, err


@pytest.mark.parametrize("script", ["campaign", "plan_follow"])
def test_mujoco_engine_not_importable_is_one_line(script, monkeypatch, capsys, tmp_path):
    import importlib
    monkeypatch.setitem(sys.modules, "drivers.sim.mujoco_strip", None)    # import fails as without it
    mod = importlib.import_module(f"bench.{script}")
    rc = mod.main(["--n", "1", "--workers", "0", "--engine", "mujoco", "--out", str(tmp_path / "r.jsonl")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--engine mujoco" in err and "fix:" in err, err


def test_ei_draw_is_log_uniform_per_job_and_leaves_the_other_draws():
    from bench import campaign as C
    from planning import heavy as hv
    from planning.job import job_from_dict
    b = _bounds(rest_curvature=[-0.3, 0.3])
    plain = job_specs(2, 40, b)
    soft = job_specs(2, 40, b, ei=(1e-3, 1e-1))
    assert job_specs(2, 44, b, ei=(1e-3, 1e-1))[:40] == soft                  # (seed, index) alone
    assert job_specs(2, 40, b, ei=(1e-3, 1e-1), only=[7]) == [soft[7]]
    ei = np.array([s["job"]["dlo"]["EI"] for s in soft])
    assert np.all((ei >= 1e-3) & (ei <= 1e-1))
    u = np.log(ei / 1e-3) / np.log(100.0)                                    # uniform in log EI
    assert abs(u.mean() - 0.5) < 0.12 and (u < 0.25).sum() >= 5 and (u > 0.75).sum() >= 5
    assert soft[0]["job"]["dlo"]["EI"] == C.draw_ei(2, 0, 1e-3, 1e-1) != C.draw_ei(3, 0, 1e-3, 1e-1)
    for a, c in zip(plain, soft):                                               # only the EI and its force bound
        assert a["model_error"] == c["model_error"]
        ja, jc = dict(a["job"]), dict(c["job"])
        da, dc = ja.pop("dlo"), jc.pop("dlo")
        assert ja == jc and da["profile"] == dc["profile"]
        assert dc["max_contact_force"] == pytest.approx(da["max_contact_force"] * dc["EI"] / da["EI"], rel=0.02, abs=0.1)
    lr = [hv.load_ratio(job_from_dict(s["job"], s["name"]).dlo) for s in soft]
    # the range reaches the hand-over (30) only for the salmon's section near 1e-3 (41 at 1e-3)
    assert min(lr) < 3 and 10 < max(lr) <= 41.5


def test_load_ratio_bands_and_the_summary_by_band():
    from bench import campaign as C
    assert [C.load_ratio_band(v) for v in (0.2, 2.99, 3.0, 29.9, 30.0, 99.0, 100.0, 5400.0, math.nan)] == \
        ["<3", "<3", "3-30", "3-30", "30-100", "30-100", ">100", ">100", "?"]
    rows = [{"load_ratio": 0.5, "success": True, "planned_model": "gravity-free"},
            {"load_ratio": 50.0, "success": False, "planned_model": "heavy"},
            {"load_ratio": 40.0, "success": True, "planned_model": "heavy"},
            {"state": "CRASH"}]
    assert C.by_band(rows) == {"<3": {"jobs": 1, "success": 1, "heavy": 0},
                               "30-100": {"jobs": 2, "success": 1, "heavy": 2}}


def test_the_gravity_free_baseline_is_the_planners_option():
    from bench import campaign as C
    from planning import heavy as hv
    from planning.planner import PlannerSettings
    d = SimpleNamespace(density=1050.0, width=0.05, thickness=0.01, free_length=0.2, EI=1e-4)
    assert hv.gravity_meta(d)["model"] == "heavy"
    assert hv.gravity_meta(d, planner="gravity-free")["model"] == "gravity-free"
    made = []

    class P:                                                    # the planner's constructor signature
        def __init__(self, job, geometry, kin, settings):
            self.job, self.geometry, self.kin, self.settings = job, geometry, kin, settings
            made.append(self)
    base = C.forced_model(lambda j: P(j, "geo", "kin", PlannerSettings(touch_lift=0.004)), "gravity-free")
    p = base("job")
    assert p.settings.gravity_model == "gravity-free" and p.settings.touch_lift == 0.004 and p.geometry == "geo"
    assert PlannerSettings().gravity_model == "auto"
    f = lambda j: j                                             # noqa: E731
    assert C.forced_model(f, "heavy") is f


def test_a_rows_gravity_columns_come_from_the_plan_even_without_a_release():
    from bench import campaign as C
    from planning import heavy as hv
    from planning.job import job_from_dict
    spec = job_specs(0, 2, _bounds(), ei=(1e-5, 1e-3))[1]
    job = job_from_dict(spec["job"], spec["name"])
    meta = {"gravity": hv.gravity_meta(job.dlo)}
    faulted = SimpleNamespace(gravity={}, run=SimpleNamespace(plan=SimpleNamespace(meta=meta)))
    row = C.gravity_columns(job, spec, faulted)
    scale = spec["model_error"]["stiffness_scale"]
    assert row["planned_model"] == "heavy" and row["planner_option"] == "auto"
    assert row["EI"] == spec["job"]["dlo"]["EI"] and row["EI_true"] == pytest.approx(row["EI"] * scale)
    assert row["load_ratio"] == pytest.approx(hv.load_ratio(job.dlo)) == row["load_ratio_planned"]
    assert row["load_ratio_true"] == pytest.approx(row["load_ratio"] / scale)
    unplanned = C.gravity_columns(job, spec, SimpleNamespace(gravity={}, run=SimpleNamespace(plan=None)))
    assert unplanned["planned_model"] is None and unplanned["load_ratio"] == row["load_ratio"]


@pytest.mark.parametrize("argv,field", [
    (["--ei", "0", "1e-1"], "--ei"),
    (["--ei", "1e-1", "1e-3"], "--ei"),
    (["--ei", "nan", "1"], "--ei"),
    (["--ei", "soft", "1"], "--ei"),
    (["--planner", "weightless"], "--planner"),
])
def test_bad_ei_or_planner_exit_2_with_one_line(argv, field, capsys, tmp_path):
    from bench import campaign
    rc = campaign.main(["--n", "1", "--workers", "0", "--out", str(tmp_path / "r.jsonl"), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and field in err and "fix:" in err, err
    assert not (tmp_path / "r.jsonl").exists()


def probe_job(context: dict, spec: dict) -> dict:
    """A job that costs nothing: its row from the spec; logs that it ran; fails where told."""
    with open(context["log"], "a") as fh:
        fh.write(f"{spec['index']}\n")
    if spec["index"] in context["crash"]:
        raise RuntimeError("injected fault")
    return {"state": "DONE", "success": True, "x": spec["job"]["target"]["x"], "nan": math.nan}


def _ran(log: Path) -> list[int]:
    return [int(v) for v in log.read_text().split()] if log.exists() else []


def test_sequential_run_streams_rows_and_resumes_what_is_missing(tmp_path):
    specs = job_specs(5, 5, _bounds())
    out, log = tmp_path / "c.jsonl", tmp_path / "ran.txt"
    ctx = {"log": str(log), "crash": [3]}
    ident = {"script": "probe", "seed": 5}
    seen = []
    st = cr.run_jobs("test_campaign:probe_job", ctx, specs, workers=0, address=None, out=out, identity=ident,
                     on_row=seen.append)
    lines = [json.loads(v) for v in out.read_text().splitlines()]     # strict JSON: NaN written as null
    assert lines[0] == {"format": cr.FORMAT, "campaign": ident}
    assert [r["index"] for r in lines[1:]] == [0, 1, 2, 3, 4] == [r["index"] for r in seen]
    assert lines[1]["x"] == specs[0]["job"]["target"]["x"] and lines[1]["nan"] is None
    assert lines[4]["state"] == "CRASH" and "injected fault" in lines[4]["reason"]     # a crash is a row
    assert st.mode == "sequential" and st.ran == 5 and _ran(log) == [0, 1, 2, 3, 4]

    # a run killed after three rows, the third cut short: resume runs the third to the fifth only
    keep = out.read_text().splitlines()
    out.write_text("\n".join(keep[:3]) + "\n" + keep[3][: len(keep[3]) // 2])
    log.unlink()
    st2 = cr.run_jobs("test_campaign:probe_job", ctx, specs, workers=0, address=None, out=out, identity=ident,
                      resume=True)
    assert _ran(log) == [2, 3, 4] and st2.ran == 3
    assert [cr.comparable(r) for r in st2.rows] == [cr.comparable(r) for r in st.rows]
    again = [json.loads(v) for v in out.read_text().splitlines()]
    assert [r["index"] for r in again[1:]] == [0, 1, 2, 3, 4]

    # all there: a resume runs nothing; another campaign's file or a stranger is refused in one line
    log.unlink()
    assert cr.run_jobs("test_campaign:probe_job", ctx, specs, workers=0, address=None, out=out, identity=ident,
                       resume=True).ran == 0 and _ran(log) == []
    with pytest.raises(ConfigError, match="seed"):
        cr.run_jobs("test_campaign:probe_job", ctx, specs, workers=0, address=None, out=out,
                    identity={**ident, "seed": 6}, resume=True)
    other = tmp_path / "other.jsonl"
    other.write_text("hello\n")
    with pytest.raises(ConfigError, match="not a campaign results file"):
        cr.run_jobs("test_campaign:probe_job", ctx, specs, workers=0, address=None, out=other, identity=ident,
                    resume=True)


def test_laid_fraction_and_recovery_causes():
    s = np.linspace(0.0, 0.2, 21)
    mask = np.zeros(21, bool)
    mask[:11] = True                           # the first 10 segments (0.1 m of 0.2 m) on the tray
    strip = SimpleNamespace(s=s, contact_mask=mask)
    assert cr.laid_fraction(strip) == pytest.approx(0.5) and cr.touching_fraction(strip) == pytest.approx(0.5)
    mask[:3] = False                           # a curled tip rises off the tray: laid still, not touching
    assert cr.laid_fraction(strip) == pytest.approx(0.5) and cr.touching_fraction(strip) == pytest.approx(0.35)
    mask[12] = True                            # the lift-off line at a lone node in contact
    assert cr.laid_fraction(strip) == pytest.approx(0.6) and cr.touching_fraction(strip) == pytest.approx(0.35)
    mask[:] = False                            # hanging in the air
    assert cr.laid_fraction(strip) == 0.0 and cr.touching_fraction(strip) == 0.0
    from cell.supervisor import Event, State, Transition
    trs = [Transition(1.0, State.PLAN, Event.ENTER_TRANSPORT, State.TRANSPORT, "planned"),
           Transition(5.0, State.TIP_ROLL, Event.DIVERGED, State.RECOVER,
                      "accuracy error 108 > eps 21.2 for 3 frame(s)"),
           Transition(9.0, State.TRANSPORT, Event.DIVERGED, State.RECOVER,
                      "the hanging strip looks +6.1 mm longer than at LOAD for 3 frames: rest, measure it and re-plan"),
           Transition(12.0, State.LAY, Event.DIVERGED, State.RECOVER,
                      "no usable estimate for 2.0 s (last: confidence 0.10): rest and re-observe")]
    assert [(r["from"], r["kind"]) for r in cr.recoveries(trs)] == [
        ("TIP_ROLL", "accuracy"), ("TRANSPORT", "grasp_slip"), ("LAY", "no_estimate")]


@pytest.fixture(scope="module")
def sequential_job0(tmp_path_factory):
    """Job 0 of a real open-loop campaign (plan, drive the rod, release) on the sequential path."""
    from bench import plan_follow
    out = tmp_path_factory.mktemp("seq") / "pf.jsonl"
    rc = plan_follow.main(["--n", "2", "--only", "0", "--workers", "0", "--no-compensation", "--out", str(out)])
    assert rc == 0
    return out


def test_open_loop_job_on_the_sequential_path(sequential_job0):
    rows = [json.loads(v) for v in sequential_job0.read_text().splitlines()[1:]]
    assert [r["index"] for r in rows] == [0]
    r = rows[0]
    assert r["state"] in ("PLACED", "MISSED") and r["engine"] == "rod"
    assert 0.0 < r["laid_fraction"] <= 1.0 and 0.0 < r["planned_laid_fraction"] <= 1.0
    summary = json.loads(cr.summary_path(sequential_job0).read_text())
    assert summary["mode"] == "sequential" and summary["summary"]["jobs"] == 1
    assert summary["rows"][0]["tip"] == r["tip"]


@pytest.mark.slow
@pytest.mark.skipif(cr.ray_available() is not None, reason=str(cr.ray_available()))
def test_the_campaign_on_a_local_ray_gives_the_sequential_rows(sequential_job0, tmp_path):
    from bench import plan_follow
    out = tmp_path / "ray.jsonl"
    rc = plan_follow.main(["--n", "2", "--only", "0", "--workers", "1", "--no-compensation", "--out", str(out)])
    assert rc == 0
    rows = {json.loads(v)["index"]: json.loads(v) for v in out.read_text().splitlines()[1:]}
    assert sorted(rows) == [0]
    assert json.loads(cr.summary_path(out).read_text())["mode"] == "ray-local-1"
    seq = json.loads(sequential_job0.read_text().splitlines()[1])
    assert cr.comparable(rows[0]) == cr.comparable(seq)               # the same job whatever the worker count
    assert rows[0]["worker"].split(":")[1] != str(__import__("os").getpid())    # ran in Ray's worker


@pytest.mark.slow
@pytest.mark.skipif(cr.ray_available() is not None, reason=str(cr.ray_available()))
def test_the_same_seed_plans_the_same_jobs_sequentially_and_on_1_and_2_ray_workers(tmp_path):
    # the planner has no wall-clock cut (its searches stop at expansion budgets), so a job's plan
    # does not depend on the load, the process it runs in, what that process planned before (the
    # sequential run plans job 1 after job 0 in one process; Ray plans each in its own worker) or
    # the worker count: the rows name each plan by the digest of its nodes
    from bench import plan_follow
    rows = {}
    for w in (0, 1, 2):
        out = tmp_path / f"w{w}.jsonl"
        assert plan_follow.main(["--n", "2", "--plan-only", "--no-compensation", "--workers", str(w),
                                 "--out", str(out)]) == 0
        rows[w] = [json.loads(v) for v in out.read_text().splitlines()[1:]]
        assert json.loads(cr.summary_path(out).read_text())["mode"] == ("sequential" if w == 0 else f"ray-local-{w}")
    assert [r["state"] for r in rows[0]] == ["PLANNED", "PLANNED"] and rows[0][0]["digest"] != rows[0][1]["digest"]
    assert all(not r["cut_by_time"] for r in rows[0])
    for w in (1, 2):
        assert sorted(r["index"] for r in rows[w]) == [0, 1]
        by_index = {r["index"]: r for r in rows[w]}
        assert [cr.comparable(by_index[i]) for i in (0, 1)] == [cr.comparable(r) for r in rows[0]], w
        assert all(r["worker"].split(":")[1] != str(__import__("os").getpid()) for r in rows[w])
