"""`dlo-cell plan` through a subprocess: exit codes, one-line errors, the JSON schema, the picture."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "cell.cli", "plan", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=240)


def test_plan_default_writes_json_and_png(tmp_path):
    js, png = tmp_path / "plan.json", tmp_path / "plan.png"
    r = _run("config/jobs/default.yaml", "--json", js, "--plot", png)
    assert r.returncode == 0, r.stderr
    assert "nodes (I" in r.stdout and "min margins" in r.stdout
    doc = json.loads(js.read_text())
    for key in ("dlo", "surface", "plane", "direction", "nodes"):
        assert key in doc
    assert set(doc["dlo"]) >= {"name", "length", "EI", "width", "thickness", "grasp_length"}
    assert set(doc["surface"]) >= {"height", "normal_angle", "mu_dlo_tray", "mu_tray_table"}
    assert set(doc["plane"]) == {"x", "y", "z", "yaw"} and doc["direction"] in ("right", "left")
    L_f = doc["dlo"]["length"] - doc["dlo"]["grasp_length"]
    for n in doc["nodes"]:
        assert n["stage"] in (1, 2, 3)
        for key in ("k", "s0", "Ltilde", "l", "psi"):
            assert isinstance(n[key], float)
        assert len(n["base"]) == 3 and len(n["gripper"]) == 3 and len(n["tcp"]) == 6 and len(n["q"]) == 6
        assert len(n["shape"]) == 101 and all(len(p) == 3 for p in n["shape"])
        assert n["shape"][-1] == pytest.approx(n["gripper"], abs=1e-8)   # the last sample is the gripper
        assert n["shape"][0] == pytest.approx(n["base"], abs=1e-8)
        sh = n["shape"]
        arc = sum(((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2) ** 0.5 for a, b in zip(sh, sh[1:]))
        assert arc == pytest.approx(L_f, rel=2e-3)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the end condition and the stage I -> II boundary travel in the plan (the cell checks tip
    # contact at the touch node before it starts stage II)
    assert "goal: " in r.stdout and "min bend radius" in r.stdout
    b, end = doc["meta"]["stage_boundaries"], doc["meta"]["end"]
    st = [n["stage"] for n in doc["nodes"]]
    assert st[b["touch"]] == 1 and st[b["touch"] + 1] == 2 and b["stage2_start"] == b["touch"] + 1
    assert isinstance(end["goal_reached"], bool) and end["min_bend_radius_m"] > 0


def test_bad_yaml_exits_2_one_line(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("name: x\ndlo: [1, 2\n")
    r = _run(p)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "not valid YAML" in r.stderr
    assert "Traceback" not in r.stderr


def test_missing_field_names_it(tmp_path):
    p = tmp_path / "job.yaml"
    p.write_text("dlo: {profile: steak}\nstart: {x: 0, y: 0, z: 0.3}\n")
    r = _run(p)
    assert r.returncode == 2 and "target" in r.stderr and "missing" in r.stderr
    p.write_text("dlo: {profile: steak}\nstart: {x: 0, y: 0, z: 0.3}\ntarget: {x: 0, direction: up}\n")
    r = _run(p)
    assert r.returncode == 2 and "target.direction" in r.stderr


def test_missing_file_and_bad_output_dir(tmp_path):
    r = _run(tmp_path / "nope.yaml")
    assert r.returncode == 2 and "no such file" in r.stderr
    r = _run("config/jobs/default.yaml", "--json", tmp_path / "no" / "dir" / "p.json")
    assert r.returncode == 2 and "--json" in r.stderr


def test_infeasible_job_exits_1_with_reason(tmp_path):
    p = tmp_path / "far.yaml"
    p.write_text("dlo: {profile: steak}\nplane: {x: 0.6}\nstart: {x: 0.55, y: 0, z: 0.3}\n"
                 "target: {x: 0.0, direction: right}\n")
    r = _run(p)
    assert r.returncode == 1 and "tray footprint" in r.stderr and "Traceback" not in r.stderr
