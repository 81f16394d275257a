"""The 500 Hz loop: lock-step streaming through ruckig to the mock robot, stats, real-time mode, rt helpers."""
import gc
import itertools
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import rt
from drivers.clock import SimClock, WallClock
from drivers.control_loop import ControlLoop, LoopStats
from drivers.mock_robot import STEP, ArmParams, MockRobot
from planning.motion import JointStreamer


def cell(clock=None, noise=0.0):
    clock = clock or SimClock()
    robot = MockRobot(clock, params=ArmParams(noise_q=noise))
    robot.connect()
    streamer = JointStreamer(dt=STEP, v_max=np.full(6, 1.0), a_max=np.full(6, 4.0))
    loop = ControlLoop(robot, streamer, clock)
    loop.sync_from_robot()
    return clock, robot, loop


def test_lock_step_streams_to_the_target_and_the_arm_follows():
    _clock, robot, loop = cell()
    target = robot.true_q + np.array([0.4, -0.3, 0.3, 0.2, -0.2, 0.5])
    loop.set_target(target)
    n = loop.run_for(5.0, until_done=True)
    assert loop.done and not loop.fault
    assert n < 5.0 / STEP
    assert np.allclose(loop.last_command[0], target, atol=1e-9)
    loop.run_for(1.0)                            # holding: the servo lag settles
    assert np.allclose(robot.true_q, target, atol=1e-5)
    s = loop.stats.summary()
    assert s.cycles == loop.stats.n and s.max < 1e-12 and s.over_2x == 0   # simulated time is exact


def test_the_arm_tracks_the_streamed_path_within_the_servo_lag():
    clock, robot, loop = cell()
    target = robot.true_q + 0.5
    loop.set_target(target)
    worst = 0.0
    for _ in range(1500):
        loop.tick()
        clock.advance(STEP)
        worst = max(worst, np.abs(loop.last_command[0] - robot.true_q).max())
    # 1 rad/s through a ~0.1 s lookahead + 1/60 s tracker: the lag stays near v * (tau + 1/k).
    assert 0.02 < worst < 1.0 * (0.1 + 1 / 60) * 1.3


def test_retarget_and_stop_through_the_mailbox():
    _clock, robot, loop = cell()
    q0 = robot.true_q
    loop.set_target(q0 + 1.0)
    loop.run_for(0.5)
    loop.request_stop()
    loop.run_for(3.0, until_done=True)
    assert loop.done
    q_stop = loop.last_command[0].copy()
    assert np.all(q_stop < q0 + 1.0)             # stopped short of the far target
    loop.run_for(0.5)
    assert np.allclose(loop.last_command[0], q_stop)
    assert np.allclose(robot.true_q, q_stop, atol=1e-4)   # the arm came to rest there


def test_lock_step_runs_are_deterministic():
    def run():
        _clock, robot, loop = cell(noise=1e-4)
        loop.set_target(robot.true_q + 0.3)
        loop.run_for(1.0)
        return robot.state().q
    assert np.array_equal(run(), run())


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-1e-3, 1e-3), min_size=2, max_size=300), st.integers(4, 64))
def test_loop_stats_match_numpy_on_the_ring_window(jitter, size):
    period = 0.002
    s = LoopStats(period, size)
    t, starts = 0.0, []
    for j in jitter:
        t += period + j
        starts.append(t)
        s.record(t, t, t + 1e-5)
    errs = np.diff(starts) - period
    window = np.abs(errs[-(min(len(starts), size) - 1):]) if min(len(starts), size) > 1 else np.zeros(1)
    summ = s.summary()
    assert summ.cycles == len(starts)
    assert summ.max == pytest.approx(np.abs(errs).max(), abs=1e-12)
    assert summ.over_2x == int(np.sum(np.diff(starts) > 2 * period))
    if len(starts) >= size + 1:
        assert summ.p50 == pytest.approx(np.percentile(window[-(size - 1):], 50), abs=1e-12)


def test_sleep_until_sleeps_then_spins():
    t = [0.0]
    slept = []

    def now():
        t[0] += 1e-5                 # every read costs 10 us
        return t[0]

    def sleep(dt):
        slept.append(dt)
        t[0] += dt
    woke = rt.sleep_until(0.01, spin=0.001, now=now, sleep=sleep)
    assert slept == [pytest.approx(0.01 - 0.001 - 1e-5)]
    assert 0.01 <= woke < 0.01 + 2e-5


def test_enter_and_exit_realtime_restore_the_collector():
    import sys
    was, interval = gc.isenabled(), sys.getswitchinterval()
    st = rt.enter_realtime(priority=None, lock_memory=False, switch_interval=0.0002)
    assert not gc.isenabled() and st.gc_frozen and not st.fifo
    assert sys.getswitchinterval() == pytest.approx(0.0002)
    assert "not requested" in st.describe()
    rt.exit_realtime(st)
    assert gc.isenabled() == was and sys.getswitchinterval() == interval


def test_realtime_thread_on_the_wall_clock():
    clock = WallClock()
    clock, robot, loop = cell(clock)
    loop.set_target(robot.true_q + 0.05)
    stop = threading.Event()
    th = loop.start_thread(stop, priority=None, lock_memory=False)
    t_end = clock.now() + 0.5
    reads = []
    while clock.now() < t_end:              # a monitor reading the robot from another thread
        reads.append(robot.state().t)
        threading.Event().wait(0.01)
    stop.set()
    th.join(timeout=5.0)
    s = loop.stats.summary()
    assert not loop.fault, loop.fault
    # 0.5 s at 500 Hz on a shared 2-core machine: most cycles run; the timing figures are the bench's job.
    assert 150 <= s.cycles + s.missed <= 260
    assert loop.rt_status is not None and gc.isenabled()
    assert robot.arm.mode == "stop"              # servo_stop on exit
    assert all(b >= a for a, b in itertools.pairwise(reads)) and len(reads) > 10


def test_realtime_refuses_a_simulated_clock():
    _clock, _robot, loop = cell()
    with pytest.raises(ValueError, match="wall clock"):
        loop.run_realtime(threading.Event())


def test_through_the_safety_gate_a_too_fast_stream_trips_and_the_arm_comes_to_rest():
    gate_mod = pytest.importorskip("safety.gate")
    limits_mod = pytest.importorskip("safety.limits")
    clock, robot, _ = cell()
    gated = gate_mod.GatedRobot(robot, gate_mod.SafetyGate(limits_mod.Limits(), robot.kin))
    fast = JointStreamer(dt=STEP, v_max=np.full(6, 3.0), a_max=np.full(6, 20.0))
    loop = ControlLoop(gated, fast, clock)
    loop.sync_from_robot()
    loop.set_target(robot.true_q + np.array([1.5, 0, 0, 0, 0, 0]))   # the base joint swings the TCP fast
    loop.run_for(2.0)
    assert loop.fault and "SafetyTrip" in loop.fault
    assert gated.tripped is not None
    speed = np.linalg.norm(robot.state().tcp_speed[:3])
    clock.advance(1.0)
    _ = robot.true_q                                # let the arm catch up with the clock
    assert robot.arm.at_rest() and speed < 1.0
