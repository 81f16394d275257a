"""Every key of the limits table (README / issue 16) against the code: its default, the bound the
config may not pass (refused with one line naming the key and the bound), the values accepted
with a warning (looser than the cell's default) and the rules that cannot be loosened at all.

The rows below are written out here, not read from safety.limits.TABLE: they are the documented
table, and the code must agree with them."""
from __future__ import annotations

import math

import numpy as np
import pytest

from planning.frames import CellGeometry
from planning.ur5e import UR5e
from planning.validate import ConfigError
from safety.limits import KEYS, Limits, limits_from_config

TWO_PI = 2 * math.pi
GEO = CellGeometry()
KIN = UR5e()

# key: (default, lo, lo included, hi, looser direction, Limits attribute reader)
ROWS = {
    "tcp_speed": (0.25, 0.0, False, 1.0, "up", lambda L: L.tcp_speed),
    "tcp_force": (40.0, 0.0, False, 50.0, "up", lambda L: L.tcp_force),
    "force_samples": (3, 1, True, 10, "up", lambda L: L.force_samples),
    "joint_speed_scale": (1.0, 0.0, False, 1.0, "", lambda L: L.v_max[0] / math.pi),
    "joint_acc": (16.0, 0.0, False, 40.0, "up", lambda L: L.a_max[0]),
    # the default is the hardware's range: nothing the config may set is looser
    "joint_min": (-TWO_PI, -TWO_PI, True, None, "", lambda L: L.q_min[0]),
    "joint_max": (TWO_PI, None, True, TWO_PI, "", lambda L: L.q_max[0]),
    "max_joint_step": (0.01, 0.0, False, 0.02, "up", lambda L: L.max_step[0]),
    "tray_margin": (0.002, 0.0, True, 0.05, "down", lambda L: L.keep_out[0].margin),
    "state_timeout": (0.05, 0.004, True, 0.2, "up", lambda L: L.state_timeout),
    "camera_timeout": (0.5, 0.0, False, 2.0, "up", lambda L: L.camera_timeout),
    "max_missed": (10, 0, True, 100, "up", lambda L: L.max_missed),
    "miss_window": (1.0, 0.0, False, 10.0, "down", lambda L: L.miss_window),
    "watchdog_hz": (10.0, 2.0, True, 125.0, "down", lambda L: L.watchdog_hz),
}
SPECIAL = {"workspace", "keep_out", "check_links"}


def _lim(doc):
    return limits_from_config(doc, GEO, KIN, "cell.yaml: ")


def _refused(doc, key, bound):
    with pytest.raises(ConfigError) as e:
        _lim(doc)
    msg = str(e.value)
    assert "\n" not in msg and f"limits.{key}" in msg and f"{bound:g}" in msg and "fix:" in msg, msg
    return msg


def test_the_table_names_every_key_the_code_reads():
    assert set(ROWS) | SPECIAL == KEYS
    import safety.limits as sl
    for key in KEYS:
        assert f"    {key}" in sl.__doc__ or f"{key}/" in sl.__doc__ or f"/{key}" in sl.__doc__, key
    assert {s.key for s in sl.TABLE} == KEYS


@pytest.mark.parametrize("key", sorted(ROWS))
def test_each_key_default_bounds_and_warning(key):
    default, lo, lo_in, hi, looser, read = ROWS[key]
    integer = isinstance(default, int)
    assert read(_lim({})) == pytest.approx(default)
    assert _lim({}).loosened == ()
    step = 1 if integer else None
    if hi is not None:
        assert read(_lim({key: hi})) == pytest.approx(hi)                   # the bound itself is allowed
        beyond = hi + (step or max(1e-6, 1e-3 * abs(hi)))
        _refused({key: beyond}, key, hi)
    if lo is not None:
        if lo_in:
            assert read(_lim({key: lo})) == pytest.approx(lo)
            _refused({key: lo - (step or max(1e-6, 1e-3 * abs(lo)))}, key, lo)
        else:
            _refused({key: lo}, key, lo)
    if looser:
        far = hi if looser == "up" else (lo if lo_in else (lo + default) / 2)
        warned = _lim({key: far}).loosened
        assert len(warned) == 1 and f"limits.{key}" in warned[0] and "looser" in warned[0], warned
        tight = default * 0.5 if looser == "up" else default * 1.5
        if key == "max_missed":
            tight = 5
        if key == "force_samples":
            tight = 2
        assert _lim({key: tight}).loosened == (), key
    else:
        inside = (lo + hi) / 2 if lo is not None and hi is not None else (3.0 if key == "joint_max" else -3.0)
        assert _lim({key: inside}).loosened == ()


def test_vector_keys_check_every_joint():
    msg = _refused({"joint_acc": [10, 10, 10, 10, 10, 41]}, "joint_acc", 40)
    assert "[5]" in msg and "ur_rtde" in msg
    _refused({"joint_max": [TWO_PI] * 5 + [7.0]}, "joint_max", TWO_PI)
    _refused({"max_joint_step": [0.01] * 5 + [0.03]}, "max_joint_step", 0.02)
    assert len(_lim({"joint_acc": [10, 10, 10, 10, 10, 20]}).loosened) == 1


def test_the_hardware_bounds_are_named():
    assert "TCP speed" in _refused({"tcp_speed": 1.01}, "tcp_speed", 1.0)
    assert "F/T sensor" in _refused({"tcp_force": 51}, "tcp_force", 50)
    assert "joint range" in _refused({"joint_min": -6.3}, "joint_min", -TWO_PI)
    assert "reach" in str(pytest.raises(ConfigError, _lim, {"workspace": [-0.9, -0.8, 0, 0.8, 0.8, 0.9]}).value)


def test_workspace_within_reach_and_a_larger_box_is_warned():
    for bad in ([-0.86, -0.8, 0, 0.8, 0.8, 0.9], [-0.8, -0.8, -0.01, 0.8, 0.8, 0.9], [-0.8, -0.8, 0, 0.8, 0.8, 1.01]):
        with pytest.raises(ConfigError, match=r"limits\.workspace"):
            _lim({"workspace": bad})
    assert _lim({"workspace": [-0.5, -0.5, 0.0, 0.5, 0.5, 0.5]}).loosened == ()
    (w,) = _lim({"workspace": [-0.85, -0.8, 0.0, 0.8, 0.8, 1.0]}).loosened
    assert "limits.workspace" in w


def test_keep_out_adds_to_the_tray_plane_never_replaces_it():
    tray = _lim({}).keep_out
    assert len(tray) == 1 and tray[0].point[2] == pytest.approx(GEO.base_T_tray[2])
    assert len(_lim({"keep_out": []}).keep_out) == 1                         # [] does not remove it
    lim = _lim({"keep_out": [{"point": [0, 0, 0.5], "normal": [0, 0, -1], "margin": 0.0}]})
    assert len(lim.keep_out) == 2 and lim.keep_out[0].point[2] == pytest.approx(GEO.base_T_tray[2])
    # the tray plane keeps its margin, and a point below the tray is still refused by it
    below = np.array([GEO.base_T_tray[0], GEO.base_T_tray[1], GEO.base_T_tray[2] - 0.01])
    assert "keep-out plane 0" in lim.tcp_position_violation(below)


def test_limits_carry_watchdog_hz_for_the_control_child():
    assert Limits().watchdog_hz == 10.0 and _lim({"watchdog_hz": 50}).watchdog_hz == 50.0


# --- the config's rules (cell.config) -------------------------------------------------------
def _cfg(tmp_path, body: str, base: str = "cell.yaml"):
    from cell.config import ROOT, load_config
    p = tmp_path / "c.yaml"
    p.write_text(f"base: {ROOT / 'config' / base}\n{body}")
    return lambda **kw: load_config(p, **kw)


def _cli_one_line(capsys, argv) -> str:
    from cell.cli import main
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("body,key", [
    ("limits: {check_links: false}\n", "limits.check_links"),
    ("limits: {max_missed: 5}\n", "limits.max_missed"),
    ("limits: {miss_window: 2.0}\n", "limits.miss_window"),
    ("limits: {tcp_force: 80}\n", "limits.tcp_force"),
    ("limits: {watchdog_hz: 20}\ncontrol: {watchdog_hz: 10}\n", "limits.watchdog_hz"),
])
def test_a_real_robot_refuses_what_it_would_ignore_or_lose(tmp_path, capsys, body, key):
    from cell.config import ROOT
    p = tmp_path / "c.yaml"
    p.write_text(f"base: {ROOT / 'config' / 'cell.yaml'}\n{body}")
    err = _cli_one_line(capsys, ["run", str(ROOT / "config" / "jobs" / "default.yaml"), "--config", str(p)])
    assert key in err and "fix:" in err


def test_a_dry_run_may_set_them(tmp_path):
    cfg = _cfg(tmp_path, "limits: {check_links: false, max_missed: 5, miss_window: 2.0}\n", "mock.yaml")(
        dry_run=True)
    lim = limits_from_config(cfg.limits, GEO, KIN)
    assert not lim.check_links and lim.max_missed == 5


def test_watchdog_hz_in_either_section_reaches_the_limits(tmp_path):
    cfg = _cfg(tmp_path, "limits: {watchdog_hz: 25}\n", "mock.yaml")(dry_run=True)
    assert cfg.control.watchdog_hz == 25.0 and limits_from_config(cfg.limits).watchdog_hz == 25.0
    cfg = _cfg(tmp_path, "control: {watchdog_hz: 40}\n", "mock.yaml")(dry_run=True)
    assert limits_from_config(cfg.limits).watchdog_hz == 40.0


def test_state_timeout_is_the_real_cells_stale_limit(tmp_path, monkeypatch):
    import drivers.control_process as cp
    from cell.build import WIRE_STALE_CYCLES, wire_robot
    made = {}

    class Fake:
        def __init__(self, robot_cfg, limits_cfg, **kw):
            made.update(kw, limits=limits_cfg)
    monkeypatch.setattr(cp, "ControlProcess", Fake)
    cfg = _cfg(tmp_path, "limits: {state_timeout: 0.08}\n")()
    wire_robot(cfg, KIN, geometry=GEO, simulated=False)
    assert made["stale_limit"] == 40 and made["limits"]["watchdog_hz"] == 10.0     # 0.08 s at 500 Hz
    wire_robot(cfg, KIN, geometry=GEO, simulated=True)
    assert made["stale_limit"] == WIRE_STALE_CYCLES


@pytest.mark.parametrize("part", ["camera", "gripper"])
def test_a_real_robot_with_mock_peripherals_is_refused_outside_dry_runs(tmp_path, capsys, part):
    from cell.config import ROOT
    p = tmp_path / "c.yaml"
    p.write_text(f"base: {ROOT / 'config' / 'cell.yaml'}\n{part}: {{type: mock}}\n")
    err = _cli_one_line(capsys, ["run", str(ROOT / "config" / "jobs" / "default.yaml"), "--config", str(p)])
    assert f"{part}.type" in err and "dry run" in err
    # and build_parts refuses it for any caller that did not go through load_config
    from cell.build import build_parts
    from cell.config import config_from_dict
    from cell.config import _resolve_doc
    from planning.job import load_job
    cfg = config_from_dict(_resolve_doc(p), str(p), ROOT)
    with pytest.raises(ConfigError, match=f"{part}.type"):
        build_parts(load_job(ROOT / "config" / "jobs" / "default.yaml"), cfg, realtime=True)


def test_a_loosened_value_is_printed_at_start_and_recorded(tmp_path, capsys):
    from _cell_util import JOBS, write_config

    from cell.build import build_parts
    from cell.config import load_config
    from planning.job import load_job
    cfg = load_config(write_config(tmp_path, limits={"tcp_speed": 0.4, "tray_margin": 0.001}), dry_run=True)
    parts = build_parts(load_job(JOBS / "default.yaml"), cfg)
    try:
        rec = parts.provenance["limits_loosened"]
    finally:
        parts.close()
    err = capsys.readouterr().err
    assert len(rec) == 2 and any("limits.tcp_speed" in r for r in rec) and any("limits.tray_margin" in r for r in rec)
    for r in rec:
        assert f"warning: {r}" in err
