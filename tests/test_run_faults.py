"""Fault injection on the dry-run cell: each fault ends in the right state with its reason recorded,
and the arm is at rest afterwards. Real parts throughout (planner, mock drivers, gate, monitors,
simulated strip, perception without learned models)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from _cell_util import JOBS, after_placing, make_run, write_config

from cell.session import has_footer, read_session
from cell.supervisor import Event, State

JOB = JOBS / "default.yaml"


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    return write_config(tmp_path_factory.mktemp("cfg"))


def _at_rest(run) -> bool:
    q = run.p.robot.true_q
    run.clock.sleep_until(run.clock.now() + 0.05)
    return float(np.max(np.abs(run.p.robot.true_q - q))) < 1e-4


def _fault_of(res):
    last = res.transitions[-1]
    return last.event, last.cause


def test_protective_stop_faults_with_reason(cfg):
    run, parts, _ = make_run(JOB, cfg, faults=[(after_placing(0.4), lambda: parts.robot.inject("protective_stop"),
                                                "protective stop")])
    res = run.run()
    assert res.state is State.FAULT
    ev, cause = _fault_of(res)
    assert ev is Event.SAFETY_TRIP and "protective stop" in cause and "arm at rest" in cause
    assert _at_rest(run)


def test_link_loss_faults_with_reason(cfg):
    run, parts, _ = make_run(JOB, cfg, faults=[(after_placing(0.4), lambda: parts.robot.inject("link_loss"),
                                                "link loss")])
    res = run.run()
    assert res.state is State.FAULT
    ev, cause = _fault_of(res)
    assert ev is Event.LINK_LOST and "link" in cause.lower()
    assert "rest not confirmed" in cause            # no state over a lost link
    run.clock.sleep_until(run.clock.now() + 0.3)    # the controller's watchdog (0.1 s) stops the arm
    assert _at_rest(run)
    assert parts.robot.arm.reason and "watchdog" in parts.robot.arm.reason


def test_camera_dropout_faults_with_reason(cfg):
    run, parts, _ = make_run(JOB, cfg, faults=[(after_placing(0.4), lambda: parts.camera.inject("dropout", 5.0),
                                                "camera dropout")])
    res = run.run()
    assert res.state is State.FAULT
    ev, cause = _fault_of(res)
    assert ev is Event.LINK_LOST and "camera" in cause
    assert _at_rest(run)


def test_frozen_frames_fault_with_reason(cfg):
    run, parts, _ = make_run(JOB, cfg, faults=[(after_placing(0.4), lambda: parts.camera.inject("frozen", 10.0),
                                                "frozen frames")])
    res = run.run()
    assert res.state is State.FAULT
    ev, cause = _fault_of(res)
    assert ev is Event.LINK_LOST and "frozen" in cause
    assert _at_rest(run)


class NaNOnce:
    """Real perception, except that chosen frames come back as a network NaN would leave them."""

    def __init__(self, inner, bad):
        self.inner, self.bad, self.calls = inner, bad, 0

    def process(self, frame, node, job):
        est = self.inner.process(frame, node, job)
        self.calls += 1
        if self.bad(self.calls):
            est.errors = {k: math.nan for k in est.errors}
            est.shape = np.full_like(np.asarray(est.shape, float), np.nan)
        return est


def test_single_perception_nan_is_rejected_and_recorded(cfg, tmp_path):
    run, parts, session = make_run(JOB, cfg, tmp_path / "nan.mcap",
                                   perception_wrap=lambda p: NaNOnce(p, lambda n: n == 8),
                                   faults=[(after_placing(1.5), lambda: run.request_stop("test over"), "stop")])
    res = run.run()
    session.close()
    assert res.state is State.ABORT and "test over" in res.reason    # the NaN did not end the run
    events = [m for _, m in read_session(tmp_path / "nan.mcap").topic("/cell/events")]
    rejected = [e for e in events if e["kind"] == "estimate_rejected"]
    assert any("not finite" in e["reason"] for e in rejected)
    nan_dec = [d for d in run.closed.decisions if d.verdict.value == "unusable" and "not finite" in d.reason]
    assert nan_dec and all(d.run == 0 or d.run < run.closed.params.n_frames for d in nan_dec)


def test_persistent_perception_nan_faults(cfg):
    run, parts, _ = make_run(JOB, cfg, perception_wrap=lambda p: NaNOnce(p, lambda n: n > 3))
    res = run.run()
    assert res.state is State.FAULT
    ev, cause = _fault_of(res)
    assert "no usable estimate" in cause and "not finite" in cause


def test_operator_stop_rests_the_arm_and_closes_a_valid_session(cfg, tmp_path):
    path = tmp_path / "stop.mcap"
    run, parts, session = make_run(JOB, cfg, path,
                                   faults=[(after_placing(0.6), lambda: run.request_stop("operator stop (Ctrl-C)"),
                                            "ctrl-c")])
    res = run.run()
    session.close()
    assert res.state is State.ABORT and "operator stop" in res.reason and "at rest" in res.reason
    assert has_footer(path)
    st = read_session(path).topic("/robot/state")
    assert st and max(abs(v) for v in st[-1][1]["dq"]) < 0.01
    assert _at_rest(run)


def test_cli_sigint_leaves_a_valid_session_and_a_resting_robot(cfg, tmp_path):
    """`dlo-cell run --dry-run` interrupted by SIGINT mid-placement: exit 130, a valid session
    file whose last robot state is at rest, and ABORT with the reason recorded."""
    import signal
    import subprocess
    import sys
    import time

    from _cell_util import ROOT
    log = tmp_path / "sigint.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "run", str(JOB), "--dry-run", "--config", str(cfg),
                             "--log", str(log), "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        placing_seen = False
        while time.monotonic() < deadline and proc.poll() is None and not placing_seen:
            time.sleep(0.5)
            if log.exists():
                try:
                    ev = read_session(log).topic("/cell/events")
                except Exception:
                    continue
                placing_seen = any(m.get("dst") == "TIP_ROLL" for _, m in ev if m)
        assert placing_seen, "the run never reached TIP_ROLL"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "ABORT" in out and "operator stop" in out
    assert has_footer(log)
    d = read_session(log)
    assert d.complete
    trans = [m for _, m in d.topic("/cell/events") if m["kind"] == "transition"]
    assert trans[-1]["dst"] == "ABORT" and "operator stop" in trans[-1]["cause"] and "at rest" in trans[-1]["cause"]
    assert max(abs(v) for v in d.topic("/robot/state")[-1][1]["dq"]) < 1e-2
