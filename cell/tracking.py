"""What the 500 Hz loop streams: a plan's joint path, a single target, or a stop to rest.

``ControlLoop`` steps whatever ``streamer`` it is given; ``PlanStreamer`` is that
object for the cell. It wraps one ``JointStreamer`` (ruckig) and, while a plan
runs, a ``SplineTrack`` over the plan's joint waypoints. Other threads never
touch ruckig directly: ``load`` and ``stop`` post to a mailbox that the control
thread applies at its next ``step()``, so a re-plan or a stop arrives between
two cycles, never inside one.

The node index along the plan is kept per waypoint (duplicates dropped), so the
supervisor can map the track's progress back to the plan's nodes and stages.
"""
from __future__ import annotations

import collections
import dataclasses
from dataclasses import dataclass

import numpy as np

from planning.motion import JointStreamer


@dataclass(frozen=True)
class JointPath:
    Q: np.ndarray            # (M, 6) waypoints
    node_index: np.ndarray   # (M,) plan node of each waypoint
    times: np.ndarray | None  # (M-1,) segment durations or None (derived from the limits)
    scale: float = 1.0       # speed scale of this segment (< 1: slower than planned)
    knots: np.ndarray | None = None   # (M,) node parameter of each waypoint (integers at plan nodes;
    #                                  times then has one entry per plan-node segment), None: 0..M-1


def paths_from_nodes(nodes, min_dt: float = 1e-3, max_jump: float = np.pi / 2,
                     contact_scale: float = 1.0, setup=None, kin=None) -> list[JointPath]:
    """The plan as joint paths, split where stage I ends: the arm comes to rest with the tip on the
    target before it starts rolling (streaming through that node would carry the descent on, press
    the straight strip onto the tray and buckle it). With ``setup`` and ``kin`` the paths are
    densified along the planned gripper path (``densify_nodes``)."""
    stages = [int(n.stage) for n in nodes]
    cuts = [i + 1 for i in range(len(nodes) - 1) if stages[i] == 1 and stages[i + 1] != 1]
    out, lo = [], 0
    for hi in cuts + [len(nodes)]:
        p = None
        if setup is not None and kin is not None:
            # from the previous part's last node, so the step onto the first node is densified too
            first = max(lo - 1, 0)
            p = dense_path(nodes[first:hi], setup, kin, min_dt, max_jump)
            if p is not None and first < lo:
                p = dataclasses.replace(p, node_index=np.maximum(p.node_index - 1, 0))
        if p is None:
            p = path_from_nodes(nodes[lo:hi], min_dt, max_jump)
        # with the tip on the tray (stages II, III) the strip follows the gripper's tracking error:
        # stream those parts slower than planned so the arm stays on the planned path
        scale = contact_scale if stages[lo] != 1 else 1.0
        out.append(dataclasses.replace(p, node_index=p.node_index + lo, scale=scale))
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


def dense_path(nodes, setup, kin, min_dt: float = 1e-3, max_jump: float = np.pi / 2) -> JointPath | None:
    """``densify_nodes`` as a JointPath (None if an IK fails or a joint jumps)."""
    if any(n.q is None for n in nodes):
        return None
    try:
        d = densify_nodes(nodes, setup, kin)
    except (ValueError, np.linalg.LinAlgError):
        return None
    if d is None:
        return None
    Q, idx, u = d
    if len(Q) > 1 and np.abs(np.diff(Q, axis=0)).max() > max_jump:
        return None
    keep = np.ones(len(Q), dtype=bool)
    keep[1:] = np.any(np.abs(np.diff(Q, axis=0)) > 1e-9, axis=1)
    Q, idx, u = Q[keep], idx[keep], u[keep]
    if len(Q) < 2:
        return None
    # the timing stays on the plan's nodes: a waypoint's knot is its node parameter, so the dense
    # points only shape the path and never change its speed profile
    t = np.array([float(getattr(n, "t", 0.0) or 0.0) for n in nodes])
    times = np.diff(t) if len(t) > 1 and np.all(np.diff(t) > 0) else None
    if times is not None:
        times = np.maximum(times, min_dt)
    lo, hi = int(np.floor(u[0])), int(np.ceil(u[-1]))
    if lo != 0 or hi != len(nodes) - 1:
        return None
    return JointPath(Q, idx, times, knots=u)


class SplineTrack:
    """Follows joint waypoints on a monotone cubic Hermite curve through the planned node times.

    Between two nodes every joint moves monotonically (PCHIP slopes: no overshoot of a node, so the
    gripper never rocks the strip back and forth), starting and ending at rest; the curve is C1 and
    its accelerations stay small at planned speeds. Segments without times get durations from the
    joint and TCP speed limits. ``request_stop`` hands the current (q, dq, ddq) to ruckig, which
    brings the arm to rest jerk-limited.
    """

    def __init__(self, streamer: JointStreamer, waypoints_q, times=None, *, kin=None,
                 tcp_speed: float | None = None, scale: float = 1.0, knots=None):
        from scipy.interpolate import CubicHermiteSpline, PchipInterpolator

        from planning.motion import segment_times
        Q = np.atleast_2d(np.asarray(waypoints_q, dtype=float))
        # knots: node parameter of each waypoint; the timing runs over the integer knots (the plan's
        # nodes), the geometry through every waypoint
        U = np.arange(len(Q), dtype=float) if knots is None else np.asarray(knots, dtype=float)
        q0 = np.asarray(streamer.q, dtype=float)
        T = None if times is None else np.asarray(times, dtype=float) / scale
        if np.max(np.abs(Q[0] - q0)) > 1e-7:        # reach the first waypoint from where the arm is
            first = segment_times(np.vstack([q0, Q[0]]), streamer.v_max, streamer.a_max, kin, tcp_speed, scale)
            Q = np.vstack([q0, Q])
            U = np.concatenate([[U[0] - 1.0], U])
            T = None if T is None else np.concatenate([first, T])
        U = U - U[0]
        n_seg = round(float(U[-1])) if len(U) else 0
        if T is None and len(Q) > 1:
            Td = segment_times(Q, streamer.v_max, streamer.a_max, kin, tcp_speed, scale)
            seg = np.minimum(np.floor(U[:-1] + 1e-9).astype(int), max(n_seg - 1, 0))
            T = np.bincount(seg, weights=Td, minlength=n_seg)
        self.js = streamer
        self.Q = Q
        self.knots = U
        self.dt = streamer.dt
        self.index = 0
        self.t = 0.0
        self.stopped = False
        self.finished = len(Q) < 2
        if self.finished:
            self.node_t = np.zeros(1)
            self.q, self.dq, self.ddq = Q[0].copy(), np.zeros(Q.shape[1]), np.zeros(Q.shape[1])
            return
        T = np.maximum(T, 1e-3)
        n = n_seg + 1
        # geometry: a cubic through the waypoints over the node parameter u (Catmull-Rom tangents,
        # shared by every joint), so the arm stays on the planned path to second order between them;
        # timing: a monotone scalar profile u(t) through the node times, at rest at both ends.
        # Speeding up or slowing down then never bends the path.
        u_nodes = np.arange(n, dtype=float)
        M = np.empty_like(Q)
        if len(Q) > 2:
            M[1:-1] = (Q[2:] - Q[:-2]) / (U[2:] - U[:-2])[:, None]
        M[0] = (Q[1] - Q[0]) / (U[1] - U[0])
        M[-1] = (Q[-1] - Q[-2]) / (U[-1] - U[-2])
        self.geo = CubicHermiteSpline(U, Q, M, axis=0)
        self.geo1 = self.geo.derivative()
        self.geo2 = self.geo1.derivative()
        v_lim, a_lim = np.asarray(streamer.v_max), np.asarray(streamer.a_max)
        n_w = 33 if knots is None else 129
        for _ in range(12):   # stretch the segments whose speed or acceleration exceeds the limits
            tt = np.concatenate([[0.0], np.cumsum(T)])
            du = PchipInterpolator(tt, u_nodes).derivative()(tt) if n > 2 else np.zeros(n)
            du[0] = du[-1] = 0.0
            self.time = CubicHermiteSpline(tt, u_nodes, du)
            w = np.linspace(0.0, 1.0, n_w)
            ts = (tt[:-1, None] + w[None, :] * T[:, None]).ravel()
            _, dq, ddq = self._eval(ts)
            vr = (np.abs(dq) / v_lim).max(axis=1).reshape(len(T), -1).max(axis=1)
            ar = (np.abs(ddq) / a_lim).max(axis=1).reshape(len(T), -1).max(axis=1)
            # aim at 90 % of the limits: the samples may miss a peak between them
            stretch = np.maximum(np.maximum(vr, np.sqrt(ar)) / 0.9, 1.0)
            if np.all(stretch <= 1.0 + 1e-9):
                break
            T = T * np.where(stretch > 1.0, stretch * 1.02, 1.0)
        self.node_t = tt
        self.duration = float(tt[-1])
        self.q, self.dq, self.ddq = Q[0].copy(), np.zeros(Q.shape[1]), np.zeros(Q.shape[1])

    def _eval(self, t):
        u = np.clip(self.time(t), 0.0, float(self.knots[-1]))
        du, ddu = self.time.derivative()(t), self.time.derivative(2)(t)
        g1, g2 = self.geo1(u), self.geo2(u)
        dq = g1 * np.expand_dims(du, -1)
        ddq = g2 * np.expand_dims(du ** 2, -1) + g1 * np.expand_dims(ddu, -1)
        return self.geo(u), dq, ddq

    def step(self):
        if self.stopped:
            q, dq, ddq, done = self.js.step()
            return q, dq, ddq, done
        if self.finished:
            return self.q, np.zeros_like(self.q), np.zeros_like(self.q), True
        self.t = min(self.t + self.dt, self.duration)
        self.q, self.dq, self.ddq = self._eval(self.t)
        u = float(np.clip(self.time(self.t), 0.0, self.knots[-1]))
        self.index = int(min(np.searchsorted(self.knots, u - 1e-9, side="left"), len(self.Q) - 1))
        if self.t >= self.duration:
            self.finished = True
            self.dq = np.zeros_like(self.q)
            self.ddq = np.zeros_like(self.q)
            self.js.reset(self.q)           # ruckig holds the end point
        return self.q, self.dq, self.ddq, self.finished

    def request_stop(self) -> float:
        if not self.stopped:
            self.stopped = True
            if not self.finished:
                self.js.reset(self.q, np.clip(self.dq, -self.js.v_max, self.js.v_max),
                              np.clip(self.ddq, -self.js.a_max, self.js.a_max))
        return self.js.request_stop()

    @property
    def progress(self):
        from planning.motion import TrackProgress
        if self.finished:
            return TrackProgress(len(self.Q) - 1, 1.0, True)
        return TrackProgress(self.index, float(self.t / self.duration), False)


class PlanStreamer:
    """The loop's streamer: ``step/reset/set_target/request_stop`` like a JointStreamer."""

    def __init__(self, streamer: JointStreamer, *, kin=None, tcp_speed: float | None = None,
                 scale: float = 1.0, settled=None):
        self.js = streamer
        # the next segment waits until the measured arm has settled on the end of the previous one
        # (the commanded end is reached a servo lag before the arm gets there)
        self.settled = settled or (lambda: True)
        self.kin = kin
        self.tcp_speed = tcp_speed
        self.scale = scale
        self.dof = streamer.dof
        self.dt = streamer.dt
        self.track: SplineTrack | None = None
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
        if any(k == "stop" for k, _ in self._box):
            # a stop overtakes the later segments of the current plan (but not a newer plan
            # posted after it: those stay queued)
            last = max(i for i, (k, _) in enumerate(self._box) if k == "stop")
            rest = [x for x in list(self._box)[last + 1:] if x[0] != "then"]
            self._box = collections.deque(rest)
            self.request_stop()
        while self._box:
            kind, arg = self._box[0]
            if kind == "then":
                # the next segment starts once the current one has come to rest
                if self.stopping:
                    self._box.popleft()
                    continue
                if not (self.track is not None and self.track.finished and self.settled()):
                    return
            self._box.popleft()
            if kind == "stop":
                self.request_stop()
                self._box = collections.deque(x for x in self._box if x[0] != "then")
            else:
                self.stopping = False
                self.path = arg
                self.track = SplineTrack(self.js, arg.Q, arg.times, kin=self.kin, tcp_speed=self.tcp_speed,
                                         scale=self.scale * arg.scale, knots=arg.knots)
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

    def idle(self) -> bool:
        """Nothing left to stream: a path finished, or a stop (or hold) reached rest."""
        tr = self.track
        if self._box:
            return False
        if tr is None or tr.stopped:
            return bool(self.js.done)
        return bool(tr.finished)

    def finished(self) -> bool:
        tr = self.track
        return tr is not None and tr.finished and not tr.stopped and not self._box


def _node_params(node):
    """The planner's configuration coordinates of a node (it interpolates linearly in these)."""
    import math
    if int(node.stage) == 1:
        g = node.frame
        gx = float(node.gripper[0])
        return (g[0] + gx * math.cos(g[3]), g[1] + gx * math.sin(g[3]), g[2] + float(node.gripper[1]), g[3])
    if int(node.stage) == 2:
        return (float(node.base[2]), float(node.k), float(node.Ltilde))
    return (float(node.l), float(node.k), float(node.Ltilde))


def _edge_poses(setup, a, b, n: int) -> np.ndarray:
    """n-1 UR TCP poses strictly between nodes a and b: the in-plane gripper pose (x, y, tilt)
    interpolated linearly (stages II, III), the planner's interpolated configurations (stage I),
    or the straight TCP line with a slerped orientation (a stage change).

    Not the planner's stage II/III coordinates (psi, k, L~ or l, k, L~): near the straight strip
    the gripper pose is so sensitive to them that a linear step in them swings the tilt past the
    nodes' range (0.7 deg the wrong way between the first two stage II nodes of a campaign job),
    and a nearly straight strip pressed with the gripper tilted the wrong way buckles to the wrong
    side. Between two nodes the gripper then moves straight and turns monotonically; the strip
    takes its equilibrium for each pose, as the simulated strip checks (tests/test_plan_follow.py)."""
    from planning import stages as S
    w = np.linspace(0.0, 1.0, n + 1)[1:-1]
    if int(a.stage) == int(b.stage) == 1:
        pa, pb = np.asarray(_node_params(a)), np.asarray(_node_params(b))
        return S.tcp_poses(setup, S.stage1(setup, pa[None, :] + w[:, None] * (pb - pa)[None, :]))
    if int(a.stage) == int(b.stage) and np.allclose(a.frame, b.frame):
        ga, gb = np.asarray(a.gripper, dtype=float), np.asarray(b.gripper, dtype=float)
        G = ga[None, :] + w[:, None] * (gb - ga)[None, :]
        frame = np.repeat(np.asarray(a.frame, dtype=float)[None, :], len(w), axis=0)
        return S.tcp_poses(setup, _GripperPoses(G, frame))
    from scipy.spatial.transform import Rotation, Slerp
    ta, tb = np.asarray(a.tcp, dtype=float), np.asarray(b.tcp, dtype=float)
    sl = Slerp([0.0, 1.0], Rotation.from_rotvec([ta[3:], tb[3:]]))
    return np.concatenate([ta[None, :3] + w[:, None] * (tb - ta)[None, :3], sl(w).as_rotvec()], axis=1)


@dataclass(frozen=True)
class _GripperPoses:
    """What ``stages.tcp_poses`` reads of a batch: in-plane gripper poses and their plane."""
    gripper: np.ndarray   # (N, 3) x, y, tilt in the placement plane
    frame: np.ndarray     # (N, 4) the plane in the tray frame


def densify_nodes(nodes, setup, kin, step: float = 0.001, rot_step: float = 0.01, tol: float = 1e-8):
    """Joint waypoints that follow the planned gripper path, not joint-space lines between nodes.

    Near the start of stage II the strip is almost neutrally stable: a gripper ~20 um off the
    planned pose rolls the tip centimetres. Each edge is cut so no TCP step exceeds ``step`` (m) or
    ``rot_step`` (rad); the points follow ``_edge_poses`` (in stages II and III the gripper moves
    straight and turns monotonically between nodes) and are solved by IK from the previous point
    with a tight tolerance.
    Returns (Q (M, 6), node_index (M,), knots (M,): i at node i) or None when an IK fails (the caller keeps the nodes).
    """
    from planning.frames import pose_to_matrix
    Q, idx, ts = [], [], []
    q_prev = np.asarray(nodes[0].q, dtype=float)
    for i, nd in enumerate(nodes):
        if i > 0:
            a = nodes[i - 1]
            ta, tb = np.asarray(a.tcp, dtype=float), np.asarray(nd.tcp, dtype=float)
            from scipy.spatial.transform import Rotation
            dang = (Rotation.from_rotvec(tb[3:]) * Rotation.from_rotvec(ta[3:]).inv()).magnitude()
            n = int(np.ceil(max(np.linalg.norm(tb[:3] - ta[:3]) / step, dang / rot_step, 1.0)))
            if n > 1:
                for j, pose in enumerate(_edge_poses(setup, a, nd, n), start=1):
                    q = kin.ik(pose_to_matrix(pose), q_prev, tol=tol, max_iter=200)
                    if q is None:
                        return None
                    Q.append(q)
                    idx.append(i)
                    ts.append(i - 1 + j / n)
                    q_prev = q
        q = kin.ik(pose_to_matrix(nd.tcp), q_prev if i else np.asarray(nd.q, dtype=float), tol=tol, max_iter=200)
        if q is None:
            return None
        Q.append(q)
        idx.append(i)
        ts.append(float(i))
        q_prev = q
    return np.array(Q), np.array(idx), np.array(ts)
