"""`dlo-cell run --dry-run --wire`: the real ur_rtde driver, in its own control process, against the
loopback controller simulator. A whole placement takes ~90 s (the README quotes one); this test
stops it once stage II has begun: the run must get there with the real driver, having measured
the hanging length at LOAD, end with the arm at rest, and leave a readable session."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cell.session import has_footer, read_session
from planning.frames import pose_to_matrix

ROOT = Path(__file__).resolve().parents[1]
PAST_TRANSPORT = {"TRANSPORT", "TIP_ROLL", "LAY", "RECOVER", "RELEASE", "RETREAT", "DONE"}


def _run_until_past_transport(log: Path, timeout: float = 150.0, mode: str = "--wire") -> tuple[int, str, bool]:
    """Run the CLI; once a state after TRANSPORT shows on the status lines, press Ctrl-C (the run
    then brings the arm to rest and closes the session). Returns (exit code, output, interrupted).
    Stage II comes ~40 s in on a quiet host; a shared one has taken over 90 s (four processes at
    real time on 2 cores), hence the room: the test checks what the run does, not how fast."""
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "run", "config/jobs/default.yaml", "--dry-run",
                             mode, "--yes", "--log", str(log)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    chunks: list[bytes] = []
    reader = threading.Thread(target=lambda: chunks.extend(iter(lambda: proc.stdout.read1(4096), b"")),
                              daemon=True)
    reader.start()
    t_end = time.monotonic() + timeout
    interrupted = False
    try:
        while proc.poll() is None and time.monotonic() < t_end:
            text = b"".join(chunks).decode(errors="replace")
            after = text.split("] TRANSPORT", 1)[1] if "] TRANSPORT" in text else ""
            if not interrupted and re.search(r"\] (TIP_ROLL|LAY|RECOVER|RELEASE)", after):
                proc.send_signal(signal.SIGINT)
                interrupted = True
            time.sleep(0.1)
        rc = proc.wait(timeout=max(1.0, t_end - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(5.0)
    return rc, b"".join(chunks).decode(errors="replace"), interrupted


@pytest.mark.timeout(170)
def test_wire_dry_run_drives_the_simulator_through_transport_and_rests(tmp_path):
    log = tmp_path / "wire.mcap"
    rc, out, interrupted = _run_until_past_transport(log)
    assert rc in ((130,) if interrupted else (0, 1)), out   # never a crash
    assert "Traceback" not in out, out
    assert "UR simulator on" in out                  # the loopback controller was started

    assert has_footer(log)
    d = read_session(log)
    assert d.complete, d.problem
    assert d.provenance["wire"] is True
    # LOAD measured the hanging length through the vision process (real time: it once could not)
    lengths = [m for _, m in d.topic("/cell/events") if m["kind"] == "length_measured"]
    assert lengths and lengths[0]["measured"] is not None, lengths
    assert abs(lengths[0]["measured"] - lengths[0]["planned"]) < 0.01, lengths
    assert not [m for _, m in d.topic("/cell/events") if m["kind"] == "perception_error"]
    events = [m for _, m in d.topic("/cell/events") if m["kind"] == "transition"]
    seen = [m["dst"] for m in events]
    assert "TRANSPORT" in seen, seen
    assert seen[-1] in ("DONE", "FAULT", "ABORT"), seen
    assert events[-1]["cause"], events[-1]           # the end says why (an operator stop: arm at rest)
    if interrupted and seen[-1] == "ABORT":
        assert "at rest" in events[-1]["cause"] and "NOT at rest" not in events[-1]["cause"]
    # the arm moved (the states came from the simulator through the driver) and ended at rest
    states = d.topic("/robot/state")
    assert len(states) > 50
    q = np.array([m["q"] for _, m in states])
    assert np.ptp(q, axis=0).max() > 0.05
    assert max(abs(v) for v in states[-1][1]["dq"]) < 1e-2
    # the simulator's TCP is the planner's: its reported pose is the kinematics' TCP of its joints
    from planning.frames import GripperGeometry
    from planning.ur5e import UR5e, flange_T_tcp_for
    kin = UR5e(flange_T_tcp_for(GripperGeometry(tcp_depth=float(d.provenance["geometry"]["gripper"]["tcp_depth"]))))
    _, last = states[-1]
    T_sim = pose_to_matrix(last["tcp_pose"])
    T_kin = kin.fk(np.asarray(last["q"]))
    assert np.linalg.norm(T_sim[:3, 3] - T_kin[:3, 3]) < 2e-3
    assert any(s in PAST_TRANSPORT for s in seen)


@pytest.mark.timeout(170)
def test_realtime_dry_run_runs_the_mock_arm_in_the_control_process(tmp_path):
    """--realtime: the wall clock, the mock arm and the 500 Hz loop in the control process (a loop
    thread beside the planner and perception starved on the GIL: "robot state 50 ms old" at HOME)."""
    log = tmp_path / "rt.mcap"
    rc, out, interrupted = _run_until_past_transport(log, mode="--realtime")
    assert interrupted and rc == 130, out
    assert "Traceback" not in out and "UR simulator" not in out, out
    d = read_session(log)
    assert d.complete, d.problem
    assert d.provenance["realtime"] is True and d.provenance["wire"] is False
    ev = [m for _, m in d.topic("/cell/events")]
    lengths = [m for m in ev if m["kind"] == "length_measured"]
    assert lengths and lengths[0]["measured"] is not None, lengths
    seen = [m["dst"] for m in ev if m["kind"] == "transition"]
    assert "TIP_ROLL" in seen and seen[-1] == "ABORT", seen
    states = d.topic("/robot/state")
    assert max(abs(v) for v in states[-1][1]["dq"]) < 1e-2


def test_a_real_robot_never_runs_on_the_lock_step_clock():
    from cell.build import build_parts
    from cell.config import load_config
    from planning.job import load_job
    from planning.validate import ConfigError
    cfg = load_config("config/cell.yaml")
    with pytest.raises(ConfigError, match="wall clock"):
        build_parts(load_job("config/jobs/default.yaml"), cfg)
