"""Runs one placement job: the supervisor's states driving the control loop, vision and the planner.

Dry run (default on the mock cell): one deterministic loop on the lock-step
``SimClock``. Each control period it ticks the 500 Hz ``ControlLoop`` (ruckig ->
safety gate -> servoJ) and checks the monitors; when a camera frame is due the
mock camera renders the simulated strip, perception runs on the frame and the
closed loop decides. Nothing depends on the wall clock, so the same job, config
and seed give the same session.

``realtime=True``: the control loop runs in its own thread on the wall clock
(``ControlLoop.run_realtime``), perception in another (``VisionWorker``), and the
supervisor in the caller's thread reads the latest estimate with its frame
timestamp from a shared slot; an estimate older than ``perception.max_age`` is
never acted on.

``parts.wire`` (``--wire``, real time only): the 500 Hz loop and the driver run in a
``drivers.control_process.ControlProcess`` child; ``WireLoop``/``WireStreamer``/``WireRobot``
give the supervisor, the vision thread and the simulated world the same view of it through the
shared-memory mailbox (plans go down as joint waypoint lists, streamed rest to rest by ruckig).

Logging goes through ``SessionWriter`` (its own thread); the control loop never
logs.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cell.closed_loop import ClosedLoop, Decision, LoopParams, Verdict, accuracy_error, period_fraction
from cell.supervisor import PLACING, STAGE_EVENT, STAGE_STATE, Event, State, Supervisor, Transition
from cell.tracking import PlanStreamer, paths_from_nodes

RETREAT_HEIGHT = 0.05   # m, straight up after the release
LAID_FIT_RMS = 0.002    # m: a fit of the released strip this close to its mask gives its tip


class CellFault(Exception):
    """A condition that ends the job in FAULT (with the event that reports it)."""

    def __init__(self, event: Event, reason: str):
        super().__init__(reason)
        self.event = event
        self.reason = reason


class OperatorStop(Exception):
    """Ctrl-C or a stop request: bring the arm to rest and ABORT."""


@dataclass
class CellParts:
    """Everything a run needs, built from the config (``build_parts``) or given by a test."""

    clock: object
    robot: object              # the driver (state, connect, reset); commands go through ``gated``
    gated: object              # safety.gate.GatedRobot: the only path for commands
    gripper: object
    camera: object
    kin: object                # planning.ur5e.UR5e
    perception: object         # .process(frame, planned_node, job) -> Estimate
    planner_factory: Callable  # job -> Planner with .plan() and .replan(observed)
    loop_params: LoopParams
    monitors: object | None = None   # safety.monitors.MonitorSet: .check(now, state, camera_t, stats)
    world: object | None = None      # dry run: the simulated strip (placement report)
    camera_model: object | None = None
    geometry: object | None = None   # planning.frames.CellGeometry (registered tray pose on the real cell)
    camera_monitor: object | None = None   # safety.monitors.CameraStalenessMonitor, while placing
    provenance: dict = field(default_factory=dict)
    checks: dict = field(default_factory=dict)   # connect-check results (name -> "ok" | reason)
    wire: object | None = None       # drivers.control_process.ControlProcess: the 500 Hz loop in a child
    close: Callable[[], None] = lambda: None


@dataclass
class RunResult:
    state: State
    reason: str
    success: bool
    elapsed: float                 # s on the run's clock, START to the end
    recoveries: int
    placement_error: float | None  # m, tip to target along the plane (nan when unknown)
    placement: dict = field(default_factory=dict)   # the simulated strip's report (dry run)
    transitions: list = field(default_factory=list)
    frames: int = 0
    session: str = ""

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["state"] = self.state.value
        d["transitions"] = [t.to_json() if hasattr(t, "to_json") else t for t in self.transitions]
        return d


class LatestEstimate:
    """The vision side's latest estimate with its frame timestamp, shared with the supervisor."""

    def __init__(self):
        self._lock = threading.Lock()
        self._item = None
        self.seq = 0

    def publish(self, frame_t: float, item) -> None:
        with self._lock:
            self._item = (frame_t, item)
            self.seq += 1

    def latest(self):
        with self._lock:
            return self.seq, self._item


@dataclass
class Status:
    """What the live status line shows."""

    state: str = "IDLE"
    stage: int = 0
    progress: float = 0.0
    error: float = math.nan
    eps: float = math.nan
    fps: float = 0.0
    loop_p99_us: float = math.nan
    loop_missed: int = 0
    recoveries: int = 0
    t: float = 0.0
    lockstep: bool = False    # dry run on the simulated clock: no period error to show


def _finite(x) -> bool:
    try:
        return bool(np.all(np.isfinite(np.asarray(x, dtype=float))))
    except (TypeError, ValueError):
        return False


def observed_state(est, node):
    """The re-planner's ObservedState from an estimate (stage 1: the gripper pose of the nearest node)."""
    from planning.plan import ObservedState
    obs = getattr(est, "observed", None)
    if isinstance(obs, ObservedState):
        return obs
    d = obs if isinstance(obs, dict) else {}
    stage = int(d.get("stage", getattr(est, "stage", 0)) or 0)
    if stage in (2, 3):
        try:
            base = d.get("base", getattr(est, "base", None))
            return ObservedState(stage=stage, k=float(d.get("k", est.k)), Ltilde=float(d.get("Ltilde", est.Ltilde)),
                                 phi0=float(d.get("phi0", base[2])), l=float(d.get("l", est.l) or 0.0),
                                 base=tuple(float(v) for v in base))
        except (TypeError, ValueError, IndexError):
            pass
    # stage I (the hanging strip is straight: its state is the gripper pose) or an unusable estimate
    return ObservedState.from_node(node)


def planned_job_for_length(job, measured: float | None, rc) -> tuple:
    """LOAD's job: planned with the measured hanging length (the job's when not measured) less
    ``rc.press_margin`` of it, so that at the touch the true strip is pressed onto the tray by up
    to that margin rather than hanging above it; (job, cause for the log)."""
    L_f = job.dlo.free_length
    base = L_f if measured is None else float(measured)
    planned = base * (1.0 - rc.press_margin)
    new = dataclasses.replace(job, dlo=dataclasses.replace(job.dlo, length=planned + job.dlo.grasp_length))
    seen = "not measured" if measured is None else f"{measured:.4f} m"
    off = measured is not None and abs(measured - L_f) > rc.length_tolerance * L_f
    cause = (f"hanging length {seen} (job {L_f:.4f} m{', corrected' if off else ''}); planned "
             f"{planned:.4f} m ({rc.press_margin * 100:.1f} % press margin)")
    return new, cause


class CellRun:
    """One job on one cell; ``run()`` returns a RunResult and always leaves the arm at rest."""

    def __init__(self, job, cfg, parts: CellParts, session=None, *, realtime: bool = False,
                 confirm: Callable[[str], bool] | None = None, on_status: Callable[[Status], None] | None = None,
                 faults: list | None = None):
        from drivers.control_loop import ControlLoop
        from planning.motion import JointStreamer

        self.job = job
        self.cfg = cfg
        self.p = parts
        self.session = session
        self.realtime = realtime
        self.confirm = confirm
        self.on_status = on_status
        self.clock = parts.clock
        self.sup = Supervisor(clock=self.clock.now, on_transition=self._on_transition)
        c = cfg.control
        kin = parts.kin
        scale = c.speed_scale
        js = JointStreamer(dof=6, dt=1.0 / c.rate_hz, v_max=np.asarray(kin.v_max) * scale,
                           a_max=np.asarray(kin.a_max) * scale)
        self.streamer = PlanStreamer(js, kin=kin, tcp_speed=float(cfg.limits.get("tcp_speed", 0.25)) * 0.7,
                                     settled=self._settled)
        # the loop kicks the controller's watchdog every cycle: if the link or the loop dies, the
        # controller stops the arm by itself
        self.loop = ControlLoop(parts.gated, self.streamer, self.clock, period=1.0 / c.rate_hz,
                                lookahead=c.lookahead, gain=c.gain, kick_watchdog=True)
        self.wire = parts.wire is not None
        if self.wire:
            # the loop runs in the ControlProcess child (its own GIL); read and command it there
            self.streamer = WireStreamer(parts.wire)
            self.loop = WireLoop(parts.wire, parts.robot, 1.0 / c.rate_hz)
        self.closed = ClosedLoop(parts.loop_params)
        self.status = Status(eps=parts.loop_params.eps)
        self.shared = LatestEstimate()
        self.plan = None
        self.planner = None
        self.recoveries = 0
        self.frames = 0
        self.stop_requested = ""
        self.faults = list(faults or [])   # (when, fn, name): injected faults (tests, bench)
        self._last_frame_index = -1
        self._last_frame_t = -math.inf
        self._frame_digest = None
        self._frozen_count = 0
        self._n_ticks = 0
        self._frozen_since = -math.inf
        self._last_good_estimate_t = -math.inf
        self._last_estimate = None
        self._frame_seen = None              # (frame, planned node, estimate) of the latest decision
        self._last_decision: Decision | None = None
        # the hanging strip as LOAD measured it, and the transport's watch on it (_grasp_slip)
        self._loaded_length: float | None = None
        self._loaded_centreline: float | None = None
        self._slip_run = 0
        self._slid = ""                      # why RECOVER must re-measure the length ("" otherwise)
        self._t_start = 0.0
        self._next_state_log = -math.inf
        self._fps_window: list[float] = []
        self._status_wall = 0.0
        self._vision_thread = None
        self._control_thread = None
        self._stop_event = threading.Event()

    # ------------------------------------------------------------------ recording
    def _on_transition(self, tr: Transition) -> None:
        self.status.state = tr.dst.value
        if self.session is not None:
            level = "error" if tr.dst in (State.FAULT,) else "warning" if tr.dst in (
                State.RECOVER, State.ABORT, State.PAUSED) else "info"
            self.session.log(tr.t, level, f"{tr.src.value} -> {tr.dst.value} on {tr.event.value}: {tr.cause}")
            self.session.write("/cell/events", tr.t, {"kind": "transition", **tr.to_json()})
        self._push_status(force=True)

    def _event(self, kind: str, **data) -> None:
        if self.session is not None:
            t = self.clock.now()
            self.session.write("/cell/events", t, {"kind": kind, "t": t, **data})

    def _push_status(self, force: bool = False) -> None:
        if self.on_status is None:
            return
        w = time.monotonic()
        if force or w - self._status_wall > 0.2:
            self._status_wall = w
            s = self.status
            s.t = self.clock.now() - self._t_start
            s.recoveries = self.recoveries
            if self.loop.stats.n > 10 and self.realtime:
                summ = self.loop.stats.summary()
                s.loop_p99_us, s.loop_missed = summ.p99 * 1e6, summ.missed
            s.lockstep = not self.realtime
            self.on_status(s)

    def _log_state(self, force: bool = False) -> None:
        if self.session is None:
            return
        now = self.clock.now()
        if not force and now < self._next_state_log:
            return
        self._next_state_log = now + 1.0 / self.cfg.session.state_rate_hz
        st = self.loop.last_state
        if st is not None:
            self.session.write("/robot/state", now, {
                "t": st.t, "q": st.q, "dq": st.dq, "tcp_pose": st.tcp_pose, "tcp_speed": st.tcp_speed,
                "tcp_force": st.tcp_force, "robot_mode": st.robot_mode, "safety_mode": st.safety_mode,
                "safety_status_bits": st.safety_status_bits, "runtime_state": st.runtime_state})
            from planning.frames import pose_to_matrix
            self.session.transform(now, "base", "tcp", pose_to_matrix(st.tcp_pose))
        cmd = self.loop.last_command
        if cmd is not None:
            self.session.write("/robot/command", now, {"q": cmd[0], "dq": cmd[1], "done": bool(cmd[3]),
                                                       "node": self.streamer.node_index(),
                                                       "fraction": self.streamer.fraction()})

    # ------------------------------------------------------------------ time and safety
    def _check_stop(self) -> None:
        if self.stop_requested:
            raise OperatorStop(self.stop_requested)

    def _inject_due(self) -> None:
        """Test and bench hooks: (when, fn, name) with when a sim time or a predicate on this run."""
        if not self.faults:
            return
        now = self.clock.now()
        for item in list(self.faults):
            when, fn, name = item
            if (when(self) if callable(when) else now >= when):
                self.faults.remove(item)
                self._event("fault_injected", name=name, at=now)
                fn()

    def _check_safety(self) -> None:
        """Loop faults and monitor trips -> SAFETY_TRIP / LINK_LOST (raised as CellFault)."""
        fault = self.loop.fault
        if fault:
            low = fault.lower()
            ev = Event.LINK_LOST if ("link" in low or "connection" in low or low.startswith("control process")) \
                else Event.SAFETY_TRIP
            raise CellFault(ev, fault)
        t_frame = self._camera_t()
        mon = self.p.monitors
        if mon is not None and self.loop.last_state is not None:
            trip = mon.check(self.clock.now(), self.loop.last_state, t_frame, self.loop.stats)
            if trip is not None:
                reason = getattr(trip, "reason", str(trip))
                kind = str(getattr(trip, "kind", "")).lower()
                link = kind in ("link_lost", "state_stale", "camera_stale")
                raise CellFault(Event.LINK_LOST if link else Event.SAFETY_TRIP, reason)
        cam = self.p.camera_monitor
        if cam is not None and self.sup.state in PLACING | {State.RECOVER}:
            t_cam = t_frame if math.isfinite(t_frame) else None
            trip = cam.check(self.clock.now(), None, t_cam, None)
            if trip is not None:
                raise CellFault(Event.LINK_LOST, f"camera: {trip.reason}")

    def _camera_t(self) -> float:
        """Capture time of the newest camera frame. Lock-step: the last frame perception took. Real
        time: the camera's own newest frame where it tells one, so a slow perception step (the
        vision thread busy with an older frame) is not taken for a camera that stopped; a stale
        estimate is the closed loop's business (perception.max_age)."""
        t = self._last_frame_t
        newest = getattr(self.p.camera, "newest_t", None) if self.realtime else None
        if newest is not None:
            tn = newest()
            if tn is not None and tn > t:
                t = float(tn)
        return t

    def _tick(self) -> None:
        """One control period (dry run) or a short wait (real time), then the safety checks."""
        self._check_stop()
        self._inject_due()
        w = self.p.world
        if self.realtime:
            time.sleep(0.005)
        else:
            self.clock.sleep_until(self.clock.now() + self.loop.period)
            self.loop.tick()
            self._n_ticks += 1
        # the simulated strip follows the arm's actual path (dry run; every 10 ms as in lock-step):
        # left to the camera's frames it would move along chords of the path and push on the strip
        if w is not None and hasattr(w, "follow") and (self.realtime or self._n_ticks % 5 == 0):
            w.follow()
        self._check_safety()
        self._log_state()

    def _settled(self) -> bool:
        """The measured arm on the streamer's command and (nearly) still: called from the loop."""
        st = self.loop.last_state if hasattr(self, "loop") else None
        return (st is not None and float(np.max(np.abs(st.dq))) < 10 * self.cfg.control.rest_speed
                and float(np.max(np.abs(np.asarray(st.q) - self.streamer.js.q))) < 2e-5)

    def _at_rest(self) -> bool:
        """Measured joint speeds below rest_speed and the arm on the streamer's (stopped) command."""
        st = self.loop.last_state
        return (st is not None and self.streamer.idle()
                and float(np.max(np.abs(st.dq))) < self.cfg.control.rest_speed
                and float(np.max(np.abs(np.asarray(st.q) - self.streamer.js.q))) < 5e-4)

    def _wait(self, cond: Callable[[], bool], timeout: float, what: str, vision: bool = False) -> None:
        t_end = self.clock.now() + timeout
        while not cond():
            if self.clock.now() > t_end:
                raise CellFault(Event.SAFETY_TRIP, f"{what}: not done after {timeout:.1f} s")
            self._tick()
            if vision:
                self._vision_step(act=False)

    def _move_to(self, q, what: str, timeout: float = 60.0) -> None:
        self.streamer.goto(q, self.streamer.js.q)
        self._wait(lambda: not self.streamer.pending and self.streamer.finished(), timeout, what)
        self._wait(self._at_rest, self.cfg.recovery.rest_timeout, f"{what}: settle")

    def _to_rest(self, timeout: float | None = None) -> bool:
        """Decelerate to rest with ruckig; True once the measured arm is at rest.

        After a trip the loop streams nothing: the controller's own stop brings the arm to rest,
        and this only watches the state (False when the link is gone or the timeout passes)."""
        self.streamer.stop()
        limit = timeout or self.cfg.recovery.rest_timeout
        t_end = self.clock.now() + limit
        # wire: the window runs on the state stream's clock (see StreamWindow); the deadline above
        # is only the lock-step clock's
        window = StreamWindow(limit, time.monotonic()) if self.wire else None
        while window.open(time.monotonic(), self._stream_t()) if window else self.clock.now() < t_end:
            if self.realtime:
                time.sleep(0.005)
            else:
                self.clock.sleep_until(self.clock.now() + self.loop.period)
                self.loop.tick()
                try:
                    self._vision_step(act=False)   # frames keep arriving (and are logged) while stopping
                except CellFault:
                    pass
            if self.loop.fault:
                if self.wire and self.loop.fault.startswith("control process"):
                    # dead or hung: what it published last is not the arm now, unless it exited on
                    # its own after stopping the arm (SIGTERM/SIGHUP)
                    st = self.p.wire.final_state()
                    return st is not None and float(np.max(np.abs(st.dq))) < self.cfg.control.rest_speed
                try:
                    st = self.p.robot.state()
                except (ConnectionError, OSError):
                    return False
                if float(np.max(np.abs(st.dq))) < self.cfg.control.rest_speed:
                    return True
                continue
            if self.streamer.idle() and self._at_rest():
                return True
        return False

    def _stream_t(self) -> float | None:
        """The controller timestamp (host clock) of the newest state the control process published."""
        st = self.loop.last_state
        return None if st is None else float(st.t)

    # ------------------------------------------------------------------ vision
    def _planned_node(self, q_meas=None):
        """The plan node to compare with: the one nearest the measured arm near the track's index."""
        if self.plan is None:
            return None
        nodes = self.plan.nodes
        i = min(self.streamer.node_index(), len(nodes) - 1)
        if q_meas is None:
            return nodes[i]
        lo, hi = max(0, i - 8), min(len(nodes), i + 2)
        qs = np.array([n.q for n in nodes[lo:hi]], dtype=float)
        j = int(np.argmin(np.linalg.norm(qs - np.asarray(q_meas, dtype=float), axis=1)))
        return nodes[lo + j]

    def _encode(self, image):
        import cv2
        s = self.cfg.session
        if s.image_format == "png":
            ok, buf = cv2.imencode(".png", image)
        else:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, s.jpeg_quality])
        if not ok:
            return None, image
        data = buf.tobytes()
        # perception sees exactly what is logged, so replay reproduces its decisions
        return data, cv2.imdecode(buf, cv2.IMREAD_COLOR)

    def _new_frame(self):
        frame = self.p.camera.latest()
        if frame is None or frame.index == self._last_frame_index:
            return None
        self._last_frame_index = frame.index
        if frame.t <= self._last_frame_t:
            return None  # a repeated timestamp is not a new observation
        img = np.ascontiguousarray(frame.image)
        digest = hash(img[::3, ::3].tobytes())
        if digest == self._frame_digest:
            self._frozen_count += 1
        else:
            self._frozen_count, self._frozen_since = 0, frame.t
        self._frame_digest = digest
        self._last_frame_t = frame.t
        return frame

    def _check_frozen(self) -> None:
        """While the arm moves, identical frames (new timestamps, same pixels) mean a stuck camera:
        a real sensor's noise never repeats an image."""
        limit = float(self.cfg.limits.get("camera_timeout", 0.5))
        if self._frozen_count >= 2 and self._last_frame_t - self._frozen_since > limit:
            raise CellFault(Event.LINK_LOST, f"camera frozen: {self._frozen_count + 1} identical frames over "
                                             f"{self._last_frame_t - self._frozen_since:.2f} s")

    def _perceive(self, frame, node, job=None, record: bool = True):
        """Perception of one frame against ``node`` (for ``job``, the cell's own by default); with
        ``record`` the frame (and on the dry run the strip's truth) goes into the session."""
        data, img = self._encode(frame.image)
        f2 = dataclasses.replace(frame, image=img) if dataclasses.is_dataclass(frame) else frame
        t0 = time.perf_counter()
        try:
            est = self.p.perception.process(f2, node, self.job if job is None else job)
        except Exception as e:  # perception must not crash the cell: the frame is unusable
            est = None
            self._event("perception_error", frame=int(frame.index), error=f"{type(e).__name__}: {e}")
        dt = time.perf_counter() - t0
        if not record:
            return est, dt
        self.frames += 1
        w = time.monotonic()
        self._fps_window = [x for x in self._fps_window if w - x < 2.0] + [w]
        self.status.fps = (len(self._fps_window) - 1) / max(1e-6, self._fps_window[-1] - self._fps_window[0]) \
            if len(self._fps_window) > 1 else 0.0
        if self.session is not None and data is not None:
            self.session.image(frame.t, data, self.cfg.session.image_format, int(frame.index))
            w = self.p.world
            if w is not None and getattr(w, "grasped", False):
                self.session.write("/sim/truth", frame.t, {"frame": int(frame.index), "shape": w.strip.shape(),
                                                           "gripper": w.gripper_pose,
                                                           "slip": float(w.strip.slip_total)})
        return est, dt

    def _est_fields(self, est) -> tuple[dict, float, str]:
        if est is None:
            return {}, 0.0, "no estimate"
        errors = dict(getattr(est, "errors", {}) or {})
        conf = getattr(est, "confidence", 0.0)
        return errors, conf, getattr(est, "reason", "") or ""

    def _record_estimate(self, frame, node, est, dec: Decision | None, latency: float) -> None:
        if self.session is None:
            return
        t = frame.t
        errors, conf, reason = self._est_fields(est)
        shape = None if est is None else getattr(est, "shape", None)
        obs = None if est is None else getattr(est, "observed", None)
        self.session.write("/vision/estimate", t, {
            "frame": int(frame.index), "t": t, "stage": getattr(est, "stage", None),
            "k": getattr(est, "k", None), "s0": getattr(est, "s0", None), "Ltilde": getattr(est, "Ltilde", None),
            "l": getattr(est, "l", None), "base": getattr(est, "base", None), "shape": shape,
            "observed": dataclasses.asdict(obs) if dataclasses.is_dataclass(obs) else obs,
            "confidence": conf, "reason": reason, "latency": latency,
            "centreline_length": getattr(est, "centreline_length", None),
            "timings": getattr(est, "timings", None),
            "planned_node": None if node is None else node.to_json(),
            "plan_generation": self.streamer.generation})
        self.session.write("/vision/errors", t, {
            "frame": int(frame.index), **{k: float(v) if v is not None else None for k, v in errors.items()},
            "weighted": None if dec is None else dec.error, "eps": self.closed.params.eps,
            "verdict": None if dec is None else dec.verdict.value, "run": None if dec is None else dec.run,
            "decision_reason": "" if dec is None else dec.reason, "state": self.sup.state.value,
            "decided_at": self.clock.now() if dec is not None else None,
            "plan_generation": self.streamer.generation,
            "stage": None if node is None else int(node.stage)})
        self.session.shapes(t, None if node is None else np.asarray(node.shape),
                            None if shape is None or not _finite(shape) else np.asarray(shape))

    def _vision_step(self, act: bool = True) -> Decision | None:
        """Dry run: perceive the frame due now (if any); act: feed the closed loop."""
        if self.realtime:
            return self._consume_shared(act)
        frame = self._new_frame()
        if frame is None:
            return None
        st = self.loop.last_state
        node = self._planned_node(None if st is None else st.q)
        est, dt = self._perceive(frame, node)
        return self._decide(frame, node, est, dt, act)

    def _decide(self, frame, node, est, latency: float, act: bool) -> Decision | None:
        dec = None
        self._frame_seen = (frame, node, est)
        if act and node is not None:
            errors, conf, reason = self._est_fields(est)
            dec = self.closed.update(self.clock.now(), frame.t, errors, conf, reason,
                                     planned_k=float(node.k), planned_stage=int(node.stage),
                                     planned_q=period_fraction(node))
            self._last_decision = dec
            if dec.verdict in (Verdict.OK, Verdict.HIGH, Verdict.RECOVER):
                self._last_good_estimate_t = frame.t
                self._last_estimate = est
                self.status.error = dec.error
            elif dec.verdict is Verdict.UNUSABLE:
                self._event("estimate_rejected", frame=int(frame.index), reason=dec.reason)
            if dec.verdict is not Verdict.STALE:
                self._note_tip(frame, node, est, dec.error)
        self._record_estimate(frame, node, est, dec, latency)
        return dec

    # realtime: the vision worker publishes (frame, node, est, latency); the supervisor consumes
    def _vision_worker(self) -> None:
        try:
            self._vision_loop()
        except (ConnectionError, RuntimeError) as e:
            # the control process died under a frame (the simulated camera reads the arm through it):
            # the supervisor raises it as the FAULT that names the child
            f = self._child_death(e)
            if f is None:
                raise
            self.shared.publish(math.nan, ("fault", f))

    def _vision_loop(self) -> None:
        while not self._stop_event.is_set():
            try:
                frame = self._new_frame()
            except CellFault as e:
                self.shared.publish(math.nan, ("fault", e))
                return
            if frame is None:
                time.sleep(0.002)
                continue
            st = self.loop.last_state
            node = self._planned_node(None if st is None else st.q)
            if node is None:
                # nothing planned to compare with (HOME, LOAD, PLAN): the frame is passed on
                # unperceived; LOAD perceives it against the hanging node itself
                self.shared.publish(frame.t, (frame, None, None, 0.0))
                continue
            est, dt = self._perceive(frame, node)
            self.shared.publish(frame.t, (frame, node, est, dt))

    def _consume_shared(self, act: bool) -> Decision | None:
        seq, item = self.shared.latest()
        if item is None or seq == getattr(self, "_consumed_seq", 0):
            return None
        self._consumed_seq = seq
        _, payload = item
        if payload[0] == "fault":
            raise payload[1]
        frame, node, est, dt = payload
        if node is None:
            return None             # an unperceived frame (no plan yet): nothing to decide
        return self._decide(frame, node, est, dt, act)

    # ------------------------------------------------------------------ states
    def _connect(self) -> None:
        p = self.p
        checks = {}
        try:
            if not getattr(p.robot, "connected", False):
                p.robot.connect()
            st = p.robot.state()
        except ConnectionError as e:
            raise CellFault(Event.CONNECT_FAILED, f"robot: {e}")
        from drivers.robot import describe_stop
        why = describe_stop(st.safety_mode, st.safety_status_bits, st.runtime_state, st.connected)
        checks["robot safety mode normal, program running"] = why or "ok"
        try:
            p.gripper.connect()
            p.gripper.activate()
            gs = p.gripper.state()
            checks["gripper activated"] = "ok" if gs.activated and not gs.fault else f"fault {gs.fault}"
        except Exception as e:
            checks["gripper activated"] = f"{type(e).__name__}: {e}"
        try:
            p.camera.start()
            t_end = self.clock.now() + 2.0
            fr = None
            while self.clock.now() < t_end:
                fr = p.camera.latest()
                if fr is not None:
                    break
                self.clock.sleep_until(self.clock.now() + 0.01) if not self.realtime else time.sleep(0.01)
            checks["camera frames arriving"] = "ok" if fr is not None else "no frame within 2 s"
        except Exception as e:
            checks["camera frames arriving"] = f"{type(e).__name__}: {e}"
        checks.update(p.checks)
        self.p.checks = checks
        self._event("connect_checks", checks=checks)
        bad = {k: v for k, v in checks.items() if v != "ok"}
        if bad:
            raise CellFault(Event.CONNECT_FAILED, "; ".join(f"{k}: {v}" for k, v in bad.items()))
        self.loop.sync_from_robot()
        self._start = self._start_q()   # warm the stage tables and IK before the loop thread runs
        if self.realtime:
            # threads share the GIL: switch often so the 500 Hz loop (or, with the loop in its own
            # process, the vision thread) gets its turns while the supervisor plans
            sys.setswitchinterval(0.0005)
        if self.realtime and not self.wire:
            self._control_thread = self.loop.start_thread(self._stop_event, priority=None, lock_memory=False)
        if self.realtime:
            self._vision_thread = threading.Thread(target=self._vision_worker, name="vision", daemon=True)
            self._vision_thread.start()
        try:
            self.p.gated.set_watchdog(self.cfg.control.watchdog_hz)
        except ConnectionError as e:
            raise CellFault(Event.CONNECT_FAILED, f"robot watchdog: {e}")

        self.sup.fire(Event.CONNECTED, "; ".join(checks))

    def _start_q(self):
        """Joint angles of the job's start pose (the gripper holding the hanging strip)."""
        from planning.stages import Setup, nodes_from_batch, stage1
        setup = Setup(self.job, self.p.geometry or self.cfg.geometry)
        s = self.job.start
        batch = stage1(setup, np.array([[s.x, s.y, s.z, s.yaw]]))
        node = nodes_from_batch(setup, batch)[0]
        from planning.frames import pose_to_matrix
        st = self.loop.last_state
        q = self.p.kin.ik(pose_to_matrix(node.tcp), np.asarray(st.q if st is not None else self.p.kin.HOME_Q))
        if q is None:
            raise CellFault(Event.SAFETY_TRIP, "home: the job's start pose is out of reach")
        node.q = list(q)
        return np.asarray(q), node

    def _home(self) -> None:
        q, self._start_node = self._start
        if self.confirm is not None and not self.confirm(
                f"first motion: move to the job's start pose (q = {np.round(q, 3).tolist()})"):
            raise OperatorStop("operator declined the first motion")
        self._move_to(q, "home")
        self.sup.fire(Event.HOMED, "at the start pose")

    def _load(self) -> None:
        g = self.p.gripper
        gc = self.cfg.raw.get("gripper", {}) or {}
        force, speed = int(gc.get("force", 20)), int(gc.get("speed", 128))
        g.open()
        self._wait(lambda: not g.state().moving, 5.0, "gripper open")
        world = self.p.world
        if world is not None and hasattr(world, "insert"):
            world.insert()          # the dry run's operator puts the strip between the fingers
        elif self.confirm is not None and not self.confirm("insert the strip between the open fingers"):
            raise OperatorStop("operator did not insert the strip")
        g.close(force=force, speed=speed)
        self._wait(lambda: not g.state().moving, 5.0, "gripper close")
        gs = g.state()
        if not gs.object_detected:
            self.sup.fire(Event.LOAD_FAILED, f"no object detected (pos {gs.pos}, status {gs.object_status})")
            return
        # the job's appearance from the strip hanging at the stage-I node (vision/adapt_load.py),
        # before the length: a food the models never saw then still segments
        from vision.adapt_load import at_load as adapt_at_load
        adapted = adapt_at_load(self)
        # hanging length from vision: the strip seen against the straight stage-I node
        measured = self._measure_length()
        self._loaded_length, self._slip_run = measured, 0
        L_f = self.job.dlo.free_length
        self.job, cause = planned_job_for_length(self.job, measured, self.cfg.recovery)
        # replay reads planned_now: perception sees this job from here on
        self._event("length_measured", planned=L_f, measured=measured, planned_now=self.job.dlo.free_length,
                    corrected=measured is not None and abs(measured - L_f) > self.cfg.recovery.length_tolerance * L_f)
        cause += adapted + self._pick_bow()
        if self.cfg.recovery.measure_stiffness:     # EI from the cantilever sag: PLAN plans with it
            from cell.measure_stiffness import at_load
            cause += at_load(self)
        self.sup.fire(Event.LOADED, cause)

    def _pick_bow(self) -> str:
        """The strip's natural curl from LOAD's hanging frames (cell/curl.py): where it opposes the
        bow the plan will take, the wrist turns by pi (the plane then sees the curl mirrored) and
        every plan from here on is made for the turned tool. Recorded as ``curl_measured``."""
        from cell import curl as C
        views = getattr(self, "_load_views", [])
        est = None
        if views:
            try:
                est = C.estimate([v[0] for v in views], [v[1] for v in views], self.job.dlo, self.job.surface)
            except (ValueError, ArithmeticError, RuntimeError) as e:
                self._event("curl_measured", error=f"{type(e).__name__}: {e}")
        dec = C.decide(est, self.job.direction)
        geo = self.p.geometry or self.cfg.geometry
        turned = dec.action == "mirror" and geo is not None
        if turned:
            geo = dataclasses.replace(geo, tool_turned=not geo.tool_turned)
            self.p.geometry = geo
            self.p.planner_factory = C.turned_factory(self.p.planner_factory, geo)
            self._move_to(self._turned_start(), "wrist turn (the strip mirrored in the plane)")
            # look again (fresh frames for the monitors): the plane must now see the curl mirrored
            self._measure_length()
            try:
                after = C.estimate([v[0] for v in self._load_views], [v[1] for v in self._load_views],
                                   self.job.dlo, self.job.surface) if self._load_views else None
            except (ValueError, ArithmeticError, RuntimeError):
                after = None
            self._event("curl_after_turn", **({} if after is None else after.to_json()))
        # the curled tip hangs off the gripper's vertical and touches down there: the plan aims at
        # the target that much the other way (seen mirrored after the turn)
        off = 0.0 if est is None or not math.isfinite(est.tip_offset) else float(est.tip_offset)
        self._touch_offset = -off if turned else off
        self._bow_decision = dec
        # perception's fit gives the curled tip the curvature it has with no moment on it; a curl
        # within its noise of straight is no curl (its sign is the noise's)
        self._set_rest_curvature(0.0 if dec.action == "unresolved" else dec.curl_in_plane)
        if self.cfg.recovery.aim_touch and not getattr(self, "_touch_aimed", False):
            # every plan from here on pins the tip where it touches
            self._touch_aimed = True
            self.p.planner_factory = C.aimed_factory(self.p.planner_factory, self._touch_aim)
        self._event("curl_measured", **({} if est is None else est.to_json()), decision=dec.action,
                    curl_in_plane=dec.curl_in_plane, planned_bow=dec.planned_bow, reason=dec.reason,
                    tool_turned=bool(geo is not None and geo.tool_turned), touch_offset=self._touch_offset)
        return f"; {dec.reason}"

    def _set_rest_curvature(self, curl_in_plane: float) -> None:
        """Tell perception the held strip's natural curl as the plane now sees it (rad over the
        strip's length, cell/curl.py; the wrist turned by pi sees it mirrored): its estimates of a
        curled strip then give the tip (free or pinned, no moment on it) the curl's curvature."""
        c = float(curl_in_plane) if curl_in_plane is not None and math.isfinite(curl_in_plane) else 0.0
        self._curl_in_plane = c
        setter = getattr(self.p.perception, "set_rest_curvature", None)
        if setter is not None:
            kappa0 = c / float(self.job.dlo.length)
            setter(kappa0)
            # the frames perceived from the next one on see it (a replay applies it there)
            self._event("rest_curvature", curl_in_plane=c, kappa0=kappa0, after_frame=int(self._last_frame_index))

    def _measure_length(self, at_load: bool = True, frames: int = 3, window: float = 1.0) -> float | None:
        """The hanging length vision sees with the arm at rest: the median over up to ``frames``
        usable frames within ``window`` s of the distance from the finger exit point (forward
        kinematics of the measured joints) to the estimated tip; None if no frame is usable. At LOAD
        (the arm at the start pose) a frame doubted against the job's elastica is perceived again as
        the length its centreline shows (a strip much longer than the job says); at rest on the plan
        after a grasp slip every frame whose centreline is off the job's length is. The same frames' centreline length becomes the reference the
        transport's frames are compared with (_grasp_slip)."""
        vals, lines = [], []
        if at_load:
            self._load_views = []            # (shape, gripper pose) of the hanging strip: its curl
        for frame in self._fresh_frames(window, lambda: len(vals) < frames):
            st = self.loop.last_state
            at = self._start_node if at_load else self._planned_node(None if st is None else st.q)
            est, dt = self._perceive(frame, at)
            self._record_estimate(frame, at, est, None, dt)
            # LOAD keeps a usable estimate; at rest after a slip the job's length is the one in
            # doubt, and the fit to it pulls the tip toward it: look again as the centreline's length
            again = None if at_load and self._usable(est) else self._as_observed_length(frame, at, est)
            used = again if self._usable(again) else est
            L = self._hanging_length(used) if self._usable(used) else None
            if L is not None:
                vals.append(L)
                lines.append(float(getattr(est, "centreline_length", math.nan)))
                if at_load:
                    self._load_views.append((np.asarray(used.shape, dtype=float), self._gripper_pose_in_plane()))
        lines = [v for v in lines if math.isfinite(v)]
        self._loaded_centreline = float(np.median(lines)) if lines else None
        return float(np.median(vals)) if vals else None

    def _usable(self, est) -> bool:
        return est is not None and getattr(est, "confidence", 0.0) >= self.closed.params.min_confidence

    def _as_observed_length(self, frame, node, est):
        """A hanging strip longer or shorter than the job says fits the job's elastica badly, and
        perception doubts it: perceive the frame once more as a strip of the length its centreline
        shows (less the amount by which the centreline overshot the hanging length at LOAD, once
        known). Returns that estimate (None when the centreline says nothing new)."""
        L = float(getattr(est, "centreline_length", math.nan)) if est is not None else math.nan
        if self._loaded_centreline is not None and self._loaded_length is not None:
            L -= self._loaded_centreline - self._loaded_length     # how much longer LOAD saw the centreline
        dlo = self.job.dlo
        if not math.isfinite(L) or L <= 0.0 or abs(L - dlo.free_length) < 1e-3:
            return None
        job = dataclasses.replace(self.job, dlo=dataclasses.replace(dlo, length=L + dlo.grasp_length))
        again, _ = self._perceive(frame, node, job=job, record=False)
        return again

    def _gripper_in_plane(self) -> np.ndarray | None:
        """(x, y) of the finger exit point in the job's placement plane, from the measured joints."""
        st = self.loop.last_state
        geo = self.p.geometry or self.cfg.geometry
        if st is None or geo is None:
            return None
        from planning import frames
        T = np.linalg.inv(frames.base_T_plane(geo, self.job.plane)) @ self.p.kin.fk(np.asarray(st.q, dtype=float))
        return T[:2, 3] + geo.gripper.tcp_depth * T[:2, 2]      # the TCP z points from the fingers into the strip

    def _turned_start(self):
        """Joints of the start pose with the tool turned by pi: the last joint alone turns (the
        TCP's z is the wrist's axis), the way the planner's first plan will pick (nearest HOME)."""
        from planning.frames import pose_to_matrix
        _, self._start_node = self._start_q()
        kin = self.p.kin
        q_now = np.asarray(self.loop.last_state.q, dtype=float)
        T = pose_to_matrix(self._start_node.tcp)
        cands = []
        for turn in (math.pi, -math.pi):
            seed = q_now + np.array([0.0, 0.0, 0.0, 0.0, 0.0, turn])
            q = kin.ik(T, seed)
            if q is not None and np.max(np.abs(np.asarray(q) - seed)) < 1e-3:
                cands.append(np.asarray(q, dtype=float))
        if not cands:
            raise CellFault(Event.SAFETY_TRIP, "load: the start pose with the tool turned by pi is out of reach")
        q = min(cands, key=lambda c: float(np.linalg.norm(c - np.asarray(kin.HOME_Q, dtype=float))))
        self._start_node.q = list(q)
        return q

    def _gripper_pose_in_plane(self) -> np.ndarray:
        """(x, y, phi) of the finger exit point and the strip tangent there, from the measured joints."""
        st = self.loop.last_state
        geo = self.p.geometry or self.cfg.geometry
        from planning import frames
        T = np.linalg.inv(frames.base_T_plane(geo, self.job.plane)) @ self.p.kin.fk(np.asarray(st.q, dtype=float))
        t = -T[:3, 2]                                  # the TCP z points from the fingers into the strip
        p = T[:3, 3] - geo.gripper.tcp_depth * t
        return np.array([p[0], p[1], math.atan2(t[1], t[0])])

    def _hanging_length(self, est) -> float | None:
        """Distance from the finger exit point to the estimated tip (the hanging strip is straight)."""
        shape = np.asarray(getattr(est, "shape", []), dtype=float)
        grip = self._gripper_in_plane()
        if grip is None or shape.ndim != 2 or len(shape) < 2 or not _finite(shape):
            return None
        return float(np.linalg.norm(grip - shape[0, :2]))

    def _grasp_slip(self, dec) -> str | None:
        """Stage I: a grasp that gives way lets more of the strip hang. A frame whose centreline is
        longer than at LOAD by more than ``recovery.length_tolerance`` of the hanging length (and by
        no more than the grasped length: more could not have slid out) is perceived again as that
        length; if that estimate is usable and its hanging length is longer than LOAD's by the same
        margin, the frame counts. N such frames in a row: the strip slid in the fingers and the
        planned touch no longer fits it. A frame that cannot tell (no centreline length, or the
        longer look not usable) neither counts nor breaks the row: a slipped strip's frames are
        often the ones perception refuses (its end no longer where the fingers are)."""
        ref, base = self._loaded_centreline, self._loaded_length
        if dec is None or ref is None or base is None or dec.verdict is Verdict.STALE or self._frame_seen is None:
            return None
        frame, node, est = self._frame_seen
        if est is None:
            return None
        tol = self.cfg.recovery.length_tolerance * base
        L = float(getattr(est, "centreline_length", math.nan))
        if not math.isfinite(L):
            return None
        longer = tol < L - ref <= self.job.dlo.grasp_length + tol
        if longer:
            again = self._as_observed_length(frame, node, est)
            hang = self._hanging_length(again) if self._usable(again) else None
            if hang is None:
                return None
            longer = hang - base > tol
        self._slip_run = self._slip_run + 1 if longer else 0
        if self._slip_run < self.closed.params.n_frames:
            return None
        self._slip_run = 0
        return (f"the hanging strip looks {(L - ref) * 1e3:+.1f} mm longer than at LOAD for "
                f"{self.closed.params.n_frames} frame(s): it slid in the fingers")

    def _fresh_frames(self, window: float, wanted):
        """The frames taken from now on for ``window`` s of the cell's clock (at least 3 s on the
        wall clock, where each look costs a perception step: 0.1-0.3 s on 2 busy cores), while
        ``wanted()`` holds; on the wall clock none from before now (the vision thread's latest
        frame may predate the grasp)."""
        t_start = self.clock.now()
        t_end = t_start + (max(window, 3.0) if self.realtime else window)
        while self.clock.now() < t_end and wanted():
            self._tick()
            frame = self._new_frame() if not self.realtime else self._latest_frame_rt()
            if frame is None or (self.realtime and frame.t < t_start):
                continue
            yield frame

    def _latest_frame_rt(self):
        seq, item = self.shared.latest()
        if item is None or seq == getattr(self, "_consumed_seq", 0) or item[1][0] == "fault":
            return None
        self._consumed_seq = seq
        return item[1][0]

    def _plan(self) -> None:
        from planning.planner import PlanningError
        job = self._touch_job()
        self.planner = self.p.planner_factory(job)
        t0 = time.perf_counter()
        try:
            plan = self.planner.plan()
        except PlanningError as e:
            self.sup.fire(Event.PLAN_FAILED, f"no plan: {e}")
            return
        cause = f"planned {len(plan.nodes)} nodes in {time.perf_counter() - t0:.2f} s"
        if self.cfg.recovery.release_compensation:
            plan, note = self._compensate_release(plan, job)
            cause += note
        if not self._force_ok(plan):
            return
        if not self._bow_ok(plan, job, refuse=False):
            if self._plain_fallback():
                return self._plan()
            self.sup.fire(Event.PLAN_FAILED, self._bow_refusal)
            return
        # where the curled tip will touch down relative to the plan's pinned tip (m, plane x): the
        # plan aims the gripper that much the other way (_touch_job)
        # (a plan with meta.touch_return pins the tip where the curled tip touches: no offset)
        plan.meta["touch_offset"] = (float(getattr(self, "_touch_offset", 0.0) or 0.0)
                                     if job is not self.job and "touch_return" not in plan.meta else 0.0)
        self._start_plan(plan, cause)

    def _touch_aim(self) -> tuple:
        """(dx, dz) for PlannerSettings.touch_offset: where the curled tip hangs from the straight
        strip's (dx as LOAD measured it, dz from the rod for the measured curl); (0, 0) where
        ``_touch_job`` does not aim either."""
        from cell import curl as C
        dx = float(getattr(self, "_touch_offset", 0.0) or 0.0)
        if abs(dx) < C.TOUCH_SHIFT_MIN:
            return (0.0, 0.0)
        dec = getattr(self, "_bow_decision", None)
        curl = float(dec.curl_in_plane) if dec is not None and math.isfinite(dec.curl_in_plane) else 0.0
        memo = self.__dict__.setdefault("_hang_memo", {})
        if curl not in memo:
            memo[curl] = C.hang_offset(self.job.dlo, self.job.surface, curl)[1]
        return (dx, memo[curl])

    def _touch_job(self):
        """The job the plan aims with: a curled strip's tip hangs ``_touch_offset`` off the gripper's
        vertical (LOAD measured it), so the straight-strip plan aims that much the other way."""
        from cell import curl as C
        off = float(getattr(self, "_touch_offset", 0.0) or 0.0)
        if abs(off) < C.TOUCH_SHIFT_MIN:
            return self.job
        return C.touch_shifted(self.job, off)

    def _plain_fallback(self) -> bool:
        """Once: plan with the plain stage III search from here on (PlannerSettings.low_arc 0), a
        last resort: with the touch aimed for the measured curl (``_touch_aim``) the low-arc plans
        keep the bundled jobs' agreeing 0.03-0.3 rad curls stuck (0.0-0.15 mm, rod; aimed as for a
        straight strip they slid 1.6-17 mm); the plain plans roll stage II less far. False when
        already plain."""
        probe = self.p.planner_factory(self.job)
        if getattr(self, "_plain_planner", False) or float(getattr(probe.settings, "low_arc", 0.0)) <= 0.0:
            return False
        inner = self.p.planner_factory

        def plain(job):
            p = inner(job)
            return type(p)(job, p.geometry, p.kin, settings=dataclasses.replace(p.settings, low_arc=0.0))
        self.p.planner_factory = plain
        self._plain_planner = True
        self._event("bow_fallback", reason=self._bow_refusal, planner="low_arc 0 (the plain stage III search)")
        return True

    def _bow_ok(self, plan, job, refuse: bool = True) -> bool:
        """The continuation check (planning/continuation.py) for the curl LOAD measured: a measured
        curl (agreeing after the turn) must give the planned bow, or the plan is refused; a strip
        too straight to tell is checked with a small imperfection of either sign, through the
        recovery's wrist turn where it bows the other way (``_unpress``: a strip that picks the other
        bow twice is turned); where even that cannot guarantee the bow, the session says so."""
        from cell import curl as C
        from planning import continuation as K
        dec = getattr(self, "_bow_decision", None)
        if dec is None:
            return True
        true_job = job
        if self._loaded_length is not None:
            true_job = dataclasses.replace(job, dlo=dataclasses.replace(
                job.dlo, length=self._loaded_length + job.dlo.grasp_length))
        resolved = dec is not None and dec.action in ("keep", "mirror")
        cases = ([K.Case(f"measured curl {dec.curl_in_plane:+.3f} rad", dec.curl_in_plane)] if resolved else
                 [K.Case(f"straight, bow {b * 1e3:+.1f} mm", 0.0, b) for b in (C.STRAIGHT_BOW, -C.STRAIGHT_BOW)])
        try:
            rep = K.check(job, plan, cases, turn=not resolved, true_job=true_job, fail_fast=True)
        except (ValueError, ArithmeticError, RuntimeError) as e:
            self._event("bow_check", error=f"{type(e).__name__}: {e}")
            return True
        self._event("bow_check", **rep.to_json(), decision=None if dec is None else dec.action)
        if rep.branch_ok or (not resolved and rep.guaranteed):
            return True
        msg = f"the plan cannot guarantee its stage II bow ({rep.summary()})"
        if resolved:
            self._bow_refusal = msg
            if refuse:
                self.sup.fire(Event.PLAN_FAILED, msg)
            return False
        if self.session is not None:
            self.session.log(self.clock.now(), "warning", msg + " -- the strip is too straight to pick its bow")
        return True

    def _compensate_release(self, plan, aimed=None):
        """Re-plan with the target moved against the predicted release shift (cell/release_model.py);
        the placement is still judged against the job's own target."""
        from cell.release_model import compensated_job
        from planning.planner import PlanningError
        try:
            dec = getattr(self, "_bow_decision", None)
            me = None
            if "touch_return" in (plan.meta or {}) and dec is not None and math.isfinite(dec.curl_in_plane):
                from drivers.sim.model_error import ModelError     # the aimed plan's strip: the measured curl
                me = ModelError(rest_curvature=float(dec.curl_in_plane))
            job, comp = compensated_job(self.job if aimed is None else aimed, plan, model_error=me)
        except (ValueError, ArithmeticError) as e:
            self._event("release_compensation", error=f"{type(e).__name__}: {e}")
            return plan, "; release not predicted"
        self._event("release_compensation", predicted_offset=comp.offset, seconds=comp.seconds, applied=comp.applied,
                    reason=comp.reason)
        if not comp.applied:
            return plan, f"; release shift {comp.offset * 1e3:+.1f} mm not compensated ({comp.reason})"
        planner = self.p.planner_factory(job)
        try:
            moved = planner.plan()
        except PlanningError as e:
            self._event("release_compensation", error=f"re-plan for the moved target failed: {e}")
            return plan, f"; release shift {comp.offset * 1e3:+.1f} mm not compensated (no plan for the moved target)"
        self.planner = planner       # re-plans keep aiming at the moved target
        return moved, f"; target moved {-comp.offset * 1e3:+.1f} mm against the predicted release shift"

    def _force_ok(self, plan) -> bool:
        """The plan's largest contact force against the force monitor's limit: the F/T sensor
        feels what the strip presses on the tray. On the real cell a plan above it would trip
        the monitor mid-placement, so it is refused here with the fix; the dry run's mock arm
        has no F/T model of the strip, so there it is a warning in the session."""
        f = float((plan.meta.get("end") or {}).get("max_contact_force_N", 0.0))
        lim = float((self.cfg.limits or {}).get("tcp_force", 40.0))
        if f <= lim:
            return True
        msg = (f"the plan presses the strip with up to {f:.0f} N, above limits.tcp_force {lim:.0f} N "
               f"(fix: set dlo.max_contact_force below {lim:.0f} N, or raise limits.tcp_force)")
        if self.p.world is None:
            self.sup.fire(Event.PLAN_FAILED, msg)
            return False
        self._event("force_above_limit", max_contact_force=f, tcp_force=lim, note="dry run: warning only")
        if self.session is not None:
            self.session.log(self.clock.now(), "warning", msg + " -- dry run: the mock arm does not feel it")
        return True

    def _start_plan(self, plan, cause: str) -> None:
        if not plan.nodes:
            raise CellFault(Event.PLAN_FAILED, "the planner returned an empty plan")
        self.plan = plan
        if self.session is not None:
            self.session.write("/cell/plan", self.clock.now(), {"generation": self.streamer.generation + 1,
                                                                "plan": plan.to_json()})
        setup = getattr(self.planner, "setup", None)
        self.streamer.load(paths_from_nodes(plan.nodes, contact_scale=self.cfg.control.contact_speed_scale,
                                            setup=setup, kin=self.p.kin if setup is not None else None))
        self.closed.reset()
        self._tips = []
        stage = int(plan.nodes[0].stage)
        self.sup.fire(STAGE_EVENT[stage], cause)

    def _place(self) -> None:
        """TRANSPORT / TIP_ROLL / LAY: follow the plan, vision each frame, stage changes, recovery."""
        gen = self.streamer.generation
        while self.sup.state in PLACING:
            self._tick()
            if self.streamer.pending or self.streamer.generation == gen and gen == 0:
                gen = self.streamer.generation
                continue
            dec = self._vision_step(act=True)
            self._check_frozen()
            now = self.clock.now()
            node_i = self.streamer.node_index()
            stage = int(self.plan.nodes[node_i].stage)
            if stage == 1:
                # the hanging strip is the gripper pose: transport goes on through unusable frames
                # (none is acted on); from the tip contact on, a usable estimate is required. What
                # can change in the air is how much of the strip hangs: a grasp that gives way.
                self._stage1_t = now
                slid = self._grasp_slip(dec)
                if slid and self.recoveries < self.cfg.recovery.max_recoveries:
                    self._slid = slid
                    self.sup.fire(Event.DIVERGED, slid + ": rest, measure it and re-plan")
                    return
                if dec is not None and dec.verdict in (Verdict.HIGH, Verdict.RECOVER):
                    self.closed.reset()
                    dec = None
            ref = max(self._last_good_estimate_t, self._placing_since, getattr(self, "_stage1_t", -math.inf))
            if now - ref > self.cfg.recovery.stale_limit:
                why = f"no usable estimate for {self.cfg.recovery.stale_limit:.1f} s" + (
                    f" (last: {self._last_decision.reason})" if self._last_decision else "")
                if self.recoveries < self.cfg.recovery.max_recoveries and self.sup.can(Event.DIVERGED):
                    # a run of unusable frames: rest and look again (a still strip is easier to see);
                    # RECOVER re-plans only from a fresh usable observation, else FAULT with this reason
                    self._unusable_run = why
                    self.sup.fire(Event.DIVERGED, why + ": rest and re-observe")
                    return
                raise CellFault(Event.LINK_LOST, why)
            self.status.stage, self.status.progress = stage, node_i / max(1, len(self.plan.nodes) - 1)
            self._push_status()
            if dec is not None and dec.verdict is Verdict.RECOVER:
                self.sup.fire(Event.DIVERGED, dec.reason)
                return
            slipped = self._slip_seen(stage) if dec is not None else ""     # new frames only
            if slipped and self.recoveries < self.cfg.recovery.max_recoveries:
                self.sup.fire(Event.DIVERGED, slipped)
                return
            if STAGE_STATE[stage] is not self.sup.state and self.sup.can(STAGE_EVENT[stage]):
                self.sup.fire(STAGE_EVENT[stage], f"node {node_i}")
            if self.streamer.finished():
                self.sup.fire(Event.PATH_END, f"last node {len(self.plan.nodes) - 1} reached")
                return

    def _recover(self) -> None:
        if not self._to_rest():
            self._check_safety()
            raise CellFault(Event.SAFETY_TRIP, f"recovery: the arm did not come to rest within "
                                               f"{self.cfg.recovery.rest_timeout:.1f} s")
        self.recoveries += 1
        if self.recoveries > self.cfg.recovery.max_recoveries:
            self.sup.fire(Event.RECOVERY_EXHAUSTED,
                          f"{self.recoveries - 1} recoveries used (max {self.cfg.recovery.max_recoveries}); "
                          f"last: {self._last_decision.reason if self._last_decision else '?'}")
            return
        slid, self._slid = self._slid, ""
        if slid:
            self._replan_for_length(slid)
            return
        self._rest_views = []
        est, err, n_seen = self._observe_at_rest()
        # a slip seen in the shape (while placing, or the tip at rest off the planned one): plan on
        # with the friction it shows
        friction = self._friction_planner()
        other = self._other_bow()
        if other is not None:
            again = getattr(self, "_unpressed_at", None) == self.recoveries - 1
            self._unpressed_at = self.recoveries
            self._unusable_run = ""
            self._unpress(other, again, friction)
            return
        off = self._tip_off(est)
        if off:
            # the tip is on the tray off the place the plan pins it (a slip, a push): rolling on
            # from the observed shape would lay it there; lift it back to hanging and touch again
            self._unusable_run = ""
            self._unpress(est, False, friction, what=off)
            return
        unusable, self._unusable_run = getattr(self, "_unusable_run", ""), ""
        if est is None and not unusable:
            est = self._last_estimate     # the estimate that diverged (fresh: it triggered this recovery)
        if est is None or getattr(est, "observed", None) is None:
            self.sup.fire(Event.PLAN_FAILED, "recovery: no usable observation of the strip to re-plan from"
                          + (f" ({unusable}, and none at rest)" if unusable else ""))
            return
        st = self.loop.last_state
        if n_seen and math.isfinite(err) and err <= self.closed.params.eps and not friction:
            # at rest the strip matches the plan: what diverged was the view of a moving strip
            # (motion blur, a glitch), not the strip. Re-planning from that view would steer the
            # strip to a wrong state; resume from the planned state nearest the arm instead.
            self._event("recovery_false_alarm", recovery=self.recoveries, error_at_rest=err, frames=n_seen,
                        eps=self.closed.params.eps)
            self._replan_nearest(st, f"recovery {self.recoveries}: at rest the strip matches the plan "
                                     f"(error {err:.2f} <= eps {self.closed.params.eps:.2f} over {n_seen} "
                                     f"frames): resumed")
            return
        from planning.planner import PlanningError
        st = self.loop.last_state
        observed = observed_state(est, self._planned_node(None if st is None else st.q))
        if st is not None:
            # seed the re-plan's IK on the arm's current branch (not HOME_Q): the new plan's first
            # node then lies within a joint step of where the arm rests
            observed = dataclasses.replace(observed, q=tuple(float(v) for v in st.q))
        t0 = time.perf_counter()
        try:
            plan = self.planner.replan(observed)
        except PlanningError as e:
            # the observed configuration itself may violate a constraint (a strip stiffer than its
            # model sits outside the friction cone): re-plan from the nearest planned configuration
            # with the observed tip position, and say so
            near = self._nearest_state(st)
            if near.stage in (2, 3) and observed.base is not None:
                near = dataclasses.replace(near, base=(float(observed.base[0]),) + tuple(near.base[1:]))
            self._event("replan_fallback", reason=str(e), observed=dataclasses.asdict(observed),
                        fallback=dataclasses.asdict(near))
            try:
                plan = self.planner.replan(near)
                observed = near
            except PlanningError as e2:
                self.sup.fire(Event.PLAN_FAILED, f"re-plan failed from the observed state ({e}) and from the "
                                                 f"nearest planned state ({e2}){friction}")
                return
        self._event("replanned", recovery=self.recoveries, observed=dataclasses.asdict(observed),
                    seconds=time.perf_counter() - t0, nodes=len(plan.nodes))
        self._start_plan(plan, f"recovery {self.recoveries}: re-planned {len(plan.nodes)} nodes from stage "
                               f"{observed.stage} in "
                               f"{time.perf_counter() - t0:.2f} s{friction}")

    # ------------------------------------------------------------------ recovery: slip, bow, laid tip
    def _note_tip(self, frame, node, est, error: float = math.nan) -> None:
        """An estimate of the held strip on the tray: the observed tip against the planned one with
        the planned contact force direction (cell/friction_id.py). Perception's doubts about the
        fingers' end do not matter for the tip: a fit that explains the mask to 2 mm counts."""
        from cell.friction_id import TipSample
        base = getattr(est, "base", None)
        fits = self._usable(est) or float(getattr(est, "rms", math.nan)) <= LAID_FIT_RMS
        if est is None or not fits or node is None or int(node.stage) not in (2, 3) or base is None \
                or not _finite(base) or int(getattr(est, "stage", 0) or 0) not in (2, 3):
            return
        self.__dict__.setdefault("_tips", []).append(TipSample(
            t=float(frame.t), stage=int(node.stage), tip_x=float(base[0]), planned_tip_x=float(node.base[0]),
            psi=float(node.psi), normal_angle=float(self.job.surface.normal_angle),
            error=float(error) if error is not None else math.nan))

    def _slip_seen(self, stage: int) -> str:
        """The tip moving along the tray while the gripper holds it (stages II/III): a slip."""
        from cell.friction_id import find_slip
        if stage not in (2, 3):
            return ""
        slip = find_slip(getattr(self, "_tips", []))
        if slip is None:
            return ""
        self._slip = slip
        return (f"the tip slid {slip.distance * 1e3:+.1f} mm along the tray while held (since "
                f"{slip.onset_t:.2f} s): a slip")

    def _friction_planner(self) -> str:
        """After a slip: a planner for the friction the slip shows (the current plan's target), so
        the next attempt keeps its contact force inside the cone that slipped. Returns the cause
        ("" when no slip was seen or it bounds nothing)."""
        from cell.friction_id import find_slip, identify
        slip = getattr(self, "_slip", None) or find_slip(getattr(self, "_tips", []))
        self._slip = None
        if slip is None:
            return ""
        surf = self.job.surface
        fid = identify(slip, surf.mu, eps=self.closed.params.eps)
        self._event("friction_identified", recovery=self.recoveries, **fid.to_json(),
                    onset_t=slip.onset_t, angles_deg=[math.degrees(a) for a in slip.angles],
                    signed_angle_onset_deg=math.degrees(slip.signed_angle_onset), error_before=slip.error_before)
        if fid.reason or fid.mu >= surf.mu:
            return ""
        scale = fid.mu / surf.mu
        new_surf = dataclasses.replace(surf, mu_dlo_tray=surf.mu_dlo_tray * scale,
                                       mu_tray_table=surf.mu_tray_table * scale)
        self.job = dataclasses.replace(self.job, surface=new_surf)
        aim = (self.planner.job if self.planner is not None else self.job).target
        self.planner = self.p.planner_factory(dataclasses.replace(self.job, target=aim))
        return f"; friction mu {surf.mu:g} -> {fid.mu:.3f} from a {slip.distance * 1e3:+.1f} mm slip"

    def _other_bow(self):
        """At rest in stage II: the estimate of the strip on the other bow's branch when in most
        frames at rest the better of the two fits (from the planned node and from its mirror) bows
        to the other side; else None. Which start a fit came from does not say where it ended: a
        clean mask lets the fit from the planned node converge onto the other bow too."""
        from planning.replan_branch import bow, on_other_branch, planned_bow_sign
        views = getattr(self, "_rest_views", None) or []
        self._rest_views = []
        if not views or self.plan is None:
            return None
        sign = planned_bow_sign(self.plan.nodes)
        best = [min(seen, key=lambda e: e.rms) for seen in ([e for e in v if e is not None] for v in views) if seen]
        other = sorted((e for e in best if on_other_branch(e.shape, sign)), key=lambda e: bow(e.shape))
        if 2 * len(other) <= len(views):
            return None
        return other[(len(other) - 1) // 2]

    def _tip_off(self, est) -> str:
        """At rest with the strip held on the tray: the observed tip farther than the placement
        tolerance from the plan's pinned tip ("" otherwise, or when no tip is seen)."""
        from cell.recovery_placement import TIP_TOLERANCE
        st = self.loop.last_state
        node = self._planned_node(None if st is None else st.q)
        base = getattr(est, "base", None)
        if est is None or node is None or int(node.stage) not in (2, 3) or base is None or not _finite(base) \
                or int(getattr(est, "stage", 0) or 0) not in (2, 3):
            return ""
        # a curled strip's tip touches down meta.touch_offset from the plan's pinned tip on purpose
        # (the plan aims the gripper against it, _touch_job): that is where it should lie
        aim = float((self.plan.meta or {}).get("touch_offset", 0.0) or 0.0) if self.plan is not None else 0.0
        d = float(base[0]) - (float(node.base[0]) + aim)
        if abs(d) <= TIP_TOLERANCE:
            return ""
        self._event("tip_off", recovery=self.recoveries, offset=d, tolerance=TIP_TOLERANCE, stage=int(node.stage))
        return f"the tip lies {d * 1e3:+.1f} mm from where the plan pins it"

    def _unpress(self, est, again: bool, friction: str = "", what: str = "") -> None:
        """The strip took the other bow at the touch: lift it back to the straight hanging strip
        above the tip and re-plan the touch from there (re-planning from the observed state would
        start on the planned bow's branch: ObservedState has no phase). The second time in a row
        the strip itself picks that bow (its curl or imperfection against the plan's, too small for
        LOAD to tell): the wrist turns by pi, which mirrors it into the planned bow
        (planning/continuation.py checks that with ``turn``); a third time: FAULT, lifted, and say so."""
        from planning.frames import pose_to_matrix
        from planning.plan import ObservedState
        from planning.planner import PlanningError
        from planning.replan_branch import bow, planned_bow_sign
        from planning.stages import Setup, nodes_from_batch, stage1
        planner = self.planner
        setup = Setup(planner.job, planner.geometry)     # the planner's: the tool may be turned
        p = planner.job.plane
        lift = 0.01 + float(getattr(planner.settings, "touch_lift", 0.0))
        gx, gy = setup.x_tip, setup.h + setup.L_f + lift
        grip = (p.x + gx * math.cos(p.yaw), p.y + gx * math.sin(p.yaw), p.z + gy, p.yaw)
        node = nodes_from_batch(setup, stage1(setup, np.array([grip])))[0]
        st = self.loop.last_state
        q = self.p.kin.ik(pose_to_matrix(node.tcp), np.asarray(st.q))
        if not what:
            seen = bow(est.shape)
            planned = planned_bow_sign(self.plan.nodes)
            self._event("wrong_bow", recovery=self.recoveries, observed_bow=seen, planned_sign=planned,
                        observed=dataclasses.asdict(est.observed) if dataclasses.is_dataclass(est.observed) else None,
                        again=again, unpress_to=list(grip))
            what = (f"the strip bows {seen * 1e3:+.1f} mm, the plan {'+' if planned > 0 else '-'}: the other "
                    f"branch of the touch")
        if q is None:
            self.sup.fire(Event.PLAN_FAILED, f"recovery: {what}; no IK to lift it back above the tip")
            return
        # frames keep being taken while it lifts (the camera monitor watches them in RECOVER)
        self.streamer.goto(q, self.streamer.js.q)
        self._wait(lambda: not self.streamer.pending and self.streamer.finished(), 60.0, "un-press", vision=True)
        self._wait(self._at_rest, self.cfg.recovery.rest_timeout, "un-press: settle", vision=True)
        turned = ""
        if again and not what.startswith("the tip lies") and not getattr(self, "_bow_turned", False):
            # the strip picked the other bow twice: its own imperfection decides (a strip too straight
            # for LOAD to tell; planning/continuation.py), so turning the wrist by pi mirrors it into
            # the planned bow. Once: a strip that bows the other way through the turned tool too FAULTs.
            planner = self._turn_for_bow(planner, node, q)
            if planner is None:
                return
            turned = "; the wrist turned by pi (the strip mirrored)"
        elif again:
            self.sup.fire(Event.PLAN_FAILED, f"recovery: {what} again after a re-touch (its natural curl opposes "
                                             f"the plan's bow); lifted back to hanging (fix: the other rolling "
                                             f"direction or the strip turned over)")
            return
        st = self.loop.last_state
        obs = ObservedState(stage=1, gripper=grip, q=tuple(float(v) for v in st.q))
        t0 = time.perf_counter()
        try:
            plan = planner.replan(obs)
        except PlanningError as e:
            self.sup.fire(Event.PLAN_FAILED, f"recovery: {what}{friction}; lifted, no plan for the re-touch ({e})")
            return
        self._event("replanned", recovery=self.recoveries, observed=dataclasses.asdict(obs),
                    seconds=time.perf_counter() - t0, nodes=len(plan.nodes), source="unpress")
        self._start_plan(plan, f"recovery {self.recoveries}: {what}; lifted back to hanging{turned} and "
                               f"re-planned the touch ({len(plan.nodes)} nodes){friction}")

    def _turn_for_bow(self, planner, node, q):
        """Turn the wrist by pi at the hanging pose above the tip (the last joint alone) and make
        every plan from here on for the turned tool (as LOAD's ``_pick_bow`` does for a measured
        curl), aiming where ``planner`` aimed (the release compensation's target), the curled tip's
        touch-down offset mirrored. Returns the new planner, or None after firing PLAN_FAILED when
        the turn is out of reach."""
        from cell import curl as C
        from planning.frames import pose_to_matrix
        geo = self.p.geometry or self.cfg.geometry
        if geo is None:
            self.sup.fire(Event.PLAN_FAILED, "recovery: the strip picks the other bow; no cell geometry to turn the tool")
            return None
        kin = self.p.kin
        T = pose_to_matrix(node.tcp) @ np.diag([-1.0, -1.0, 1.0, 1.0])   # the TCP turned about its z
        cands = []
        for turn in (math.pi, -math.pi):
            seed = np.asarray(q, dtype=float) + np.array([0.0, 0.0, 0.0, 0.0, 0.0, turn])
            qt = kin.ik(T, seed)
            if qt is not None and np.max(np.abs(np.asarray(qt) - seed)) < 1e-3:
                cands.append(np.asarray(qt, dtype=float))
        if not cands:
            self.sup.fire(Event.PLAN_FAILED, "recovery: the strip picks the other bow; the wrist turn by pi is out "
                                             "of reach above the tip")
            return None
        qt = min(cands, key=lambda c: float(np.max(np.abs(c - np.asarray(kin.HOME_Q)))))
        self.streamer.goto(qt, self.streamer.js.q)
        self._wait(lambda: not self.streamer.pending and self.streamer.finished(), 60.0, "wrist turn", vision=True)
        self._wait(self._at_rest, self.cfg.recovery.rest_timeout, "wrist turn: settle", vision=True)
        geo = dataclasses.replace(geo, tool_turned=not geo.tool_turned)
        self.p.geometry = geo
        self.p.planner_factory = C.turned_factory(self.p.planner_factory, geo)
        self._bow_turned = True
        off = float(getattr(self, "_touch_offset", 0.0) or 0.0)
        # the old aim holds the touch shift -off (_touch_job); the mirrored tip needs +off
        shift = 2.0 * off if abs(off) >= C.TOUCH_SHIFT_MIN else 0.0
        job = planner.job
        self._touch_offset = -off
        self._set_rest_curvature(-float(getattr(self, "_curl_in_plane", 0.0)))
        self.planner = self.p.planner_factory(dataclasses.replace(
            job, target=dataclasses.replace(job.target, x=job.target.x + shift)))
        self._event("bow_turn", recovery=self.recoveries, tool_turned=bool(geo.tool_turned),
                    touch_offset=self._touch_offset)
        return self.planner

    def _check_laid(self) -> None:
        """After the retreat: the laid strip's tip seen at rest against the job's target."""
        from cell.recovery_placement import laid_check
        tips = []
        t_end = self.clock.now() + self.cfg.recovery.observe_s
        node = self._laid_node()
        while node is not None and self.clock.now() < t_end and len(tips) < self.cfg.recovery.observe_frames:
            self._tick()
            frame = self._new_frame() if not self.realtime else self._latest_frame_rt()
            if frame is None:
                continue
            e, dt = self._perceive(frame, node, job=self._laid_job())
            self._record_estimate(frame, node, e, None, dt)
            base = getattr(e, "base", None)
            # the released strip: perception's doubts about the fingers' end (they let go of it)
            # do not matter here; a fit that explains the mask to 2 mm gives the tip
            fits = self._usable(e) or float(getattr(e, "rms", math.nan)) <= LAID_FIT_RMS
            if e is not None and fits and base is not None and _finite(base):
                tips.append(float(base[0]))
        self._laid = laid_check(tips, self.job.target.x)
        self._event("laid_check", **self._laid.to_json(), target=self.job.target.x)
        if self._laid.ok is False and self.session is not None:
            self.session.log(self.clock.now(), "error", f"placement off target: {self._laid.reason}")

    def _laid_node(self):
        """The strip laid flat from the plan's tip, its end where the fingers let it go: what
        perception compares the released strip with (the plan's last node still holds it)."""
        if self.plan is None:
            return None
        from planning.stages import Setup, nodes_from_batch, stage3
        job = self._laid_job()
        setup = Setup(job, self.p.geometry or self.cfg.geometry, tip_x=float(self.plan.nodes[-1].base[0]))
        L_f = setup.L_f
        return nodes_from_batch(setup, stage3(setup, [0.999 * L_f], [0.01], [L_f], fast=False))[0]

    def _laid_job(self):
        """The job as the released strip shows it: all of it lies on the tray (the grasped part too)."""
        dlo = self.job.dlo
        return dataclasses.replace(self.job, dlo=dataclasses.replace(dlo, grasp_length=1e-3 * dlo.length))

    def _replan_for_length(self, why: str) -> None:
        """The strip slid in the fingers during the transport. At rest its hanging length is measured
        again as LOAD measures it. Within ``length_tolerance`` of LOAD's (or longer by more than
        the grasped part, which cannot have slid out), it was a misreading of the moving strip:
        resume the plan. Otherwise plan for the new length (less the press margin) from where the
        arm rests, aiming where the current plan aims (its release-compensated target)."""
        from planning.planner import PlanningError
        rc = self.cfg.recovery
        ref = self._loaded_centreline
        measured = self._measure_length(at_load=False, frames=rc.observe_frames, window=rc.observe_s)
        if measured is None:
            self.sup.fire(Event.PLAN_FAILED, f"recovery: {why}, and at rest no frame shows its length")
            return
        change = measured - self._loaded_length
        st = self.loop.last_state
        tol = rc.length_tolerance * self._loaded_length
        if not tol < change <= self.job.dlo.grasp_length + tol:
            self._loaded_centreline = ref            # LOAD's reference stands
            self._event("recovery_false_alarm", recovery=self.recoveries, length_change=change)
            self._replan_nearest(st, f"recovery {self.recoveries}: at rest the strip hangs "
                                     f"{change * 1e3:+.1f} mm from LOAD's length: resumed")
            return
        old_L = self.job.dlo.free_length
        self.job, cause = planned_job_for_length(self.job, measured, rc)
        self._loaded_length, self._slip_run = measured, 0     # the frames just seen are the new reference
        self._event("length_measured", planned=old_L, measured=measured, planned_now=self.job.dlo.free_length,
                    corrected=True, recovery=self.recoveries)
        aim = (self.planner.job if self.planner is not None else self.job).target.x
        planner = self.p.planner_factory(dataclasses.replace(
            self.job, target=dataclasses.replace(self.job.target, x=aim)))
        near = self._nearest_state(st)
        t0 = time.perf_counter()
        try:
            plan = planner.replan(near)
        except PlanningError as e:
            self.sup.fire(Event.PLAN_FAILED, f"recovery: {why}; no plan for the measured length ({e})")
            return
        self.planner = planner
        self._event("replanned", recovery=self.recoveries, observed=dataclasses.asdict(near),
                    seconds=time.perf_counter() - t0, nodes=len(plan.nodes), source="length")
        if not self._force_ok(plan):
            return
        self._start_plan(plan, f"recovery {self.recoveries}: {cause}; re-planned {len(plan.nodes)} nodes "
                               f"from the transport in {time.perf_counter() - t0:.2f} s")

    def _observe_at_rest(self):
        """Up to ``observe_frames`` usable estimates of the resting strip within ``observe_s``:
        (the median one by accuracy error, its error, how many), or (None, nan, 0)."""
        rc = self.cfg.recovery
        seen = []
        t_end = self.clock.now() + rc.observe_s
        while self.clock.now() < t_end and len(seen) < rc.observe_frames:
            self._tick()
            frame = self._new_frame() if not self.realtime else self._latest_frame_rt()
            if frame is None:
                continue
            st = self.loop.last_state
            node = self._planned_node(None if st is None else st.q)
            e, dt = self._perceive(frame, node)
            self._record_estimate(frame, node, e, None, dt)
            if node is not None and int(node.stage) == 2:
                # the same frame as the other bow's branch (planning/replan_branch.py): a fit that
                # starts from the planned bow cannot find the strip on the other one
                from planning.replan_branch import other_branch_node
                e2, _ = self._perceive(frame, other_branch_node(node), record=False)
                self.__dict__.setdefault("_rest_views", []).append(
                    (e if self._usable(e) else None, e2 if self._usable(e2) else None))
                if self._usable(e2) and not (self._usable(e) and e.rms <= e2.rms):
                    self._note_tip(frame, node, e2)      # the strip at rest on the other branch
                elif e is not None:
                    self._note_tip(frame, node, e)
            elif e is not None:
                self._note_tip(frame, node, e)
            errs = self._est_fields(e)[0]
            err = accuracy_error(errs, self.closed.weights_for(getattr(node, "k", None)))
            if e is not None and getattr(e, "observed", None) is not None and \
                    getattr(e, "confidence", 0.0) >= self.closed.params.min_confidence and math.isfinite(err):
                seen.append((err, e))
        if not seen:
            return None, math.nan, 0
        seen.sort(key=lambda x: x[0])
        err, est = seen[(len(seen) - 1) // 2]
        return est, err, len(seen)

    def _nearest_state(self, st):
        """The planned configuration nearest the arm, seeded with the arm's joints."""
        from planning.plan import ObservedState
        near = ObservedState.from_node(self._planned_node(None if st is None else st.q))
        if st is not None:
            near = dataclasses.replace(near, q=tuple(float(v) for v in st.q))
        return near

    def _replan_nearest(self, st, cause: str) -> None:
        """Re-plan from the planned configuration nearest the arm (the plan's own state)."""
        from planning.planner import PlanningError
        near = self._nearest_state(st)
        t0 = time.perf_counter()
        try:
            plan = self.planner.replan(near)
        except PlanningError as e:
            self.sup.fire(Event.PLAN_FAILED, f"re-plan from the planned state failed ({e})")
            return
        self._event("replanned", recovery=self.recoveries, observed=dataclasses.asdict(near),
                    seconds=time.perf_counter() - t0, nodes=len(plan.nodes), source="plan")
        self._start_plan(plan, cause)

    def _release(self) -> None:
        g = self.p.gripper
        g.open()
        self._wait(lambda: not g.state().moving, 5.0, "gripper open (release)", vision=True)
        self.sup.fire(Event.RELEASED, "fingers open")

    def _retreat(self) -> None:
        st = self.loop.last_state
        T = self.p.kin.fk(np.asarray(st.q))
        T[2, 3] += RETREAT_HEIGHT
        q = self.p.kin.ik(T, np.asarray(st.q))
        if q is None:
            raise CellFault(Event.SAFETY_TRIP, "retreat: no IK for the pose above the release")
        self._move_to(q, "retreat")
        self._check_laid()
        self.sup.fire(Event.RETRACTED, f"{RETREAT_HEIGHT * 1000:.0f} mm above the release")

    # ------------------------------------------------------------------ the run
    def request_stop(self, reason: str = "operator stop (Ctrl-C)") -> None:
        self.stop_requested = reason

    def run(self) -> RunResult:
        handlers = {State.CONNECT: self._connect, State.HOME: self._home, State.LOAD: self._load,
                    State.PLAN: self._plan, State.TRANSPORT: self._place, State.TIP_ROLL: self._place,
                    State.LAY: self._place, State.RECOVER: self._recover, State.RELEASE: self._release,
                    State.RETREAT: self._retreat}
        self._t_start = self.clock.now()
        self._placing_since = self._t_start
        try:
            self.sup.fire(Event.START, f"job {self.job.name}")
            while not self.sup.terminal:
                state = self.sup.state
                if state in PLACING:
                    self._placing_since = self.clock.now()
                try:
                    try:
                        handlers[state]()
                    except (ConnectionError, RuntimeError) as e:
                        f = self._child_death(e)
                        if f is None:
                            raise
                        raise f from None
                except CellFault as f:
                    rested = self._to_rest()
                    cause = f"{f.reason}; arm {'at rest' if rested else self._rest_unconfirmed(f.reason)}"
                    if not self.sup.try_fire(f.event, cause):
                        self.sup.fire(Event.SAFETY_TRIP, cause)
                except KeyboardInterrupt:
                    self.request_stop("operator stop (Ctrl-C)")
                    raise OperatorStop(self.stop_requested)
        except OperatorStop as s:
            rested = self._to_rest()
            self.sup.try_fire(Event.STOP, f"{s}; arm {'at rest' if rested else 'NOT at rest'}")
        finally:
            self._stop_event.set()
            for th in (self._vision_thread, self._control_thread):
                if th is not None:
                    th.join(timeout=2.0)
            self._log_state(force=True)
        return self._result()

    def _child_gone(self) -> bool:
        cp = self.p.wire
        return cp is not None and cp.pid is not None and not cp.alive

    def _child_death(self, e: Exception) -> CellFault | None:
        """An error that comes from the control process having died or exited (a read or a command
        through its mailbox) as the FAULT that names it; None for any other error."""
        if not self._child_gone():
            return None
        return CellFault(Event.LINK_LOST, self.p.wire.fault() or f"control process gone ({e})")

    def _rest_unconfirmed(self, reason: str = "") -> str:
        """Where a dead or hung child left the arm: nobody here can see it, the controller stops it."""
        cp = self.p.wire
        if (cp is not None and cp.pid is not None and "watchdog" not in reason
                and (self._child_gone() or cp.fault().startswith("control process"))):
            return f"rest not confirmed ({cp.watchdog_note()})"
        return "rest not confirmed"

    def _result(self) -> RunResult:
        placement, err = {}, None
        world = self.p.world
        if world is not None and hasattr(world, "placement_report"):
            try:
                placement = dict(world.placement_report(self.job))
                err = placement.get("tip_error")
            except Exception as e:
                placement = {"error": f"{type(e).__name__}: {e}"}
        if err is None and self._last_estimate is not None:
            base = getattr(self._last_estimate, "base", None)
            if base is not None and _finite(base):
                err = abs(float(base[0]) - self.job.target.x)
        ok_place = placement.get("success", True) if placement else True
        laid = getattr(self, "_laid", None)
        reason = self.sup.reason()
        if laid is not None and self.sup.state is State.DONE:
            placement["laid_check"] = laid.to_json()
            if laid.ok is False:
                ok_place = False           # a DONE with the tip off the target is not a success
                reason = f"{reason}; NOT PLACED: {laid.reason}"
            elif laid.ok is None:
                reason = f"{reason}; {laid.reason}"
        success = self.sup.state is State.DONE and bool(ok_place)
        res = RunResult(state=self.sup.state, reason=reason, success=success,
                        elapsed=self.clock.now() - self._t_start, recoveries=self.recoveries,
                        placement_error=err, placement=placement, transitions=list(self.sup.history),
                        frames=self.frames, session=str(self.session.path) if self.session is not None else "")
        self._event("result", **{k: v for k, v in res.to_json().items() if k != "transitions"})
        return res


# ---------------------------------------------------------------------- wire mode
class StreamWindow:
    """How long to watch for the arm at rest after a stop, when the arm is seen through a state
    stream (the control process's mailbox of what the controller sent).

    The arm decelerates on the controller's clock; what the owner sees of it comes late by the
    link's delay, the control process's own blocking calls (ur_rtde's servoStop waits for the
    controller's answer: a 0.5 s delay both ways held the child ~1 s) and the host's scheduling.
    Counted on the owner's wall clock, a stop that the controller finished in 0.1 s was still
    "rest not confirmed" when those delays ate the window. So the window is ``limit`` seconds of
    the stream's own time (controller timestamps on the host clock) after the stop was asked,
    and it closes early only when the stream shows nothing new for ``limit`` seconds of wall
    time (a dead link or child: nothing can confirm rest then). ``max_lag``: a stream that falls
    further behind the wall clock than this is not followed (a backstop: the drivers map their
    timestamps onto the host's monotonic clock, so the lag is the link's and the host's delay)."""

    def __init__(self, limit: float, t_stop: float, max_lag: float | None = None):
        self.limit, self.t_stop = float(limit), float(t_stop)
        self.max_lag = 3.0 * self.limit if max_lag is None else float(max_lag)
        self._last_t: float | None = None
        self._last_new = float(t_stop)          # wall time the stream last showed a new state

    def open(self, now: float, t_stream: float | None) -> bool:
        """``now``: the wall clock (monotonic); ``t_stream``: the newest state's timestamp (None: none)."""
        if t_stream is not None and (self._last_t is None or t_stream > self._last_t):
            self._last_t, self._last_new = t_stream, now
        if now - self._last_new >= self.limit:
            return False                        # silent for the whole window: give up
        if now - self.t_stop >= self.limit + self.max_lag:
            return False
        return self._last_t is None or self._last_t - self.t_stop < self.limit


class WireRobot:
    """The arm as the owner sees it when the 500 Hz loop runs in a ``ControlProcess``: ``connect``
    starts the child (which builds and connects the real driver), ``state`` reads the mailbox."""

    def __init__(self, cp):
        self.cp = cp

    @property
    def connected(self) -> bool:
        return self.cp.alive

    def connect(self) -> None:
        from drivers.control_process import ControlProcessError
        if not self.cp.alive:
            try:
                self.cp.start()
            except ControlProcessError as e:
                raise ConnectionError(str(e)) from None

    def state(self):
        from drivers.robot import RobotState
        if not self.cp.alive:
            raise ConnectionError(f"control process not running ({self.cp.fault() or 'not started'})")
        s = self.cp.state()
        return RobotState(t=s.t, q=s.q, dq=s.dq, tcp_pose=s.tcp_pose, tcp_speed=s.tcp_speed, tcp_force=s.tcp_force,
                          robot_mode=s.robot_mode, safety_mode=s.safety_mode,
                          safety_status_bits=s.safety_status_bits, runtime_state=s.runtime_state,
                          connected=s.connected)

    def disconnect(self) -> None:
        self.cp.close()


class WireGate:
    """The owner's handle on the gate: the child wraps its driver in the real ``GatedRobot``, arms
    the controller's watchdog after connect and kicks it every cycle (drivers/control_process.py)."""

    def __init__(self, cp=None):
        self.cp = cp

    def set_watchdog(self, hz) -> None:
        """Check that the child armed the controller's watchdog (ConnectionError if not): at ``hz``
        (control.watchdog_hz), or at the slower rate cell/build.py gives the loopback simulator.
        The mock arm runs inside the child (it stops with it): it has no watchdog to arm."""
        cp = self.cp
        if cp is None or cp.robot_cfg.get("type") == "mock":
            return
        armed, want = cp.watchdog_hz, cp.opts.get("watchdog_hz") or 0.0
        if not armed or abs(armed - want) > 1e-6 * want or want > float(hz) * (1 + 1e-9):
            raise ConnectionError(f"the control process armed the controller's watchdog at {armed:g} Hz "
                                  f"(asked {want:g} Hz, control.watchdog_hz {float(hz):g} Hz)")


class _WireStats:
    def __init__(self, cp):
        self.cp = cp

    def _s(self, key):
        try:
            return getattr(self.cp.state(), key)
        except (ConnectionError, RuntimeError):   # not started, gone, or mid-write
            return 0

    @property
    def n(self) -> int:
        return int(self._s("cycles")) if self.cp.alive else 0

    @property
    def missed(self) -> int:
        return 0   # the child's loop reacts to its own overruns (stale_limit); counts are in summary()

    over_2x = missed

    def summary(self):
        return self.cp.stats()


class WireLoop:
    """What ``CellRun`` reads of its control loop, backed by the ``ControlProcess`` mailbox."""

    def __init__(self, cp, robot: WireRobot, period: float):
        self.cp, self.robot, self.period = cp, robot, float(period)
        self.stats = _WireStats(cp)
        self.streamer = None

    @property
    def last_state(self):
        try:
            return self.robot.state()
        except (ConnectionError, RuntimeError):   # not started, gone, or mid-write
            return None

    @property
    def last_command(self):
        return None   # the commands live in the child

    @property
    def fault(self) -> str:
        # a dead, exited or hung child (ControlProcess.hang_limit) names itself ("control process ...")
        if self.cp.pid is None:
            return ""
        return self.cp.fault()

    def tick(self) -> bool:
        return True

    def sync_from_robot(self) -> None:
        pass

    def start_thread(self, *a, **k):
        return None


class _WireTarget:
    def __init__(self, owner):
        self.owner = owner

    @property
    def q(self):
        return self.owner.target_q()


class WireStreamer:
    """``PlanStreamer``'s interface over ``ControlProcess.set_targets``: a plan's joint paths become
    one waypoint list (thinned to joint steps of ``min_step``, rest to rest at each), streamed by
    ruckig in the child through its safety gate."""

    def __init__(self, cp, max_waypoints: int = 1024, min_step: float = 0.02):
        self.cp = cp
        self.max_waypoints, self.min_step = int(max_waypoints), float(min_step)
        self.js = _WireTarget(self)
        self.generation = 0
        self._gen = 0                  # the ControlProcess generation of the last list
        self._W = None
        self._nodes = None
        self._stopped = False
        self._stops = 0                # stops requested (the child counts the ones it applied)

    def _send(self, W, nodes) -> None:
        W = np.asarray(W, dtype=float)
        if len(W) > self.max_waypoints:
            keep = np.unique(np.linspace(0, len(W) - 1, self.max_waypoints).round().astype(int))
            W, nodes = W[keep], np.asarray(nodes)[keep]
        self._gen = self.cp.set_targets(W)
        self._W, self._nodes = W, np.asarray(nodes, dtype=int)
        self._stopped = False
        self.generation += 1

    def _thin(self, Q, nodes):
        """Keep the ends and every waypoint a joint step of ``min_step`` from the last one kept."""
        keep = [0]
        for i in range(1, len(Q) - 1):
            if np.max(np.abs(Q[i] - Q[keep[-1]])) >= self.min_step:
                keep.append(i)
        if len(Q) > 1:
            keep.append(len(Q) - 1)
        return Q[keep], np.asarray(nodes)[keep]

    def load(self, path) -> None:
        paths = list(path) if isinstance(path, (list, tuple)) else [path]
        Qs, Ns = [], []
        for p in paths:
            Q, N = self._thin(np.asarray(p.Q, dtype=float), np.asarray(p.node_index))
            Qs.append(Q)
            Ns.append(N)
        self._send(np.concatenate(Qs), np.concatenate(Ns))

    def goto(self, q, q_from, pieces: int = 24) -> None:
        # one rest-to-rest ruckig move (the child's gate enforces the TCP speed cap)
        self._send(np.asarray(q, dtype=float).reshape(1, 6), [0])

    def stop(self) -> None:
        if self.cp.alive:
            self.cp.request_stop()
            self._stops += 1
        self._stopped = True

    def _st(self):
        try:
            return self.cp.state()
        except (ConnectionError, RuntimeError):   # not started, gone, or mid-write
            return None

    @property
    def pending(self) -> bool:
        st = self._st()
        return st is not None and self._gen > 0 and st.targets_applied < self._gen and not self._stopped

    @property
    def segments_left(self) -> int:
        return 0

    def node_index(self) -> int:
        st = self._st()
        if st is None or self._nodes is None or st.targets_applied < self._gen:
            return 0
        return int(self._nodes[min(max(st.waypoint_index, 0), len(self._nodes) - 1)])

    def fraction(self) -> float:
        st = self._st()
        if st is None or self._W is None:
            return 0.0
        return float(min(st.waypoint_index + (1 if st.done else 0), len(self._W))) / len(self._W)

    def idle(self) -> bool:
        st = self._st()
        return st is None or (st.targets_applied >= self._gen and st.stops_applied >= self._stops and st.done)

    def finished(self) -> bool:
        st = self._st()
        return (st is not None and not self._stopped and self._W is not None and st.targets_applied == self._gen
                and st.done and st.waypoint_index >= len(self._W) - 1)

    def target_q(self):
        """Where the arm should rest: the last waypoint, or (after a stop) where it stopped."""
        st = self._st()
        if self._stopped or self._W is None:
            return None if st is None else st.q
        return self._W[-1] if self.finished() or st is None else st.q
