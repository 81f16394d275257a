"""Safety on the wall-clock path, on the loopback UR controller (drivers/ursim, ur_rtde 1.6.5's
control-script protocol): the controller's watchdog stops the arm when the control process dies
(SIGKILL) or hangs (SIGSTOP); SIGTERM of the child stops the arm and is a fault in the owner;
SIGINT does not reach the child's loop; the child's 500 Hz force check trips and latches on an
injected collision force; a CLI run whose child is killed ends in a clean FAULT naming it; SIGTERM
of the main process during a dry run closes the session with its footer (exit 143) and the
session replays.

The judge of "stopped" is the simulator's own status (its process): the program's runtime state
and reason, and the simulated arm's joint speeds.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rtde_control")
pytest.importorskip("rtde_receive")

from _wire_util import SIM_KW, wait_until

import drivers.ursim.process as ursim_process
from cell import runtime
from cell.build import WIRE_WATCHDOG_HZ
from drivers.control_process import ControlProcess
from planning.ur5e import UR5e

ROOT = Path(__file__).resolve().parents[1]
HZ = WIRE_WATCHDOG_HZ            # the wire dry run's watchdog (a loaded 2-core host stalls past 100 ms)
REST = 1e-3                      # rad/s
MOVING = 0.2                     # rad/s on joint 0
# wall-clock slack on top of the watchdog period: a starved simulator's clock stalls (its controller
# time is the judge of the watchdog, and is checked tightly: see _watchdog_stop_ctl_time)
SIM_LAG = 2.0
CTL_SLACK = 0.05                 # controller s: status read before the signal, a cycle or two
OPTS = {"priority": None, "lock_memory": False, "start_timeout": 45.0, "v_max": np.full(6, 0.5),
        "a_max": np.full(6, 2.0), "stale_limit": 150}


@pytest.fixture(scope="module")
def sim():
    h = ursim_process.start_simulator(None, noisy=False, **{**SIM_KW, "max_lifetime_s": 240.0})
    yield h
    h.stop()


def _moving(sim, limits=None, hz=HZ) -> ControlProcess:
    """A control process mid-way through a 0.8 rad move of joint 0 (the caller closes it)."""
    sim.inject("reset", q=UR5e.HOME_Q.tolist())
    cp = ControlProcess({"type": "ur_rtde", "host": sim.host}, {"tcp_speed": 1.0, **(limits or {})},
                        watchdog_hz=hz, **OPTS).start()
    assert cp.watchdog_hz == hz
    cp.set_targets(cp.state().q + np.r_[0.8, 0, 0, 0, 0, 0])
    moving = wait_until(lambda: abs(cp.state().dq[0]) > MOVING or bool(cp.fault()), 15.0)
    assert moving and not cp.fault(), f"the arm did not start moving: {cp.fault()!r} {sim.status()['events'][-4:]}"
    return cp


def _watchdog_stop_ctl_time(status: dict) -> float | None:
    """Controller time of the 'program stopped: watchdog timeout' event in a status, if any."""
    for e in status["events"]:
        t, _, text = e.partition(" ")
        if text == "program stopped: watchdog timeout":
            return float(t)
    return None


def _stopped_and_rest(sim, t0: float, timeout: float):
    """(s to the program stopped, s to the arm at rest, last status), from t0, None where not seen."""
    stopped = rest = None
    st = sim.status()
    while time.monotonic() - t0 < timeout:
        st = sim.status()
        now = time.monotonic() - t0
        if stopped is None and st["runtime_state"] != "PLAYING":
            stopped = now
        if rest is None and np.abs(st["dq"]).max() < REST:
            rest = now
        if stopped is not None and rest is not None:
            break
        time.sleep(0.005)
    return stopped, rest, st


@pytest.mark.timeout(90)
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["SIGKILL", "SIGSTOP"])
def test_a_dead_or_hung_child_mid_motion_is_stopped_by_the_controllers_watchdog(sim, sig):
    cp = _moving(sim)
    try:
        before = sim.status()
        assert before["runtime_state"] == "PLAYING", before
        t0 = time.monotonic()
        os.kill(cp.pid, sig)
        limit = 1.0 / HZ + SIM_LAG
        stopped, rest, st = _stopped_and_rest(sim, t0, limit + 2.0)
        assert stopped is not None, f"the controller never stopped the program: {st['events'][-4:]}"
        assert st["reason"] == "watchdog timeout", f"stopped for another reason: {st['reason']!r}"
        assert stopped <= limit, f"program stopped {stopped:.3f} s (wall) after the signal"
        assert rest is not None and rest <= limit, f"arm at rest only after {rest} s (wall)"
        # on the controller's own clock: within the watchdog period of the last kick
        t_ctl = _watchdog_stop_ctl_time(st)
        assert t_ctl is not None, st["events"][-4:]
        assert t_ctl - before["t"] <= 1.0 / HZ + CTL_SLACK, \
            f"stopped {t_ctl - before['t']:.3f} s (controller time) after the signal, watchdog {1 / HZ:.2f} s"
        if sig == signal.SIGKILL:
            assert wait_until(lambda: "control process died (SIGKILL)" in cp.fault(), 5.0), cp.fault()
        else:
            assert wait_until(lambda: cp.fault().startswith("control process hung"), cp.hang_limit + 5.0), cp.fault()
            assert "watchdog stops the program 0.50 s after the last kick" in cp.fault(), cp.fault()
            os.kill(cp.pid, signal.SIGCONT)
    finally:
        cp.close()


@pytest.mark.timeout(90)
def test_sigint_does_not_reach_the_child_and_sigterm_stops_the_arm_then_is_a_fault(sim):
    cp = _moving(sim)
    try:
        os.kill(cp.pid, signal.SIGINT)              # the terminal's Ctrl-C: the owner decides
        time.sleep(0.3)
        assert cp.alive and cp.fault() == "", cp.fault()
        assert abs(cp.state().dq[0]) > MOVING / 2     # still streaming
        t0 = time.monotonic()
        os.kill(cp.pid, signal.SIGTERM)
        assert wait_until(lambda: not cp.alive, 10.0), "the child did not exit on SIGTERM"
        assert cp.exitcode == 128 + signal.SIGTERM, cp.exitcode
        f = cp.fault()
        assert f.startswith("control process exited (exit code 143, SIGTERM)"), f
        assert "stopped by SIGTERM" in f and "servoStop" in f, f
        final = cp.final_state()
        assert final is not None and np.abs(final.dq).max() < REST, final
        _, rest, st = _stopped_and_rest(sim, t0, 3.0)
        assert rest is not None and st["runtime_state"] != "PLAYING", st   # at rest, script stopped
    finally:
        cp.close()


@pytest.mark.timeout(90)
def test_a_collision_force_trips_the_childs_500hz_check_latches_and_stops_the_arm(sim):
    cp = _moving(sim, limits={"tcp_force": 40.0, "force_samples": 3})
    try:
        rep = sim.inject("force", newtons=60.0, duration=0.4)
        assert wait_until(lambda: "collision" in cp.fault(), 3.0), cp.fault()
        assert "TCP force 60.0 N over 40.0 N" in cp.fault(), cp.fault()
        t_trip = cp.force_trip_t()
        assert t_trip is not None and t_trip >= rep["at"]
        _, rest, st = _stopped_and_rest(sim, rep["at"], 3.0)
        assert rest is not None, st
        assert st["runtime_state"] == "PLAYING", st          # a stop, not a program end: resettable
        # latched: a new target does not move the arm until the operator's reset
        time.sleep(0.45)                                      # the injected force is over
        cp.set_targets(cp.state().q + np.r_[-0.3, 0, 0, 0, 0, 0])
        time.sleep(0.3)
        assert np.abs(sim.status()["dq"]).max() < REST and "collision" in cp.fault()
        n = cp.reset_fault()
        assert wait_until(lambda: cp.state().resets_applied >= n, 5.0)
        gen = cp.set_targets(cp.state().q + np.r_[-0.3, 0, 0, 0, 0, 0])
        assert wait_until(lambda: cp.state().targets_applied == gen and abs(cp.state().dq[0]) > 0.05, 10.0), \
            cp.fault()
    finally:
        cp.close()


@pytest.mark.timeout(150)
def test_a_cli_run_whose_control_child_is_killed_ends_in_a_clean_fault_naming_it(tmp_path, capfd, monkeypatch):
    """SIGKILL of the control child as HOME begins (its first command then meets a dead child:
    the path that used to end in ControlProcessError/ConnectionError tracebacks)."""
    from cell.cli import main as cli_main
    from cell.session import read_session
    handles = {}
    real_start = ursim_process.start_simulator

    def start(*a, **k):
        handles["sim"] = real_start(*a, **k)
        return handles["sim"]

    orig = runtime.CellRun._on_transition

    def on_transition(self, tr):
        if tr.dst.value == "HOME":
            kids = [p for p in mp.active_children() if p.name == "control-loop"]
            assert len(kids) == 1, kids
            os.kill(kids[0].pid, signal.SIGKILL)
            kids[0].join(5.0)
        orig(self, tr)

    monkeypatch.setattr(ursim_process, "start_simulator", start)
    monkeypatch.setattr(runtime.CellRun, "_on_transition", on_transition)
    log = tmp_path / "killed.mcap"
    rc = cli_main(["run", "config/jobs/default.yaml", "--dry-run", "--wire", "--yes", "--quiet", "--log", str(log)])
    out = capfd.readouterr()
    text = out.out + out.err
    assert rc == 1, text
    assert "Traceback" not in text, text
    d = read_session(log)
    assert d.complete, d.problem
    tr = [m for _, m in d.topic("/cell/events") if m["kind"] == "transition"]
    assert tr[-1]["dst"] == "FAULT", tr[-1]
    cause = tr[-1]["cause"]
    assert "control process died (SIGKILL)" in cause, cause
    assert "rest not confirmed (the controller's watchdog stops the program 0.50 s after the last kick)" in cause, cause
    assert "FAILED (FAULT: control process died (SIGKILL)" in text


@pytest.mark.timeout(150)
def test_sigterm_of_a_dry_run_closes_the_session_with_its_footer_and_it_replays(tmp_path):
    """What timeout(1), systemd and a container stop send: the arm to rest, ABORT, the session
    closed with its footer, exit 143. SIGTERM comes once the run is HOME (the status lines say)."""
    from cell.session import has_footer, read_session
    log = tmp_path / "term.mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "run", "config/jobs/default.yaml", "--dry-run",
                             "--log", str(log)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in proc.stdout:                  # one status line per state change (not a tty)
            lines.append(line)
            if "] HOME" in line:
                proc.send_signal(signal.SIGTERM)
                break
        assert any("] HOME" in x for x in lines), "".join(lines)
        out = "".join(lines) + proc.communicate(timeout=60)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, out
    assert "Traceback" not in out, out
    assert has_footer(log), out
    d = read_session(log)
    assert d.complete, d.problem
    tr = [m for _, m in d.topic("/cell/events") if m["kind"] == "transition"]
    assert tr[-1]["dst"] == "ABORT" and "stopped by SIGTERM" in tr[-1]["cause"], tr[-1]
    assert "at rest" in tr[-1]["cause"] and "NOT at rest" not in tr[-1]["cause"], tr[-1]
    from cell.cli import main as cli_main
    assert cli_main(["replay", str(log)]) == 0          # in this process: the suite has its modules loaded
