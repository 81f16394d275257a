"""End-to-end dry runs on the simulated clock (one per rolling direction) and bad input at the CLI."""
from __future__ import annotations

import numpy as np
import pytest
from _cell_util import JOBS, make_run, write_config

from cell.cli import main
from cell.session import has_footer, read_session
from cell.supervisor import State

ORDER = [State.IDLE, State.CONNECT, State.HOME, State.LOAD, State.PLAN, State.TRANSPORT, State.TIP_ROLL,
         State.LAY, State.RELEASE, State.RETREAT, State.DONE]


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    return write_config(tmp_path_factory.mktemp("cfg"))


@pytest.mark.slow
@pytest.mark.parametrize("job", ["default.yaml", "salmon_left.yaml"])
def test_dry_run_places_the_strip(job, cfg, tmp_path):
    path = tmp_path / "run.mcap"
    run, parts, session = make_run(JOBS / job, cfg, path)
    res = run.run()
    session.close()
    assert res.state is State.DONE, res.reason
    assert res.elapsed <= 60.0                      # on the simulated clock
    seen = [State.IDLE] + [t.dst for t in res.transitions]
    # the nominal order, with RECOVER detours allowed: every placing state is visited forward only
    nominal = [s for s in seen if s is not State.RECOVER]
    dedup = [s for i, s in enumerate(nominal) if i == 0 or s is not nominal[i - 1]]
    assert dedup == ORDER
    assert all(t.cause for t in res.transitions)
    assert res.recoveries == sum(1 for t in res.transitions if t.dst is State.RECOVER)
    assert res.placement["released"] is True and "tip_error" in res.placement
    # the session holds the run: frames, estimates, plans, transitions, robot state at rest at the end
    assert has_footer(path)
    d = read_session(path)
    for topic in ("/camera/image", "/vision/estimate", "/vision/errors", "/cell/plan", "/robot/state", "/tf",
                  "/plane/shapes", "/log"):
        assert d.topic(topic), topic
    assert len(d.topic("/cell/plan")) == 1 + res.recoveries
    logged = [m["dst"] for _, m in d.topic("/cell/events") if m["kind"] == "transition"]
    assert logged == [t.dst.value for t in res.transitions]
    assert max(abs(v) for v in d.topic("/robot/state")[-1][1]["dq"]) < 1e-2
    q = parts.robot.true_q
    run.clock.sleep_until(run.clock.now() + 0.05)
    assert np.max(np.abs(parts.robot.true_q - q)) < 1e-4


def _one_line_exit_2(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert err and "\n" not in err and "Traceback" not in err
    return err


def test_bad_job_exits_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\ndlo: {profile: steak}\nstart: {x: 0, y: 0, z: 0.3}\ntarget: {x: 0.0, direction: up}\n")
    err = _one_line_exit_2(capsys, ["run", str(bad), "--dry-run"])
    assert "target.direction" in err
    err = _one_line_exit_2(capsys, ["run", str(tmp_path / "missing.yaml"), "--dry-run"])
    assert "no such file" in err
    (tmp_path / "notyaml.yaml").write_text("a: [1, 2\n")
    assert "not valid YAML" in _one_line_exit_2(capsys, ["run", str(tmp_path / "notyaml.yaml"), "--dry-run"])


@pytest.mark.parametrize("doc,field", [
    ("base: {mock}\nrobot: {type: kuka}\n", "robot.type"),
    ("base: {mock}\ncontrol: {lookahead: 0.5}\n", "control.lookahead"),
    ("base: {mock}\nrecovery: {max_recoveries: -1}\n", "recovery.max_recoveries"),
    ("base: {mock}\nsim: {model_error: {stiffness_scale: 100}}\n", "stiffness_scale"),
    ("base: {mock}\nsim: {model_error: {grasp_slip: -0.01}}\n", "grasp_slip"),
    ("base: {mock}\nsim: {model_error: {grasp_slip: 0.03}}\n", "grasp_slip"),      # more than is held
    ("base: {mock}\ngeometry: {workspace: [1, 0, 0, 0, 1, 1]}\n", "geometry.workspace"),
    ("base: {mock}\nsession: {image_format: bmp}\n", "session.image_format"),
    ("base: {mock}\ntypo_section: {}\n", "typo_section"),
    ("base: {mock}\nperception: {segment_window: maybe}\n", "perception.segment_window"),
    ("base: {mock}\nperception: {segmenter_precision: int4}\n", "perception.segmenter_precision"),
])
def test_bad_config_exits_2_with_one_line(tmp_path, capsys, doc, field):
    from _cell_util import ROOT
    p = tmp_path / "c.yaml"
    p.write_text(doc.replace("{mock}", str(ROOT / "config" / "mock.yaml")))
    err = _one_line_exit_2(capsys, ["run", str(JOBS / "default.yaml"), "--dry-run", "--config", str(p)])
    assert field in err


def test_real_cell_config_refuses_dry_run(capsys):
    from _cell_util import ROOT
    err = _one_line_exit_2(capsys, ["run", str(JOBS / "default.yaml"), "--dry-run", "--config",
                                    str(ROOT / "config" / "cell.yaml")])
    assert "mock" in err


def test_wire_needs_dry_run(capsys):
    err = _one_line_exit_2(capsys, ["run", str(JOBS / "default.yaml"), "--wire"])
    assert "--wire" in err


def test_the_configured_thresholds_file_is_the_one_the_loop_uses(tmp_path):
    """perception.thresholds names the file, even where models_dir holds a thresholds.yaml of its own;
    a missing file is a config error naming the key; one made for another regressor is refused."""
    import types

    import yaml

    from _cell_util import ROOT
    from cell.build import loop_params
    from cell.config import load_config
    from planning.validate import ConfigError
    from vision import thresholds as th

    shipped = th.load(ROOT / "models" / "thresholds.yaml")
    doc = yaml.safe_load((ROOT / "models" / "thresholds.yaml").read_text())
    doc["eps"] = 2.5 * shipped.eps
    mine = tmp_path / "mine.yaml"
    mine.write_text(yaml.safe_dump(doc))
    perception = types.SimpleNamespace(regressor=types.SimpleNamespace(sha256=shipped.model_sha256),
                                       thresholds=shipped)      # what Perception loaded from models_dir

    def cfg(path):
        p = tmp_path / "c.yaml"
        p.write_text(f"base: {ROOT / 'config' / 'mock.yaml'}\nperception: {{thresholds: {path}}}\n")
        return load_config(p)

    params, info = loop_params(cfg(mine), perception)
    assert params.eps == pytest.approx(2.5 * shipped.eps) and info["source"] == str(mine)
    with pytest.raises(ConfigError, match="perception.thresholds"):
        loop_params(cfg(tmp_path / "absent.yaml"), perception)
    doc["model_sha256"] = "f" * 64
    mine.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match="model_sha256"):
        loop_params(cfg(mine), perception)
