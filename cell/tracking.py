"""What the 500 Hz loop streams: a plan's joint path, a single target, or a stop to rest.

``ControlLoop`` steps whatever ``streamer`` it is given; ``PlanStreamer`` is that
object for the cell. It wraps one ``JointStreamer`` (ruckig) and, while a plan
runs, a ``WaypointTrack`` over the plan's joint waypoints. Other threads never
touch ruckig directly: ``load`` and ``stop`` post to a mailbox that the control
thread applies at its next ``step()``, so a re-plan or a stop arrives between
two cycles, never inside one.

The node index along the plan is kept per waypoint (duplicates dropped), so the
supervisor can map the track's progress back to the plan's nodes and stages.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from planning.motion import JointStreamer, WaypointTrack


@dataclass(frozen=True)
class JointPath:
    Q: np.ndarray            # (M, 6) waypoints
    node_index: np.ndarray   # (M,) plan node of each waypoint
    times: np.ndarray | None  # (M-1,) segment durations or None (derived from the limits)


def paths_from_nodes(nodes, min_dt: float = 1e-3, max_jump: float = np.pi / 2) -> list[JointPath]:
    """The plan as joint paths, split where stage I ends: the arm comes to rest with the tip on the
    target before it starts rolling (streaming through that node would carry the descent on, press
    the straight strip onto the tray and buckle it)."""
    stages = [int(n.stage) for n in nodes]
    cuts = [i + 1 for i in range(len(nodes) - 1) if stages[i] == 1 and stages[i + 1] != 1]
    out, lo = [], 0
    for hi in cuts + [len(nodes)]:
        p = path_from_nodes(nodes[lo:hi], min_dt, max_jump)
        out.append(JointPath(p.Q, p.node_index + lo, p.times))
        lo = hi
    return out


def path_from_nodes(nodes, min_dt: float = 1e-3, max_jump: float = np.pi / 2) -> JointPath:
    """Joint waypoints of plan nodes (consecutive duplicates dropped), with the planned timing."""
    Q = np.array([np.asarray(n.q, dtype=float) for n in nodes])
    if Q.ndim != 2 or Q.shape[1] != 6 or not np.all(np.isfinite(Q)):
        raise ValueError(f"plan: nodes need finite joint angles q, got shape {Q.shape}")
    keep = np.ones(len(Q), dtype=bool)
    keep[1:] = np.any(np.abs(np.diff(Q, axis=0)) > 1e-9, axis=1)
    idx = np.nonzero(keep)[0]
    Q = Q[idx]
    jumps = np.abs(np.diff(Q, axis=0))
    if jumps.size and jumps.max() > max_jump:
        i, j = np.unravel_index(int(np.argmax(jumps)), jumps.shape)
        raise ValueError(f"plan: joint {j} jumps {jumps[i, j]:.3f} rad between nodes {idx[i]} and {idx[i + 1]}")
    t = np.array([float(getattr(nodes[i], "t", 0.0) or 0.0) for i in idx])
    times = np.diff(t) if len(t) > 1 and np.all(np.diff(t) > 0) else None
    if times is not None:
        times = np.maximum(times, min_dt)
    return JointPath(Q, idx, times)


class PlanStreamer:
    """The loop's streamer: ``step/reset/set_target/request_stop`` like a JointStreamer."""

    def __init__(self, streamer: JointStreamer, *, kin=None, tcp_speed: float | None = None,
                 scale: float = 1.0):
        self.js = streamer
        self.kin = kin
        self.tcp_speed = tcp_speed
        self.scale = scale
        self.dof = streamer.dof
        self.dt = streamer.dt
        self.track: WaypointTrack | None = None
        self.path: JointPath | None = None
        self._box: collections.deque = collections.deque()
        self.generation = 0          # bumped whenever a new path starts streaming
        self.stopping = False

    # -- mailbox (any thread) ----------------------------------------------------
    def load(self, path) -> None:
        """A JointPath, or a list of them streamed one after the other (each ends at rest)."""
        paths = list(path) if isinstance(path, (list, tuple)) else [path]
        self._box.append(("path", paths[0]))
        self._box.extend(("then", p) for p in paths[1:])

    def goto(self, q, q_from, pieces: int = 24) -> None:
        """A joint-space move cut in short pieces, so the TCP speed cap holds along the curved path."""
        q, q_from = np.asarray(q, dtype=float), np.asarray(q_from, dtype=float)
        s = np.linspace(0.0, 1.0, pieces + 1)[1:, None]
        Q = q_from + s * (q - q_from)
        self._box.append(("path", JointPath(Q, np.zeros(len(Q), int), None)))

    def stop(self) -> None:
        self._box.append(("stop", None))

    # -- JointStreamer interface (control thread) ---------------------------------
    def reset(self, q, dq=None, ddq=None) -> None:
        self.js.reset(q, dq, ddq)
        self.track = None
        self.path = None
        self.stopping = False

    def set_target(self, q, dq=None, min_duration=None) -> None:
        self.track = None
        self.path = None
        self.stopping = False
        self.js.set_target(q, dq, min_duration)

    def request_stop(self) -> float:
        self.stopping = True
        if self.track is not None:
            return self.track.request_stop()
        return self.js.request_stop()

    def _apply(self) -> None:
        while self._box:
            kind, arg = self._box[0]
            if kind == "then":
                # the next segment starts once the current one has come to rest
                if self.stopping:
                    self._box.popleft()
                    continue
                if not (self.track is not None and self.track.finished and self.js.done):
                    return
            self._box.popleft()
            if kind == "stop":
                self.request_stop()
                self._box = collections.deque(x for x in self._box if x[0] != "then")
            else:
                self.stopping = False
                self.path = arg
                self.track = WaypointTrack(self.js, arg.Q, arg.times, kin=self.kin, tcp_speed=self.tcp_speed,
                                           scale=self.scale)
                self.generation += 1

    def step(self):
        if self._box:
            self._apply()
        if self.stopping and self._box and self._box[0][0] == "then":
            self._box.clear()
        if self.track is not None:
            return self.track.step()
        return self.js.step()

    # -- progress (read from any thread) --------------------------------------------
    @property
    def pending(self) -> bool:
        """A command not yet applied (later segments of a loaded plan do not count)."""
        return any(k != "then" for k, _ in self._box)

    @property
    def segments_left(self) -> int:
        return sum(1 for k, _ in self._box if k == "then")

    def node_index(self) -> int:
        """The plan node the track is heading to (0 before any path)."""
        tr, path = self.track, self.path
        if tr is None or path is None:
            return 0
        extra = len(tr.Q) - len(path.Q)   # the track may start with the arm's current q
        i = min(max(tr.index - extra, 0), len(path.node_index) - 1)
        return int(path.node_index[i])

    def fraction(self) -> float:
        tr = self.track
        return 0.0 if tr is None else float(tr.progress.fraction)

    def finished(self) -> bool:
        tr = self.track
        return tr is not None and tr.finished and not self._box and bool(self.js.done)
