"""Jerk-limited joint streaming with ruckig at 500 Hz.

``JointStreamer`` wraps ruckig's online generator: each ``step()`` advances one
control period toward the current target, which may change at any cycle
(ruckig re-plans from the current position, velocity and acceleration, so q
and dq stay continuous). ``request_stop()`` switches to ruckig's velocity
interface with a zero target: a jerk-limited stop to rest.

``WaypointTrack`` streams a plan's joint waypoints. ruckig's community build
has no intermediate waypoints, so the track gives every inner waypoint a
pass-through velocity (central differences of a time-parameterised path,
clipped to the limits) and a minimum segment duration from the joint and
Cartesian TCP speed caps; the arm flows through the nodes instead of stopping
at each.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, Trajectory

_DEFAULT_V = np.full(6, np.pi)
_DEFAULT_A = np.full(6, 8.0)


def _vec(x, dof: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape == ():
        a = np.full(dof, float(a))
    if a.shape != (dof,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected {dof} finite numbers, got {x!r}")
    return a


class JointStreamer:
    """One ruckig online generator in joint space (position interface, or velocity for stops)."""

    def __init__(self, dof: int = 6, dt: float = 0.002, v_max=None, a_max=None, j_max=None):
        if dt <= 0:
            raise ValueError(f"dt: must be > 0, got {dt}")
        self.dof = dof
        self.dt = float(dt)
        self.v_max = _vec(_DEFAULT_V[:dof] if v_max is None else v_max, dof, "v_max")
        self.a_max = _vec(_DEFAULT_A[:dof] if a_max is None else a_max, dof, "a_max")
        # Default jerk: reach full acceleration in 0.2 s (gentle on a hanging strip).
        self.j_max = _vec(self.a_max * 5.0 if j_max is None else j_max, dof, "j_max")
        for name, lim in (("v_max", self.v_max), ("a_max", self.a_max), ("j_max", self.j_max)):
            if np.any(lim <= 0):
                raise ValueError(f"{name}: every limit must be > 0, got {lim}")
        self._otg = Ruckig(dof, self.dt)
        self._inp = InputParameter(dof)
        self._out = OutputParameter(dof)
        self._inp.max_velocity = self.v_max
        self._inp.max_acceleration = self.a_max
        self._inp.max_jerk = self.j_max
        self.q = np.zeros(dof)
        self.dq = np.zeros(dof)
        self.ddq = np.zeros(dof)
        self.stopping = False
        self.done = True
        self.reset(np.zeros(dof))

    # -- state -------------------------------------------------------------
    def reset(self, q, dq=None, ddq=None) -> None:
        """Start from a measured state (at rest unless dq/ddq given); the target is to hold q."""
        q = _vec(q, self.dof, "q")
        dq = np.zeros(self.dof) if dq is None else _vec(dq, self.dof, "dq")
        ddq = np.zeros(self.dof) if ddq is None else _vec(ddq, self.dof, "ddq")
        self._otg.reset()
        inp = self._inp
        inp.current_position, inp.current_velocity, inp.current_acceleration = q, dq, ddq
        self.q, self.dq, self.ddq = q.copy(), dq.copy(), ddq.copy()
        self.stopping = False
        self.set_target(q)

    def set_target(self, q, dq=None, min_duration: float | None = None) -> None:
        """Re-target (any cycle): reach q with velocity dq (default rest), no sooner than min_duration."""
        q = _vec(q, self.dof, "target q")
        dq = np.zeros(self.dof) if dq is None else _vec(dq, self.dof, "target dq")
        if np.any(np.abs(dq) > self.v_max + 1e-12):
            raise ValueError(f"target dq: exceeds v_max ({dq} vs {self.v_max})")
        inp = self._inp
        inp.control_interface = ControlInterface.Position
        inp.target_position = q
        inp.target_velocity = dq
        inp.target_acceleration = np.zeros(self.dof)
        inp.minimum_duration = None if min_duration is None else float(min_duration)
        self.stopping = False
        self.done = False

    def request_stop(self) -> float:
        """Jerk-limited stop to rest from the current state; returns ruckig's predicted stop time (s)."""
        inp = self._inp
        inp.control_interface = ControlInterface.Velocity
        inp.target_velocity = np.zeros(self.dof)
        inp.target_acceleration = np.zeros(self.dof)
        inp.minimum_duration = None
        self.stopping = True
        self.done = False
        return self.predicted_duration()

    def predicted_duration(self) -> float:
        """Time ruckig needs from the current state to the current target."""
        traj = Trajectory(self.dof)
        res = self._otg.calculate(self._inp, traj)
        if res not in (Result.Working, Result.Finished):
            raise RuntimeError(f"ruckig could not plan: {res}")
        return float(traj.duration)

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Advance one period: (q, dq, ddq, done). done: the target (or rest, when stopping) is reached."""
        res = self._otg.update(self._inp, self._out)
        if res not in (Result.Working, Result.Finished):
            raise RuntimeError(f"ruckig update failed: {res}")
        out = self._out
        self.q = np.array(out.new_position)
        self.dq = np.array(out.new_velocity)
        self.ddq = np.array(out.new_acceleration)
        out.pass_to_input(self._inp)
        self.done = res == Result.Finished
        if self.done:
            self.ddq = np.zeros(self.dof)
            if self.stopping:
                self.dq = np.zeros(self.dof)
        return self.q, self.dq, self.ddq, self.done

    @property
    def target(self) -> np.ndarray:
        return np.array(self._inp.target_position)


def joint_path_from_plan(plan, max_jump: float = np.pi / 2) -> np.ndarray:
    """(N, 6) joint waypoints from a Plan (nodes with .q or ['q']) or a list of q vectors.

    Consecutive duplicates are dropped (the streamer cannot pass through a node
    twice with a non-zero velocity); a jump larger than max_jump rad between
    nodes (a branch flip in IK) raises ValueError rather than being streamed.
    """
    nodes = getattr(plan, "nodes", plan)
    rows = []
    for n in nodes:
        q = n.q if hasattr(n, "q") else (n["q"] if isinstance(n, dict) else n)
        rows.append(np.asarray(q, dtype=float))
    if not rows:
        raise ValueError("joint path: the plan has no nodes")
    Q = np.vstack(rows)
    if Q.ndim != 2 or Q.shape[1] != 6 or not np.all(np.isfinite(Q)):
        raise ValueError(f"joint path: expected finite (N, 6) joint angles, got shape {Q.shape}")
    keep = np.ones(len(Q), dtype=bool)
    keep[1:] = np.any(np.abs(np.diff(Q, axis=0)) > 1e-9, axis=1)
    Q = Q[keep]
    jumps = np.abs(np.diff(Q, axis=0))
    if jumps.size and jumps.max() > max_jump:
        i, j = np.unravel_index(int(np.argmax(jumps)), jumps.shape)
        raise ValueError(f"joint path: joint {j} jumps {jumps[i, j]:.3f} rad between nodes {i} and {i + 1}")
    return Q


def joint_path_from_poses(kin, poses_T, q_seed, max_jump: float = np.pi / 2) -> np.ndarray:
    """IK for a list of 4x4 TCP poses, each warm-started from the previous solution."""
    q = np.asarray(q_seed, dtype=float)
    out = []
    for i, T in enumerate(poses_T):
        r = kin.ik(T, q)
        if r is None:
            raise ValueError(f"joint path: waypoint {i} is unreachable")
        if np.max(np.abs(r - q)) > max_jump and i > 0:
            raise ValueError(f"joint path: IK jumps {np.max(np.abs(r - q)):.3f} rad at waypoint {i}")
        out.append(r)
        q = r
    return np.vstack(out)


def segment_times(Q: np.ndarray, v_max, a_max, kin=None, tcp_speed: float | None = None,
                  scale: float = 1.0) -> np.ndarray:
    """Duration of each segment of a joint path: the slowest joint at v_max (with an
    acceleration-limited floor for short hops), and, given kin and tcp_speed, the TCP path
    length at tcp_speed. scale in (0, 1] slows everything down.

    The TCP cap bounds each segment's mean speed; the jerk-limited profile peaks above it
    (up to ~1.9x on an isolated rest-to-rest segment, ~1x inside a dense path), so keep the
    cap well under the safety gate's TCP limit."""
    if not 0 < scale <= 1:
        raise ValueError(f"scale: must be in (0, 1], got {scale}")
    dQ = np.abs(np.diff(Q, axis=0))
    v = np.asarray(v_max) * scale
    a = np.asarray(a_max) * scale
    t = np.max(np.maximum(dQ / v, 2.0 * np.sqrt(dQ / a)), axis=1)
    if kin is not None and tcp_speed is not None:
        # TCP path length of each joint-linear segment, from sub-samples (a swinging joint
        # moves the TCP along an arc longer than the chord).
        sub = 4
        f = np.linspace(0.0, 1.0, sub + 1)[:-1]
        Qs = (Q[:-1, None, :] + f[None, :, None] * np.diff(Q, axis=0)[:, None, :]).reshape(-1, Q.shape[1])
        Qs = np.vstack([Qs, Q[-1]])
        P = kin.fk_batch(Qs)[:, :3, 3]
        dist = np.linalg.norm(np.diff(P, axis=0), axis=1).reshape(-1, sub).sum(axis=1)
        t = np.maximum(t, dist / (tcp_speed * scale))
    return np.maximum(t, 1e-3)


def pass_through_velocities(Q: np.ndarray, times: np.ndarray, v_max) -> np.ndarray:
    """Velocities at each waypoint: zero at the ends, central differences inside, zero where a
    joint reverses direction (so it never overshoots a node), clipped to v_max."""
    V = np.zeros_like(Q)
    if len(Q) > 2:
        d_prev = (Q[1:-1] - Q[:-2]) / times[:-1, None]
        d_next = (Q[2:] - Q[1:-1]) / times[1:, None]
        mid = (Q[2:] - Q[:-2]) / (times[:-1] + times[1:])[:, None]
        same = np.sign(d_prev) == np.sign(d_next)
        # Never faster than the slower neighbouring segment: no overshoot into the next node.
        cap = np.minimum(np.abs(d_prev), np.abs(d_next))
        V[1:-1] = np.where(same, np.sign(mid) * np.minimum(np.abs(mid), cap), 0.0)
    return np.clip(V, -np.asarray(v_max), np.asarray(v_max))


@dataclass
class TrackProgress:
    index: int         # the caller's waypoint currently targeted (0 .. n-1)
    fraction: float    # 0..1 along the whole path (by planned time)
    done: bool


class WaypointTrack:
    """Streams a joint path through a JointStreamer without stopping at inner nodes.

    times: per-segment durations (N-1) or None to derive them from the joint
    limits and, with kin and tcp_speed, a Cartesian TCP speed cap; scale slows
    the whole track. Call ``step()`` once per control period.
    """

    def __init__(self, streamer: JointStreamer, waypoints_q, times=None, *, kin=None,
                 tcp_speed: float | None = None, scale: float = 1.0, start_from_current: bool = True):
        Q = np.atleast_2d(np.asarray(waypoints_q, dtype=float))
        if Q.shape[1] != streamer.dof or len(Q) < 1 or not np.all(np.isfinite(Q)):
            raise ValueError(f"waypoints: expected finite (N, {streamer.dof}), got {Q.shape}")
        self.prepended = bool(start_from_current and np.max(np.abs(Q[0] - streamer.q)) > 1e-9)
        if self.prepended:
            Q = np.vstack([streamer.q, Q])   # the first segment starts where the arm is
        self.s = streamer
        self.Q = Q
        if len(Q) == 1:
            self.times = np.zeros(0)
        elif times is None:
            self.times = segment_times(Q, streamer.v_max, streamer.a_max, kin, tcp_speed, scale)
        else:
            t = np.asarray(times, dtype=float)
            if self.prepended and len(t) == len(Q) - 2:
                t = np.concatenate([segment_times(Q[:2], streamer.v_max, streamer.a_max, kin,
                                                  tcp_speed, scale), t])
            if t.shape != (len(Q) - 1,) or np.any(t <= 0):
                raise ValueError(f"times: expected {len(Q) - 1} positive durations, got {times!r}")
            self.times = t / scale
        self.V = pass_through_velocities(Q, self.times, streamer.v_max) if len(Q) > 1 else np.zeros_like(Q)
        self._t_cum = np.concatenate([[0.0], np.cumsum(self.times)])
        self.index = 0
        self._seg_elapsed = 0.0
        self.stopped = False
        self.finished = False
        self._advance()

    def _advance(self) -> None:
        """Target the next waypoint the arm has not reached."""
        self.index += 1
        if self.index >= len(self.Q):
            self.index = len(self.Q) - 1
            self.finished = True
            return
        i = self.index
        self._seg_elapsed = 0.0
        self.s.set_target(self.Q[i], self.V[i], min_duration=self.times[i - 1])

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """One period: (q, dq, ddq, done); done at the last waypoint, or at rest after a stop."""
        q, dq, ddq, done = self.s.step()
        if self.stopped or self.finished:
            return q, dq, ddq, done
        self._seg_elapsed += self.s.dt
        if done:
            self._advance()      # the node is reached with its through velocity: aim at the next
        return q, dq, ddq, self.finished

    # The streamer's current sample, so a track can stand in for a streamer.
    q = property(lambda self: self.s.q)
    dq = property(lambda self: self.s.dq)
    ddq = property(lambda self: self.s.ddq)
    dt = property(lambda self: self.s.dt)

    def request_stop(self) -> float:
        self.stopped = True
        return self.s.request_stop()

    # Streamer interface, so a ControlLoop can run a track in place of a bare streamer.
    def reset(self, q, dq=None, ddq=None) -> None:
        """Restart from a measured state toward the waypoint the track is on (nothing skipped);
        a finished track holds the measured state."""
        self.s.reset(q, dq, ddq)
        self.stopped = False
        if not self.finished:
            i = self.index
            self._seg_elapsed = 0.0
            self.s.set_target(self.Q[i], self.V[i], min_duration=self.times[i - 1])

    def set_target(self, q, dq=None, min_duration: float | None = None) -> None:
        """Leave the track and go to q (the track counts as finished)."""
        self.finished = True
        self.stopped = False
        self.s.set_target(q, dq, min_duration)

    @property
    def progress(self) -> TrackProgress:
        total = self._t_cum[-1]
        off = int(self.prepended)
        if self.finished or total <= 0:
            return TrackProgress(len(self.Q) - 1 - off, 1.0, self.finished)
        i = self.index
        seg = self.times[i - 1]
        t = self._t_cum[i - 1] + min(self._seg_elapsed, seg)
        return TrackProgress(i - off, float(t / total), False)

    @property
    def planned_duration(self) -> float:
        return float(self._t_cum[-1])


def _slerp_rotvec(R0: np.ndarray, R1: np.ndarray, f: float) -> np.ndarray:
    """Rotation f of the way from R0 to R1 (about the fixed axis of R0^T R1)."""
    from scipy.spatial.transform import Rotation
    rv = Rotation.from_matrix(R0.T @ R1).as_rotvec()
    return R0 @ Rotation.from_rotvec(f * rv).as_matrix()


class CartesianLine:
    """A straight TCP line (position linear, orientation about one axis) at an exact TCP speed.

    A one-dimensional ruckig profile runs along the path parameter s in [0, 1] with the
    speed, acceleration and jerk limits given in metres (and radians for the rotation,
    whichever is slower); every step solves IK warm-started from the previous joint
    vector, so the joint samples follow the line. For release lifts, retreats and
    approaches, where a joint-space move would bow the TCP off the line. Same step/stop
    interface as JointStreamer.
    """

    def __init__(self, kin, T_start, T_goal, q_start, tcp_speed: float = 0.05, tcp_acc: float = 0.5,
                 tcp_jerk: float = 5.0, rot_speed: float = 0.5, dt: float = 0.002):
        self.kin = kin
        self.dt = float(dt)
        self.T0 = np.asarray(T_start, dtype=float)
        self.T1 = np.asarray(T_goal, dtype=float)
        for name, v in (("tcp_speed", tcp_speed), ("tcp_acc", tcp_acc), ("tcp_jerk", tcp_jerk),
                        ("rot_speed", rot_speed)):
            if not v > 0:
                raise ValueError(f"CartesianLine: {name} must be > 0, got {v}")
        self._limits = (float(tcp_speed), float(tcp_acc), float(tcp_jerk), float(rot_speed))
        self._plan(self.T0)
        self.q = np.asarray(q_start, dtype=float).copy()
        self.dq = np.zeros_like(self.q)
        self.ddq = np.zeros_like(self.q)
        self.done = False

    def _plan(self, T_start: np.ndarray) -> None:
        """A rest-to-rest profile of s from T_start to the goal."""
        from scipy.spatial.transform import Rotation
        v_lin, a_lin, j_lin, v_rot = self._limits
        self.T0 = np.asarray(T_start, dtype=float)
        dp = float(np.linalg.norm(self.T1[:3, 3] - self.T0[:3, 3]))
        dr = float(np.linalg.norm(Rotation.from_matrix(self.T0[:3, :3].T @ self.T1[:3, :3]).as_rotvec()))
        # s in [0, 1]: its limits are the TCP limits over the line's length (the rotation, when
        # it is the slower part, takes the speed limit's share by the same ratio).
        span = max(dp, dr * v_lin / v_rot, 1e-9)
        self.length = dp
        self._s = JointStreamer(1, self.dt, [v_lin / span], [a_lin / span], [j_lin / span])
        self._s.reset([0.0])
        self._s.set_target([1.0])

    def reset(self, q, dq=None, ddq=None) -> None:
        """Restart the line from a measured joint state (at rest) to the same goal."""
        self.q = np.asarray(q, dtype=float).copy()
        self.dq = np.zeros_like(self.q)
        self.ddq = np.zeros_like(self.q)
        self.done = False
        self._plan(self.kin.fk(self.q))

    def pose_at(self, f: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.T0[:3, 3] + f * (self.T1[:3, 3] - self.T0[:3, 3])
        T[:3, :3] = _slerp_rotvec(self.T0[:3, :3], self.T1[:3, :3], f)
        return T

    def predicted_duration(self) -> float:
        return self._s.predicted_duration()

    def request_stop(self) -> float:
        return self._s.request_stop()

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        f, _, _, done = self._s.step()
        q = self.kin.ik(self.pose_at(float(f[0])), self.q)
        if q is None:
            raise RuntimeError(f"CartesianLine: the line leaves the reach at s = {float(f[0]):.3f}")
        dq = (q - self.q) / self.dt
        self.ddq = (dq - self.dq) / self.dt
        self.q, self.dq, self.done = q, dq, done
        if done:
            self.dq = np.zeros_like(q) if self._s.stopping or float(f[0]) >= 1.0 else self.dq
        return self.q, self.dq, self.ddq, done
