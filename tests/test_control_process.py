"""The control loop in its own process against the mock robot: waypoints through the shared-memory
mailbox, a stop, a gate trip, stats, a killed child, bad input, clean shutdown."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest
from _wire_util import wait_until as _wait_until

from drivers.control_process import ControlProcess, ControlProcessError, WaypointStreamer, _seq_read
from planning.motion import JointStreamer
from planning.ur5e import UR5e
from planning.validate import ConfigError

SLOW = {"v_max": np.full(6, 0.3), "a_max": np.full(6, 1.0), "priority": None, "lock_memory": False,
        "start_timeout": 45.0}


def wait_until(pred, timeout=10.0, period=0.01):
    return _wait_until(pred, timeout, period)


@pytest.fixture(scope="module")
def cp():
    proc = ControlProcess({"type": "mock", "noise": 0.0}, {}, **SLOW).start()
    yield proc
    proc.close()


@pytest.mark.timeout(60)
def test_waypoints_are_streamed_in_order_and_the_arm_ends_on_the_last(cp):
    assert cp.alive and cp.pid != os.getpid()
    st0 = cp.state()
    assert np.allclose(st0.q, UR5e.HOME_Q, atol=1e-6) and st0.connected and st0.age < 1.0
    q0 = st0.q
    W = np.array([q0 + [0.05, 0, 0, 0, 0, 0], q0 + [0.05, -0.05, 0, 0, 0, 0], q0 + [0, 0, 0.05, 0, 0.05, 0]])
    gen = cp.set_targets(W)
    seen = set()

    def finished():
        st = cp.state()
        seen.add(st.waypoint_index)
        return st.targets_applied == gen and st.done and st.waypoint_index == 2
    assert wait_until(finished, 20.0), cp.fault()
    assert seen >= {1, 2}                                  # it went through the list in order
    assert wait_until(lambda: np.abs(cp.state().q - W[-1]).max() < 1e-3, 3.0)
    assert cp.fault() == ""
    st = cp.state()
    assert st.waypoint_count == 3 and st.cycles > 100
    assert np.allclose(st.tcp_pose[:3], UR5e().fk_pose(st.q)[:3], atol=1e-6)   # the published pose is the arm's
    s = cp.stats()
    assert s.cycles >= st.cycles and np.isfinite(s.p999) and s.p50 <= s.p99 <= s.p999 <= s.max + 1e-12


@pytest.mark.timeout(60)
def test_request_stop_brings_the_arm_to_rest_short_of_the_target(cp):
    q0 = cp.state().q
    far = q0 + np.r_[0.6, 0, 0, 0, 0, 0]
    gen = cp.set_targets(far)
    assert wait_until(lambda: cp.state().targets_applied == gen and abs(cp.state().dq[0]) > 0.1, 10.0)
    cp.request_stop()
    assert wait_until(lambda: cp.state().stops_applied >= 1 and cp.state().done, 10.0)
    assert wait_until(lambda: np.abs(cp.state().dq).max() < 1e-4, 5.0)
    q = cp.state().q
    assert q0[0] + 0.05 < q[0] < far[0] - 0.05
    assert cp.fault() == ""


@pytest.mark.timeout(60)
def test_bad_waypoints_are_refused_in_the_owner(cp):
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        cp.set_targets(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="finite"):
        cp.set_targets([[np.nan] * 6])
    with pytest.raises(ValueError, match="max_waypoints"):
        cp.set_targets(np.zeros((5000, 6)))


@pytest.mark.timeout(60)
def test_a_gate_trip_stops_the_arm_and_the_reason_is_published():
    with ControlProcess({"type": "mock", "noise": 0.0}, {"tcp_speed": 0.02}, **SLOW) as proc:
        q0 = proc.state().q
        proc.set_targets(q0 + np.r_[0.5, 0, 0, 0, 0, 0])      # the base joint swings the TCP > 20 mm/s
        assert wait_until(lambda: proc.fault() != "", 10.0)
        assert "SafetyTrip" in proc.fault() and "speed" in proc.fault()
        assert wait_until(lambda: np.abs(proc.state().dq).max() < 1e-4, 5.0)
        assert proc.alive                                       # faulted, not dead: it still publishes
        n = proc.reset_fault()                                  # the operator's reset
        assert wait_until(lambda: proc.state().resets_applied == n and proc.fault() == "", 5.0), proc.fault()
        q1 = proc.state().q
        gen = proc.set_targets(q1 + np.r_[0, 0, 0, 0, 0, 0.2])  # the last wrist turns the tool in place
        assert wait_until(lambda: proc.state().targets_applied == gen and proc.state().done, 10.0), proc.fault()
        assert proc.fault() == "" and abs(proc.state().q[5] - q1[5] - 0.2) < 0.02
        proc.set_targets(q1 + np.r_[0.5, 0, 0, 0, 0, 0])      # and the gate still trips
        assert wait_until(lambda: proc.fault() != "", 10.0)
    assert "SafetyTrip" in proc.fault()                         # the last words outlive close()
    assert not proc.alive


@pytest.mark.timeout(60)
def test_a_killed_child_is_reported_and_close_is_idempotent():
    proc = ControlProcess({"type": "mock"}, None, **SLOW).start()
    os.kill(proc.pid, signal.SIGKILL)
    assert wait_until(lambda: not proc.alive, 5.0)
    assert proc.fault() == "control process died (SIGKILL)"
    with pytest.raises(ControlProcessError, match="not running"):
        proc.set_targets(np.zeros(6))
    proc.close()
    proc.close()
    assert "died (SIGKILL)" in proc.fault()
    with pytest.raises(ControlProcessError, match="not started"):
        proc.state()


def test_bad_configs_are_config_errors_in_the_owner():
    with pytest.raises(ConfigError, match="robot"):
        ControlProcess({"type": "mock", "colour": 1})
    with pytest.raises(ConfigError, match="limits"):
        ControlProcess({"type": "mock"}, {"tcp_sped": 0.1})
    with pytest.raises(ValueError, match="start_method"):
        ControlProcess({"type": "mock"}, start_method="fork")


def test_seqlock_read_rejects_a_write_in_progress():
    a = np.zeros(8)
    a[1:] = 7.0
    assert np.array_equal(_seq_read(a, 1, 8), np.full(7, 7.0))
    a[0] = 1.0                                              # odd: the writer is mid-write
    assert _seq_read(a, 1, 8, tries=5) is None


def test_waypoint_streamer_visits_each_waypoint_at_rest():
    ws = WaypointStreamer(JointStreamer(dt=0.002, v_max=np.full(6, 1.0), a_max=np.full(6, 4.0)))
    ws.reset(np.zeros(6))
    W = np.array([np.full(6, 0.1), np.full(6, -0.1), np.zeros(6)])
    ws.set_target(W)
    hits, done = [], False
    for _ in range(5000):
        q, dq, _ddq, done = ws.step()
        for i, w in enumerate(W):
            if np.allclose(q, w, atol=1e-9) and np.allclose(dq, 0, atol=1e-9) and (not hits or hits[-1] != i):
                hits.append(i)
        if done:
            break
    assert done and hits == [0, 1, 2] and ws.index == 2
