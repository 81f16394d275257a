"""Fault injection: each fault of the mock robot, streamed by the control loop; the arm comes to rest
and the reason is reported."""
import numpy as np
import pytest

from drivers.clock import SimClock
from drivers.control_loop import ControlLoop
from drivers.mock_robot import STEP, ArmParams, MockRobot
from drivers.robot import Fault, RobotMode, RuntimeState, SafetyBit, SafetyMode
from planning.motion import JointStreamer


def moving_cell(seed=0):
    """A mock robot moving fast toward a far target under the 500 Hz loop (lock-step)."""
    clock = SimClock()
    robot = MockRobot(clock, params=ArmParams(noise_q=0.0), seed=seed)
    robot.connect()
    loop = ControlLoop(robot, JointStreamer(dt=STEP, v_max=np.full(6, 1.0), a_max=np.full(6, 4.0)), clock)
    loop.sync_from_robot()
    loop.set_target(robot.true_q + np.array([1.2, -0.6, 0.8, 0.5, 0.5, 0.5]))
    loop.run_for(0.4)
    assert np.abs(robot.arm.dq).max() > 0.5, "the arm must be moving when the fault hits"
    assert not loop.fault
    return clock, robot, loop


def comes_to_rest(robot, clock, within=1.0):
    t_end = clock.now() + within
    while clock.now() < t_end:
        clock.advance(STEP)
        robot._sync()
        if robot.arm.at_rest():
            return True
    return False


@pytest.mark.parametrize("fault, mode, bit, words", [
    (Fault.PROTECTIVE_STOP, SafetyMode.PROTECTIVE_STOP, SafetyBit.PROTECTIVE_STOPPED, "protective stop"),
    (Fault.EMERGENCY_STOP, SafetyMode.ROBOT_EMERGENCY_STOP, SafetyBit.EMERGENCY_STOPPED, "emergency stop"),
])
def test_safety_stops_halt_the_arm_and_say_why(fault, mode, bit, words):
    clock, robot, loop = moving_cell()
    robot.inject(fault)
    loop.run_for(0.05)
    st = robot.state()
    assert st.safety_mode == mode and st.safety_status_bits & bit
    assert st.runtime_state == RuntimeState.STOPPED and not st.can_move
    assert words in loop.fault and words in st.reason
    if fault is Fault.EMERGENCY_STOP:
        assert st.robot_mode == RobotMode.POWER_OFF
    assert comes_to_rest(robot, clock, 0.5)
    # Commands are ignored while stopped: the arm stays where it came to rest.
    q = robot.true_q
    robot.servo_j(q + 0.3, STEP, 0.1, 300)
    clock.advance(0.2)
    assert np.allclose(robot.true_q, q)
    # The operator's reset lets it move again.
    assert robot.reset()
    loop.clear_fault()
    assert robot.state().can_move and not loop.fault


def test_link_loss_raises_connection_error_and_the_arm_settles_on_its_last_target():
    clock, robot, loop = moving_cell()
    robot.inject(Fault.LINK_LOSS, duration=0.5)
    with pytest.raises(ConnectionError, match="link lost"):
        robot.state()
    loop.run_for(0.02)
    assert "link lost" in loop.fault
    assert not robot.connected
    assert comes_to_rest(robot, clock, 1.5)     # the controller servos to the last target, then holds
    clock.advance(0.5)
    assert robot.reconnect()
    assert robot.state().connected


def test_link_loss_with_the_watchdog_halts_the_program():
    clock, robot, loop = moving_cell()
    robot.set_watchdog(50.0)                     # kick at least every 20 ms
    loop.kick = True
    loop.run_for(0.1)
    assert robot.state().can_move                # kicked every cycle: no trip
    robot.inject(Fault.LINK_LOSS)                # nobody can kick any more
    clock.advance(0.05)
    robot._sync()
    assert robot.arm.runtime_state == RuntimeState.STOPPED
    assert robot.arm.reason == "watchdog timeout"
    assert comes_to_rest(robot, clock, 0.5)


def test_watchdog_without_kicks_stops_the_arm():
    clock, robot, loop = moving_cell()
    robot.set_watchdog(100.0)
    loop.run_for(0.05)                           # the loop does not kick (kick_watchdog=False)
    assert "watchdog timeout" in loop.fault
    assert comes_to_rest(robot, clock, 0.5)


def test_frozen_state_stream_is_seen_by_the_loop_and_a_stop_brings_the_arm_to_rest():
    clock, robot, loop = moving_cell()
    robot.inject(Fault.FROZEN_STATE, duration=1.0)
    t_frozen = robot.state().t
    loop.run_for(0.06)
    st = robot.state()
    assert st.t == t_frozen                      # the timestamp stopped advancing
    assert clock.now() - st.t >= 0.05
    assert loop.stale_cycles == loop.stale_limit == 25   # 50 ms of identical timestamps
    assert "state stream frozen" in loop.fault   # the loop stops streaming and stops the arm
    assert comes_to_rest(robot, clock, 1.0)


def test_a_loop_that_overruns_still_stops_after_the_stale_limits_time_not_its_tick_count():
    """A loaded host: each cycle takes 3 periods (the real-time loop skips the missed ones). The
    frozen stream must stop the arm after stale_limit periods of time (50 ms), not after
    stale_limit ticks (150 ms): CI once streamed blind through a 0.5 s gap this way."""
    clock, robot, loop = moving_cell()
    robot.inject(Fault.FROZEN_STATE, duration=1.0)
    t0 = clock.now()
    ticks = 0
    while not loop.fault and clock.now() - t0 < 0.2:
        clock.advance(3 * STEP)
        loop.tick()
        ticks += 1
    assert "state stream frozen" in loop.fault
    assert abs(clock.now() - t0 - 0.05) <= 3 * STEP + 1e-9, clock.now() - t0    # within one slow cycle
    assert ticks < loop.stale_limit // 2
    assert comes_to_rest(robot, clock, 1.0)


def test_latency_spike_delays_states_and_commands():
    clock, robot, loop = moving_cell()
    robot.inject(Fault.LATENCY_SPIKE, delay=0.04, duration=0.3)
    loop.run_for(0.1)
    st = robot.state()
    assert clock.now() - st.t == pytest.approx(0.04, abs=2 * STEP)
    assert not loop.fault                        # late but alive: the freshness monitor decides
    robot.servo_stop(20.0)                       # a stop sent during the spike arrives 40 ms late
    clock.advance(0.03)
    robot._sync()
    assert np.abs(robot.arm.dq).max() > 0.3
    assert comes_to_rest(robot, clock, 1.0)
    assert loop.stale_cycles == 0


def test_ik_failure_stops_the_program_with_the_reason():
    clock, robot, loop = moving_cell()
    with pytest.raises(Exception, match="inverse kinematics"):
        robot.servo_l([3.0, 3.0, 3.0, 0, 0, 0], STEP, 0.1, 300)
    loop.run_for(0.02)
    assert "inverse kinematics" in loop.fault
    assert comes_to_rest(robot, clock, 1.0)


def test_a_command_that_raises_stops_streaming_and_stops_the_arm():
    clock, robot, loop = moving_cell()

    class Tripping:
        """A gated robot whose gate trips on the next command."""
        def __getattr__(self, name):
            return getattr(robot, name)

        def servo_j(self, *a):
            raise RuntimeError("SafetyTrip: tcp speed 0.31 m/s > 0.25 m/s")

    loop.robot = Tripping()
    loop.run_for(0.02)
    assert "tcp speed" in loop.fault
    assert robot.arm.mode == "stop"
    assert comes_to_rest(robot, clock, 1.0)


def test_a_refused_servo_is_reported_by_the_stop_the_state_shows_a_moment_later():
    """The controller halts the script a cycle before the state stream shows the safety mode:
    the loop waits (only after the refusal, up to refusal_grace) and reports the stop itself."""
    import time

    from drivers.clock import WallClock
    from drivers.robot import RobotError
    clock = WallClock()
    robot = MockRobot(clock, params=ArmParams(noise_q=0.0))
    robot.connect()

    class Racing:
        """servoJ refused at once; the protective stop shows in the state 3 ms later."""
        def __init__(self):
            self.t_stop = None

        def __getattr__(self, name):
            return getattr(robot, name)

        def servo_j(self, *a):
            if self.t_stop is None:
                self.t_stop = time.monotonic() + 0.003
                raise RobotError("servo_j: refused by the controller (is the control script running?)")

        def state(self):
            if self.t_stop is not None and time.monotonic() >= self.t_stop and robot.state().can_move:
                robot.inject(Fault.PROTECTIVE_STOP)
            return robot.state()

    loop = ControlLoop(Racing(), JointStreamer(dt=STEP, v_max=np.full(6, 1.0), a_max=np.full(6, 4.0)), clock)
    loop.sync_from_robot()
    loop.set_target(robot.true_q + 0.1)
    assert not loop.tick()
    assert loop.fault.startswith("protective stop") and "refused" not in loop.fault
    # Without a stop showing within the grace, the refusal itself is the reason.
    loop2 = ControlLoop(Racing(), JointStreamer(dt=STEP), clock, refusal_grace=0.0)
    robot.reset()
    loop2.sync_from_robot()
    assert not loop2.tick()
    assert "refused" in loop2.fault


def test_a_collision_force_trips_the_loops_check_within_its_samples_latches_the_gate_and_stops_hard():
    """The 500 Hz force check of the control loop (as the ControlProcess child runs it): the measured
    wrench over limits.tcp_force for force_samples consecutive cycles trips in that cycle, latches the
    gate and stops the arm with the collision deceleration; noise spikes shorter than that do not."""
    from planning.ur5e import UR5e
    from safety.gate import GatedRobot, SafetyGate, SafetyTrip
    from safety.limits import limits_from_config
    from safety.monitors import ForceMonitor
    clock = SimClock()
    robot = MockRobot(clock, params=ArmParams(noise_q=0.0, noise_force=0.0), seed=0)
    robot.connect()
    kin = UR5e()
    limits = limits_from_config({"tcp_speed": 1.0}, None, kin)
    gated = GatedRobot(robot, SafetyGate(limits, kin))
    loop = ControlLoop(gated, JointStreamer(dt=STEP, v_max=np.full(6, 0.5), a_max=np.full(6, 2.0)), clock,
                       force_monitor=ForceMonitor(limits.tcp_force, limits.force_samples), force_stop_decel=20.0)
    loop.sync_from_robot()
    loop.set_target(robot.true_q + np.r_[0.8, 0, 0, 0, 0, 0])
    loop.run_for(0.4)
    assert abs(robot.arm.dq[0]) > 0.3 and not loop.fault
    push = {"n": 0}

    def spike(t, tcp):                       # limits.force_samples - 1 cycles over the limit: no trip
        push["n"] += 1
        return np.r_[0.0, 0.0, limits.tcp_force + 20.0 if push["n"] < limits.force_samples else 0.0, 0, 0, 0]
    robot.arm.external_force = spike
    loop.run_for(0.05)
    assert not loop.fault, loop.fault
    t_on = clock.now()
    robot.arm.external_force = lambda t, tcp: np.r_[0.0, 0.0, limits.tcp_force + 20.0, 0, 0, 0]
    loop.run_for(0.1)
    assert loop.fault.startswith("collision: TCP force 60.0 N over 40.0 N"), loop.fault
    # tripped on the force_samples-th cycle that saw it (the state read lags the arm by at most a cycle)
    assert loop.force_trip_at - t_on <= (limits.force_samples + 1) * STEP + 1e-9, loop.force_trip_at - t_on
    assert gated.tripped is not None                                   # latched
    assert robot.arm.decel == pytest.approx(20.0)                      # the collision stop, not the gentle one
    assert comes_to_rest(robot, clock, 0.1)                            # 0.5 rad/s at 20 rad/s^2: 25 ms
    robot.arm.external_force = None
    with pytest.raises(SafetyTrip, match="gate tripped"):
        gated.servo_j(robot.true_q + 0.01)


def test_the_rest_window_after_a_stop_runs_on_the_state_streams_clock():
    """cell.runtime.StreamWindow: a stream that comes late (a delayed link, a child blocked in
    servoStop) still gets the whole window of its own time; a silent one closes it."""
    from cell.runtime import StreamWindow
    # a stream 1.5 s behind the wall clock: still open 4 s after the stop (only 2.5 s of stream time seen)
    w = StreamWindow(3.0, t_stop=100.0)
    for now in np.arange(100.0, 104.0, 0.01):
        assert w.open(now, now - 1.5), f"closed at wall {now - 100:.2f} s with {now - 101.5:.2f} s of stream seen"
    assert not w.open(104.6, 103.1), "open after 3.1 s of stream time past the stop"
    # nothing new for the whole window: closed, whatever the stream's time says
    w = StreamWindow(3.0, t_stop=100.0)
    assert w.open(100.5, 99.0), "closed half a second after the stop"
    assert w.open(103.4, 99.0), "closed before the stream was silent for the window"
    assert not w.open(103.6, 99.0), "open after the stream was silent for 3.1 s"
    # no state at all: the same, and the lag backstop holds against a stream on another clock
    assert not StreamWindow(3.0, t_stop=100.0).open(103.1, None), "open with no state for 3.1 s"
    w = StreamWindow(3.0, t_stop=100.0, max_lag=2.0)
    assert w.open(104.9, 4.9), "closed before the backstop"
    assert not w.open(105.1, 5.1), "a stream 100 s behind kept the window open past limit + max_lag"


def test_the_loops_own_stall_is_not_a_frozen_stream_but_a_frozen_stream_still_stops_one_cycle_later():
    """The whole control process descheduled for 60 ms (a loaded host): the first state read after
    it may predate the driver's receive side catching up. That cycle does not call the stream
    frozen; the next one decides, on a stream that is really frozen and on one that moved on."""
    clock, robot, loop = moving_cell()
    robot.inject(Fault.FROZEN_STATE, duration=0.06)     # what the loop sees on its first read back
    clock.advance(0.06)                                  # the loop did not run for 60 ms
    loop.tick()
    assert not loop.fault, f"the loop's own 60 ms stall was called a frozen stream: {loop.fault}"
    loop.run_for(0.01)                                   # the stream moves on: no fault
    assert not loop.fault, f"a stream that moved on after the loop's stall faulted: {loop.fault}"
    robot.inject(Fault.FROZEN_STATE, duration=1.0)      # really frozen, and the loop stalls too
    clock.advance(0.06)
    loop.tick()
    assert not loop.fault, "the first cycle after the loop's own stall decided"
    clock.advance(STEP)
    loop.tick()
    assert "state stream frozen" in loop.fault, f"a frozen stream was not stopped one cycle later: {loop.fault!r}"
