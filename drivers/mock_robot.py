"""A UR5e that runs in-process: ``SimArm`` (the controller's arm model) and ``MockRobot`` (the driver).

``SimArm`` is the controller side: joint state, servoJ tracking, stops, safety
modes, the watchdog. It owns no clock: its owner calls ``step(dt)``. The wire
simulator (drivers/ursim) drives the same object from its own process; the
in-process ``MockRobot`` drives it lazily in 2 ms steps up to ``clock.now()``
whenever it is read or commanded, and adds what lies between the controller and
the host: the link (loss raises ConnectionError, like ur_rtde), latency and a
frozen state stream.

servoJ tracking model (an approximation of the UR controller, documented so the
numbers can be tuned against a real arm): the commanded target passes a
first-order filter whose time constant is the lookahead time (the controller's
smoothing lag), then a proportional tracker with bandwidth ``gain * gain_scale``
(1/s) plus the filter's velocity as feed-forward; the result is limited per
joint to the arm's speed and acceleration. So a larger lookahead lags more and
a larger gain tracks stiffer, as on the real controller. servoJ's ``time`` argument
(the command's intended duration) is accepted but the model tracks continuously.
"""
from __future__ import annotations

import collections
import functools
import threading
from dataclasses import dataclass, field

import numpy as np

from drivers.clock import Clock
from drivers.robot import (
    Fault,
    RobotError,
    RobotMode,
    RobotState,
    RuntimeState,
    SafetyBit,
    SafetyMode,
    as_joint_vector,
    check_servo_args,
    describe_stop,
)

STEP = 0.002   # s, the controller's cycle on e-Series


def _locked(fn):
    """One caller at a time drives the arm (the loop thread and a monitor may both read state)."""
    @functools.wraps(fn)
    def wrapper(self, *a, **kw):
        with self._lock:
            return fn(self, *a, **kw)
    return wrapper


@dataclass
class ArmParams:
    """Controller-side limits and sensor model. Defaults: UR5e (180 deg/s, +/-360 deg)."""

    q_min: np.ndarray = field(default_factory=lambda: np.full(6, -2 * np.pi))
    q_max: np.ndarray = field(default_factory=lambda: np.full(6, 2 * np.pi))
    v_max: np.ndarray = field(default_factory=lambda: np.full(6, np.pi))
    # The controller's own joint acceleration limit (rad/s^2), above what the streamer asks for,
    # so tracking is shaped by the lag, not by saturation, in normal use.
    a_max: np.ndarray = field(default_factory=lambda: np.full(6, 25.0))
    gain_scale: float = 0.2          # tracker bandwidth per unit servo gain (1/s): gain 300 -> 60/s
    stop_decel: float = 20.0         # rad/s^2, deceleration of safety stops (protective, e-stop, watchdog)
    noise_q: float = 2e-5            # rad, std of the encoder reading
    noise_force: float = 1.0         # N, std of the TCP force reading (the UR5e F/T noise is about this)
    noise_torque: float = 0.05       # N m
    floor_z: float | None = None     # m, base z of a rigid plane the TCP may press into (None: no contact)
    floor_stiffness: float = 2.0e4   # N/m


class SimArm:
    """The controller's arm: call ``step(dt)`` to advance it; thread-unsafe by design (one owner)."""

    def __init__(self, kin=None, params: ArmParams | None = None, q0=None, seed: int = 0, t0: float = 0.0):
        if kin is None:
            from planning.ur5e import UR5e
            kin = UR5e()
        self.kin = kin
        self.p = params or ArmParams()
        self.rng = np.random.default_rng(seed)
        self.t = float(t0)
        q0 = getattr(kin, "HOME_Q", np.zeros(6)) if q0 is None else q0
        self.q = as_joint_vector(q0, "q0").copy()
        self.dq = np.zeros(6)
        self.mode = "idle"                  # idle | servo | move | stop
        self.target = self.q.copy()         # servo or move target
        self.q_filt = self.q.copy()         # lookahead-filtered servo target
        self.dq_filt = np.zeros(6)
        self.lookahead = 0.1
        self.gain = 300.0
        self.move_v = 1.05
        self.move_a = 1.4
        self.decel = self.p.stop_decel
        self.safety_mode = SafetyMode.NORMAL
        self.bits = SafetyBit.NORMAL_MODE
        self.runtime_state = RuntimeState.PLAYING
        self.robot_mode = RobotMode.RUNNING
        self.reason = ""
        self.watchdog_period: float | None = None
        self.last_kick = self.t
        self.external_force = None          # optional callable (t, tcp_pose) -> (6,) wrench

    # -- commands (controller side) -----------------------------------------
    def can_move(self) -> bool:
        return (self.safety_mode in (SafetyMode.NORMAL, SafetyMode.REDUCED)
                and self.runtime_state == RuntimeState.PLAYING)

    def command_servo_j(self, q, dt: float = STEP, lookahead: float = 0.1, gain: float = 300.0) -> bool:
        """A servoJ target; ignored (returns False) while the arm may not move, as the controller does."""
        if not self.can_move():
            return False
        q = as_joint_vector(q)
        if self.mode != "servo":
            # Start the filter at the arm so a new servo session does not jump.
            self.q_filt, self.dq_filt = self.q.copy(), self.dq.copy()
        self.mode = "servo"
        self.target = q.copy()
        self.lookahead, self.gain = float(lookahead), float(gain)
        return True

    def command_move_j(self, q, v: float = 1.05, a: float = 1.4) -> bool:
        if not self.can_move():
            return False
        self.mode = "move"
        self.target = as_joint_vector(q).copy()
        self.move_v = min(float(v), float(np.min(self.p.v_max)))
        self.move_a = min(float(a), float(np.min(self.p.a_max)))
        return True

    def command_stop(self, a: float = 10.0) -> None:
        """servoStop / stopJ / stopL: decelerate to rest with ``a`` (rad/s^2, capped by the arm)."""
        self.mode = "stop"
        self.decel = float(np.clip(a, 0.1, np.max(self.p.a_max)))

    def move_done(self, tol: float = 1e-4) -> bool:
        if self.mode == "move":
            return bool(np.max(np.abs(self.target - self.q)) < tol and np.max(np.abs(self.dq)) < 1e-3)
        return self.at_rest()

    def at_rest(self, tol: float = 1e-6) -> bool:
        return bool(np.max(np.abs(self.dq)) <= tol)

    # -- safety ------------------------------------------------------------------
    def _halt(self, reason: str) -> None:
        self.mode = "stop"
        self.decel = self.p.stop_decel
        self.runtime_state = RuntimeState.STOPPED
        self.reason = reason

    def protective_stop(self, reason: str = "protective stop") -> None:
        self.safety_mode = SafetyMode.PROTECTIVE_STOP
        self.bits = SafetyBit.PROTECTIVE_STOPPED | SafetyBit.STOPPED_DUE_TO_SAFETY
        self._halt(reason)

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        self.safety_mode = SafetyMode.ROBOT_EMERGENCY_STOP
        self.bits = (SafetyBit.EMERGENCY_STOPPED | SafetyBit.ROBOT_EMERGENCY_STOPPED
                     | SafetyBit.STOPPED_DUE_TO_SAFETY)
        self._halt(reason)
        self.robot_mode = RobotMode.POWER_OFF    # category 1: brake to rest, then arm power is cut

    def program_fault(self, reason: str) -> None:
        """A runtime error in the control script (IK failure, watchdog): the program stops."""
        self._halt(reason)

    def unlock_protective_stop(self) -> None:
        if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
            self.safety_mode, self.bits = SafetyMode.NORMAL, SafetyBit.NORMAL_MODE

    def release_emergency_stop(self) -> None:
        if self.bits & SafetyBit.EMERGENCY_STOPPED:
            self.safety_mode, self.bits = SafetyMode.NORMAL, SafetyBit.NORMAL_MODE
            self.robot_mode = RobotMode.RUNNING

    def restart_program(self) -> bool:
        """Re-upload / replay the control script (ur_rtde ``reuploadScript``); only in a normal safety mode."""
        if self.safety_mode not in (SafetyMode.NORMAL, SafetyMode.REDUCED):
            return False
        self.runtime_state = RuntimeState.PLAYING
        self.reason = ""
        self.mode = "idle"
        self.watchdog_period = None
        self.target = self.q.copy()
        return True

    def set_watchdog(self, min_frequency: float) -> None:
        if not min_frequency > 0:
            raise ValueError(f"set_watchdog: min_frequency must be > 0, got {min_frequency}")
        self.watchdog_period = 1.0 / float(min_frequency)
        self.last_kick = self.t

    def kick_watchdog(self) -> None:
        self.last_kick = self.t

    # -- dynamics ----------------------------------------------------------------
    def step(self, dt: float = STEP) -> None:
        p = self.p
        if (self.watchdog_period is not None and self.runtime_state == RuntimeState.PLAYING
                and self.t - self.last_kick > self.watchdog_period):
            self.watchdog_period = None
            self.program_fault("watchdog timeout")
        if self.mode == "servo":
            tau = max(self.lookahead, dt)
            dq_f = (self.target - self.q_filt) / tau
            self.q_filt = self.q_filt + dq_f * dt
            self.dq_filt = dq_f
            v_des = self.dq_filt + (self.gain * p.gain_scale) * (self.q_filt - self.q)
            a_lim = p.a_max
        elif self.mode == "move":
            e = self.target - self.q
            # Brake so as to stop at the target: v = sqrt(2 a |e|), capped by the move speed.
            v_des = np.sign(e) * np.minimum(self.move_v, np.sqrt(2.0 * self.move_a * np.abs(e)))
            v_des = np.where(np.abs(e) < 1e-6, 0.0, v_des)
            a_lim = np.full(6, self.move_a)
        elif self.mode == "stop":
            v_des = np.zeros(6)
            a_lim = np.full(6, self.decel)
        else:
            v_des = np.zeros(6)
            a_lim = p.a_max
        dv = np.clip(v_des - self.dq, -a_lim * dt, a_lim * dt)
        dq = np.clip(self.dq + dv, -p.v_max, p.v_max)
        q = self.q + 0.5 * (self.dq + dq) * dt
        if self.mode == "move":
            # Do not overshoot the target on the last step.
            over = np.sign(self.target - self.q) != np.sign(self.target - q)
            q = np.where(over, self.target, q)
            dq = np.where(over, 0.0, dq)
        if np.any(q < p.q_min) or np.any(q > p.q_max):
            q = np.clip(q, p.q_min, p.q_max)
            dq = np.zeros(6)
            self.protective_stop("joint position limit")
        self.q, self.dq = q, dq
        self.t += dt

    # -- sensing -------------------------------------------------------------------
    def sense(self, noisy: bool = True) -> RobotState:
        """The state the controller would publish now (encoder and F/T noise when ``noisy``)."""
        return self.state_at(self.t, self.q, self.dq, noisy)

    def state_at(self, t: float, q: np.ndarray, dq: np.ndarray, noisy: bool = True) -> RobotState:
        p = self.p
        qm = q + self.rng.normal(0.0, p.noise_q, 6) if noisy and p.noise_q > 0 else q.copy()
        tcp = np.asarray(self.kin.fk_pose(q), dtype=float)
        speed = np.asarray(self.kin.tcp_velocity(q, dq), dtype=float)
        force = np.zeros(6)
        if p.floor_z is not None and tcp[2] < p.floor_z:
            force[2] = p.floor_stiffness * (p.floor_z - tcp[2])
        if self.external_force is not None:
            force = force + np.asarray(self.external_force(t, tcp), dtype=float)
        if noisy:
            force[:3] += self.rng.normal(0.0, p.noise_force, 3)
            force[3:] += self.rng.normal(0.0, p.noise_torque, 3)
        reason = self.reason or describe_stop(int(self.safety_mode), int(self.bits), int(self.runtime_state))
        return RobotState(t=t, q=qm, dq=dq.copy(), tcp_pose=tcp, tcp_speed=speed, tcp_force=force,
                          robot_mode=int(self.robot_mode), safety_mode=int(self.safety_mode),
                          safety_status_bits=int(self.bits), runtime_state=int(self.runtime_state),
                          connected=True, reason=reason)


class MockRobot:
    """The ``Robot`` protocol over an in-process ``SimArm`` stepped on the shared clock.

    Faults (``inject``): ``protective_stop``, ``emergency_stop``, ``watchdog`` (the arm side);
    ``link_loss`` (duration or until ``clear``), ``latency_spike`` (delay, duration: states
    arrive ``delay`` old and commands take effect ``delay`` late), ``frozen_state`` (duration:
    the stream repeats its last sample, timestamp included, while the arm moves on).
    ``reset()`` is the operator's recovery: unlock/release, restart the control script.
    """

    def __init__(self, clock: Clock, kin=None, params: ArmParams | None = None, q0=None, seed: int = 0,
                 step: float = STEP, history: float = 1.0):
        self.clock = clock
        self.step_dt = float(step)
        self.arm = SimArm(kin, params, q0, seed, t0=clock.now())
        self.kin = self.arm.kin
        self.connected = False
        self._lost = False                            # the link dropped since the last (re)connect
        self._link_down_until: float | None = None   # inf: until clear()
        self._latency = 0.0
        self._latency_until = -np.inf
        self._frozen_until = -np.inf
        self._frozen: RobotState | None = None
        self._pending: collections.deque = collections.deque()   # (apply_t, fn, args)
        self._hist: collections.deque = collections.deque(maxlen=max(2, int(history / step) + 1))
        self.faults_log: list[tuple[float, str]] = []
        self._lock = threading.RLock()

    # -- plumbing ----------------------------------------------------------------
    def _sync(self) -> None:
        """Advance the arm in controller steps up to now, applying delayed commands on time."""
        now = self.clock.now()
        arm = self.arm
        while arm.t + self.step_dt <= now + 1e-12:
            while self._pending and self._pending[0][0] <= arm.t + 1e-12:
                _, fn, args = self._pending.popleft()
                fn(*args)
            arm.step(self.step_dt)
            self._hist.append((arm.t, arm.q.copy(), arm.dq.copy()))

    def _link_up(self) -> bool:
        if self._link_down_until is None:
            return True
        if self.clock.now() >= self._link_down_until:
            self._link_down_until = None
            return True
        return False

    def _require_link(self, what: str) -> None:
        if not self._link_up():
            raise ConnectionError(f"{what}: RTDE link lost")
        if not self.connected:
            if self._lost:
                raise ConnectionError(f"{what}: RTDE link lost (fix: reconnect())")
            raise ConnectionError(f"{what}: robot not connected (fix: connect() first)")

    def _send(self, fn, *args) -> None:
        """Deliver a command to the controller now, or ``latency`` late during a spike."""
        self._sync()
        if self.clock.now() < self._latency_until and self._latency > 0:
            self._pending.append((self.clock.now() + self._latency, fn, args))
        else:
            fn(*args)

    # -- protocol ----------------------------------------------------------------
    @_locked
    def connect(self) -> None:
        self._sync()
        if not self._link_up():
            raise ConnectionError("connect: controller unreachable (link lost)")
        self.connected, self._lost = True, False

    @_locked
    def disconnect(self) -> None:
        self.connected = False

    @_locked
    def reconnect(self) -> bool:
        if self._link_up():
            self.connected, self._lost = True, False
            return True
        return False

    @_locked
    def state(self) -> RobotState:
        self._require_link("state")
        self._sync()
        now = self.clock.now()
        if now < self._frozen_until and self._frozen is not None:
            return self._frozen
        if now < self._latency_until and self._latency > 0 and self._hist:
            t_old = now - self._latency
            for t, q, dq in reversed(self._hist):
                if t <= t_old + 1e-12:
                    st = self.arm.state_at(t, q, dq)
                    break
            else:
                t, q, dq = self._hist[0]
                st = self.arm.state_at(t, q, dq)
        else:
            st = self.arm.sense()
        self._frozen = st
        return st

    @_locked
    def servo_j(self, q, dt: float = STEP, lookahead: float = 0.1, gain: float = 300.0) -> None:
        check_servo_args(dt, lookahead, gain)
        q = as_joint_vector(q)
        self._require_link("servo_j")
        self._send(self.arm.command_servo_j, q, dt, lookahead, gain)

    @_locked
    def servo_l(self, pose, dt: float = STEP, lookahead: float = 0.1, gain: float = 300.0) -> None:
        """As the controller does it: inverse kinematics near the current target, then servoJ."""
        check_servo_args(dt, lookahead, gain)
        self._require_link("servo_l")
        self._sync()
        seed = self.arm.target if self.arm.mode == "servo" else self.arm.q
        q = self.kin.ik_pose(np.asarray(pose, dtype=float), seed)
        if q is None:
            self.arm.program_fault("servo_l: inverse kinematics failed")
            self.faults_log.append((self.clock.now(), Fault.IK_FAILURE.value))
            raise RobotError(f"servo_l: no inverse kinematics solution for pose {np.round(pose, 4).tolist()}")
        self._send(self.arm.command_servo_j, q, dt, lookahead, gain)

    @_locked
    def servo_stop(self, a: float = 10.0) -> None:
        self._require_link("servo_stop")
        self._send(self.arm.command_stop, a)

    @_locked
    def stop_l(self, a: float = 10.0) -> None:
        # The mock decelerates every joint alike; a tool-space stop differs only in the path shape.
        self._require_link("stop_l")
        self._send(self.arm.command_stop, a * 10.0)

    def move_j(self, q, v: float = 1.05, a: float = 1.4, timeout: float = 60.0) -> None:
        """Blocking joint move (on a SimClock the wait advances simulated time)."""
        q = as_joint_vector(q)
        with self._lock:
            self._require_link("move_j")
            self._sync()
            if not self.arm.command_move_j(q, v, a):
                raise RobotError(f"move_j: refused ({self.arm.reason or 'arm cannot move'})")
        t_end = self.clock.now() + timeout
        while True:
            self.clock.sleep_until(self.clock.now() + self.step_dt)
            with self._lock:
                self._sync()
                if self.arm.move_done():
                    self.arm.mode = "idle"
                    return
                if not self.arm.can_move():
                    raise RobotError(f"move_j: interrupted ({self.arm.reason})")
            if self.clock.now() > t_end:
                raise RobotError(f"move_j: not at the target after {timeout} s")

    @_locked
    def trigger_protective_stop(self) -> None:
        self._require_link("trigger_protective_stop")
        self._sync()
        self.arm.protective_stop("protective stop (requested)")

    @_locked
    def set_watchdog(self, min_frequency: float) -> None:
        self._require_link("set_watchdog")
        self._sync()
        self.arm.set_watchdog(min_frequency)

    @_locked
    def kick_watchdog(self) -> None:
        self._require_link("kick_watchdog")
        self._send(self.arm.kick_watchdog)

    # -- faults and recovery -----------------------------------------------------
    @_locked
    def inject(self, fault, duration: float | None = None, delay: float = 0.05, reason: str | None = None) -> None:
        f = Fault(fault)
        self._sync()
        now = self.clock.now()
        self.faults_log.append((now, f.value))
        until = np.inf if duration is None else now + float(duration)
        if f is Fault.PROTECTIVE_STOP:
            self.arm.protective_stop(reason or "protective stop (injected)")
        elif f is Fault.EMERGENCY_STOP:
            self.arm.emergency_stop(reason or "emergency stop (injected)")
        elif f is Fault.WATCHDOG:
            self.arm.program_fault(reason or "watchdog timeout")
        elif f is Fault.IK_FAILURE:
            self.arm.program_fault(reason or "inverse kinematics failed")
        elif f is Fault.LINK_LOSS:
            self._link_down_until = until
            self._lost = True
            self.connected = False     # ur_rtde needs reconnect() after the link returns
        elif f is Fault.LATENCY_SPIKE:
            self._latency = float(delay)
            self._latency_until = now + (0.5 if duration is None else float(duration))
        elif f is Fault.FROZEN_STATE:
            if self._frozen is None:
                self._frozen = self.arm.sense()
            self._frozen_until = until

    @_locked
    def clear(self, fault=None) -> None:
        """End transport faults (all, or the one named); arm faults need ``reset()``."""
        f = None if fault is None else Fault(fault)
        if f in (None, Fault.LINK_LOSS):
            self._link_down_until = None
        if f in (None, Fault.LATENCY_SPIKE):
            self._latency_until = -np.inf
        if f in (None, Fault.FROZEN_STATE):
            self._frozen_until = -np.inf

    @_locked
    def reset(self) -> bool:
        """Operator recovery: unlock the protective stop, release the e-stop, restart the script."""
        self._sync()
        self.arm.unlock_protective_stop()
        self.arm.release_emergency_stop()
        return self.arm.restart_program()

    @property
    def true_q(self) -> np.ndarray:
        """The arm's joint angles without sensor noise (for tests and the simulated world)."""
        with self._lock:
            self._sync()
            return self.arm.q.copy()
