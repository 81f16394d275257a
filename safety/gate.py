"""The command gate: every motion command is checked against the limits before a driver sees it.

``SafetyGate`` is pure bookkeeping plus checks: it remembers the last two
accepted servo commands so velocity and acceleration are finite differences of
consecutive commands (what the controller will be asked to follow), and
compares the first command after a (re)start with the measured joint state.
Acceleration needs two earlier commands, so it is checked from the third
command of a stream on (the measured velocity is too noisy to difference).

``GatedRobot`` wraps a driver: motion commands (servo_j, servo_l, move_j) go
through the gate; a trip stops the arm (servo_stop), latches, and from then on
only stop commands and state reads pass until ``reset()``. Anything not listed
here is not forwarded, so nothing reaches the driver unchecked by accident.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from safety.limits import Limits


class SafetyTrip(RuntimeError):
    """A command outside the limits (or any command after a trip); ``reason`` says which limit."""

    def __init__(self, reason: str, kind: str = "limit"):
        super().__init__(reason)
        self.reason = reason
        self.kind = kind


@dataclass
class GateRecord:
    """What the gate let through last (for logs and tests)."""

    q: np.ndarray
    dq: np.ndarray
    tcp: np.ndarray


class SafetyGate:
    def __init__(self, limits: Limits, kin):
        self.limits = limits
        self.kin = kin
        self.reset()

    def reset(self) -> None:
        """Forget the command history (after a stop, a fault reset or a move_j)."""
        self._q1 = None        # last accepted command
        self._q2 = None        # the one before
        self._dt1 = None
        self._p1 = None        # TCP position of the last accepted command

    # -- checks ------------------------------------------------------------
    @staticmethod
    def _finite6(q, what: str) -> np.ndarray:
        try:
            a = np.asarray(q, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise SafetyTrip(f"{what}: not a joint vector ({q!r})", "invalid") from None
        if a.shape != (6,):
            raise SafetyTrip(f"{what}: expected 6 joint values, got {a.size}", "invalid")
        if not np.all(np.isfinite(a)):
            raise SafetyTrip(f"{what}: non-finite value in {a.tolist()}", "invalid")
        return a

    def _tcp_point(self, q) -> np.ndarray:
        return np.asarray(self.kin.fk(q), dtype=float)[:3, 3]

    def check_pose(self, q) -> np.ndarray:
        """Joint position, workspace and keep-out checks of one configuration; returns the TCP point."""
        lim = self.limits
        why = lim.joint_position_violation(q)
        if why:
            raise SafetyTrip(why, "joint_limit")
        links = None
        if lim.check_links and lim.keep_out and hasattr(self.kin, "link_points"):
            links = np.asarray(self.kin.link_points(q), dtype=float)
            p = links[-1]
        else:
            p = self._tcp_point(q)
        why = lim.tcp_position_violation(p)
        if why:
            raise SafetyTrip(why, "workspace")
        if links is not None:
            names = ("elbow", "wrist 1", "wrist 2", "wrist 3", "flange")
            for name, pt in zip(names, links[:-1]):
                for i, k in enumerate(lim.keep_out):
                    d = k.distance(pt)
                    if d < 0:
                        raise SafetyTrip(f"{name} {-d * 1000:.1f} mm inside keep-out plane {i}", "workspace")
        return p

    def check_servo_j(self, q_cmd, state=None, dt: float = 0.002) -> np.ndarray:
        """Return the command (unchanged) if it is inside every limit, else raise SafetyTrip.

        state: the latest RobotState (duck-typed: ``.q``); used as the reference of the
        first command of a stream. dt: the servo period the command is sent with.
        """
        q = self._finite6(q_cmd, "servo_j q")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and 0.0 < dt <= 0.1):
            raise SafetyTrip(f"servo_j dt: must be in (0, 0.1] s, got {dt!r}", "invalid")
        lim = self.limits
        p = self.check_pose(q)
        if self._q1 is None:
            if state is None or getattr(state, "q", None) is None:
                raise SafetyTrip("servo_j: no robot state to start a stream from", "invalid")
            ref = self._finite6(state.q, "robot state q")
            p_ref = self._tcp_point(ref)
        else:
            ref, p_ref = self._q1, self._p1
        step = q - ref
        big = np.flatnonzero(np.abs(step) > lim.max_step)
        if big.size:
            j = int(big[0])
            raise SafetyTrip(f"joint {j} steps {step[j]:.4f} rad in one cycle (limit {lim.max_step[j]:.4f})",
                             "step")
        v = step / dt
        fast = np.flatnonzero(np.abs(v) > lim.v_max)
        if fast.size:
            j = int(fast[0])
            raise SafetyTrip(f"joint {j} speed {v[j]:.3f} rad/s over {lim.v_max[j]:.3f}", "velocity")
        if self._q2 is not None:
            v_prev = (self._q1 - self._q2) / self._dt1
            acc = (v - v_prev) / dt
            hard = np.flatnonzero(np.abs(acc) > lim.a_max)
            if hard.size:
                j = int(hard[0])
                raise SafetyTrip(f"joint {j} acceleration {acc[j]:.2f} rad/s^2 over {lim.a_max[j]:.2f}",
                                 "acceleration")
        v_tcp = float(np.linalg.norm(p - p_ref)) / dt
        if v_tcp > lim.tcp_speed:
            raise SafetyTrip(f"TCP speed {v_tcp:.3f} m/s over {lim.tcp_speed:.3f}", "tcp_speed")
        # Accepted: becomes the reference of the next command.
        self._q2 = self._q1
        self._q1 = q.copy()
        self._dt1 = float(dt)
        self._p1 = p
        return q

    def check_move_j(self, q_target, state, v: float, a: float, samples: int = 64) -> tuple[np.ndarray, float, float]:
        """A controller-interpolated joint move (linear in joint space from the measured q).

        Checks the target and every sampled point of the path against the pose
        limits; v and a are capped to the joint limits and v is lowered so that the
        TCP speed stays under the limit along the path (the leading joint moves at v).
        Returns (q, v, a) to send.
        """
        q = self._finite6(q_target, "move_j q")
        for name, x in (("v", v), ("a", a)):
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
                raise SafetyTrip(f"move_j {name}: must be a positive number, got {x!r}", "invalid")
        if state is None or getattr(state, "q", None) is None:
            raise SafetyTrip("move_j: no robot state to plan the move from", "invalid")
        q0 = self._finite6(state.q, "robot state q")
        lim = self.limits
        d = q - q0
        span = float(np.max(np.abs(d)))
        path = q0 + np.linspace(0.0, 1.0, samples)[:, None] * d
        for qs in path:
            self.check_pose(qs)
        if span < 1e-12:
            self.reset()
            return q, float(v), float(a)
        # Leading joint at v; others scaled: joint velocity vector = v * d / span.
        v = min(float(v), float(np.min(lim.v_max * span / np.maximum(np.abs(d), 1e-12))))
        a = min(float(a), float(np.min(lim.a_max * span / np.maximum(np.abs(d), 1e-12))))
        direction = d / span
        tcp_per_unit = max(float(np.linalg.norm((self.kin.jacobian(qs) @ direction)[:3])) for qs in path)
        if tcp_per_unit * v > lim.tcp_speed:
            v = lim.tcp_speed / tcp_per_unit * 0.98
        self.reset()           # the next servo stream starts from the measured state again
        return q, v, a


class GatedRobot:
    """A Robot whose every command passes the gate; the only object the cell commands."""

    def __init__(self, robot, gate: SafetyGate, stop_decel: float = 10.0, on_trip=None):
        self.robot = robot
        self.gate = gate
        self.stop_decel = float(stop_decel)
        self.on_trip = on_trip          # callback(SafetyTrip) e.g. the supervisor's event queue
        self.tripped: SafetyTrip | None = None
        self.last_state = None
        # Check-then-send and trip-then-stop are atomic with respect to each other, so a halt
        # from another thread (the supervisor) can never be followed by a late servo command.
        self._lock = threading.RLock()
        self._in_move = False

    # -- pass-through reads and connection management -------------------------
    def connect(self) -> None:
        self.robot.connect()

    def disconnect(self) -> None:
        self.robot.disconnect()

    def reconnect(self) -> bool:
        self._new_stream()
        return self.robot.reconnect()

    def state(self):
        st = self.robot.state()
        self.last_state = st
        return st

    # -- the latch ---------------------------------------------------------------
    def _stop_arm(self, decel: float | None = None) -> None:
        stops = [self.robot.servo_stop] + ([self.robot.stop_l] if self._in_move else [])
        for stop in stops:
            try:
                stop(self.stop_decel if decel is None else float(decel))
            except Exception:  # noqa: BLE001, S110 - a dead link must not hide the trip being reported
                pass

    def _trip(self, e: SafetyTrip) -> None:
        with self._lock:
            self.tripped = e
            self._stop_arm()                  # bring the arm to rest first, then report
        if self.on_trip is not None:
            self.on_trip(e)

    def _require_clear(self, what: str) -> None:
        if self.tripped is not None:
            raise SafetyTrip(f"{what} refused: gate tripped ({self.tripped.reason}); reset() first", "latched")

    def halt(self, trip, decel: float | None = None) -> SafetyTrip:
        """Latch a trip found elsewhere (a monitor's ``Trip``, or a reason string) and stop the arm
        (with ``decel`` instead of the gate's own stop deceleration: a collision stops harder)."""
        e = trip if isinstance(trip, SafetyTrip) else SafetyTrip(
            getattr(trip, "reason", str(trip)), getattr(trip, "kind", "monitor"))
        with self._lock:
            first = self.tripped is None
            if first:
                self.tripped = e
            self._stop_arm(decel)
        if first and self.on_trip is not None:
            self.on_trip(e)
        return self.tripped

    def reset(self) -> None:
        """Operator reset: clear the latch and the command history."""
        with self._lock:
            self.tripped = None
            self._new_stream()

    def _state_for_check(self):
        return self.last_state if self.last_state is not None else self.state()

    # -- motion commands (gated) ----------------------------------------------------
    def servo_j(self, q, dt: float = 0.002, lookahead: float = 0.1, gain: float = 300.0) -> None:
        with self._lock:
            self._require_clear("servo_j")
            try:
                q_ok = self.gate.check_servo_j(q, self._state_for_check(), dt)
            except SafetyTrip as e:
                self._trip(e)
                raise
            self.robot.servo_j(q_ok, dt, lookahead, gain)

    def servo_l(self, pose, dt: float = 0.002, lookahead: float = 0.1, gain: float = 300.0) -> None:
        """servoL runs as IK + servoj on the controller: gate the IK solution near the last command."""
        with self._lock:
            self._servo_l(pose, dt, lookahead, gain)

    def _servo_l(self, pose, dt, lookahead, gain) -> None:
        self._require_clear("servo_l")
        try:
            p = np.asarray(pose, dtype=float).reshape(-1)
            if p.shape != (6,) or not np.all(np.isfinite(p)):
                raise SafetyTrip(f"servo_l pose: expected 6 finite numbers, got {p.tolist()}", "invalid")
            from planning.frames import pose_to_matrix
            st = self._state_for_check()
            seed = self.gate._q1 if self.gate._q1 is not None else np.asarray(st.q, dtype=float)
            q = self.gate.kin.ik(pose_to_matrix(p), seed)
            if q is None:
                raise SafetyTrip("servo_l pose: unreachable", "workspace")
            self.gate.check_servo_j(q, st, dt)
        except SafetyTrip as e:
            self._trip(e)
            raise
        self.robot.servo_l(p, dt, lookahead, gain)

    def move_j(self, q, v: float = 1.05, a: float = 1.4, **kw) -> None:
        """Blocking joint move; the lock is not held while it runs, so halt() can stop it."""
        with self._lock:
            self._require_clear("move_j")
            try:
                q_ok, v_ok, a_ok = self.gate.check_move_j(q, self.state(), v, a)
            except SafetyTrip as e:
                self._trip(e)
                raise
            self.last_state = None       # the arm moved: the next stream starts from a fresh state
            self._in_move = True
        try:
            self.robot.move_j(q_ok, v_ok, a_ok, **kw)
        finally:
            self._in_move = False

    # -- stops and housekeeping (always allowed) ------------------------------------
    def _new_stream(self) -> None:
        """After a stop the arm decelerates on its own: the next command is checked against a fresh state."""
        self.gate.reset()
        self.last_state = None

    def servo_stop(self, a: float = 10.0) -> None:
        self._new_stream()
        self.robot.servo_stop(a)

    def stop_l(self, a: float = 10.0) -> None:
        self._new_stream()
        self.robot.stop_l(a)

    def trigger_protective_stop(self) -> None:
        self._new_stream()
        self.robot.trigger_protective_stop()

    def set_watchdog(self, min_frequency: float) -> None:
        self.robot.set_watchdog(min_frequency)

    def kick_watchdog(self) -> None:
        self.robot.kick_watchdog()
