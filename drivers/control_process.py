"""The 500 Hz control loop in its own process (DESIGN §3), talking to its owner through shared memory.

    cp = ControlProcess({"type": "mock"}, limits_cfg={}).start()
    cp.set_targets([q1, q2, q3])       # joint waypoints, streamed in order through the safety gate
    cp.state().waypoint_index, cp.stats().p999, cp.fault()
    cp.request_stop(); cp.reset_fault(); cp.close()

Why a process: the loop must not share a GIL with vision or planning, and a crash of
the native robot client (ur_rtde 1.6.5 segfaults in its own reconnect path after a
state stall of more than 2.5 s) must stay in the child: the owner sees
"control process died (SIGSEGV)" and can bring the cell to FAULT.

The child is started with 'spawn' (or 'forkserver'): a fresh interpreter with no
inherited threads, so the robot driver is built and connected there before any other
thread starts (ur_rtde's constructors hold the GIL while they connect). The robot is
wrapped in ``safety.gate.GatedRobot``: nothing reaches the arm without passing the gate.

The controller's watchdog (ur_rtde ``setWatchdog``) is armed in the child right after connect
and kicked every cycle, so a child that dies (SIGKILL, the OOM killer, a segfault) or hangs
(SIGSTOP, a stall) stops the arm ON THE CONTROLLER within 1/``watchdog_hz`` s (the control
script stops the program). The child ignores SIGINT (it shares the terminal's process group:
the owner decides what Ctrl-C means); SIGTERM and SIGHUP stop the arm (servoStop, then the
control script is stopped on disconnect) and end the child with exit code 128+signum. A child
that exited without being asked to is a fault in the owner, with its exit code or signal.

Shared memory, two blocks, each with a single writer and a seqlock (an even/odd
sequence number around each write; readers retry until it is even and unchanged):

- state (child writes once per cycle): robot state (TCP speed and force included), the waypoint index, done, the
  loop's counters, a heartbeat, the fault text, and the LoopStats rings themselves
  (the child records into shared memory; the owner computes the percentiles, so the
  loop never sorts 65536 numbers);
- commands (owner writes): the waypoint list with a generation number, a stop counter
  and a quit flag. The child looks at two numbers per cycle and reads the list only
  when the generation changes.
"""
from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import signal
import threading
import time
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Self

import numpy as np

from drivers.control_loop import ControlLoop, LoopStats, LoopSummary

# -- state block layout (float64 slots) -----------------------------------------------------
SEQ, STATUS, T = 0, 1, 2
Q, DQ, POSE = slice(3, 9), slice(9, 15), slice(15, 21)
ROBOT_MODE, SAFETY_MODE, SAFETY_BITS, RUNTIME, CONNECTED = 21, 22, 23, 24, 25
WP_INDEX, WP_COUNT, DONE, GEN_APPLIED, STOPS_APPLIED, RESETS_APPLIED = 26, 27, 28, 29, 30, 39
CYCLES, OVER_2X, MISSED, MAX_ERR, MAX_COMPUTE, HEARTBEAT, FAULT_LEN, FIFO = 31, 32, 33, 34, 35, 36, 37, 38
TCP_SPEED, TCP_FORCE = slice(40, 46), slice(46, 52)
WATCHDOG_HZ, FORCE_TRIP_T = 52, 53
HDR = 56
FAULT_BYTES = 512
STARTING, RUNNING, FAILED, EXITED = 0.0, 1.0, 2.0, 3.0
# -- command block layout ---------------------------------------------------------------------
C_SEQ, C_GEN, C_COUNT, C_STOPS, C_QUIT, C_RESETS = 0, 1, 2, 3, 4, 5
C_HDR = 8


class ControlProcessError(RuntimeError):
    """The control process could not start (its own words follow)."""


def _seq_read(arr: np.ndarray, lo: int, hi: int, tries: int = 1000) -> np.ndarray | None:
    """A consistent copy of arr[lo:hi] under the seqlock in arr[0] (None if the writer kept writing)."""
    for _ in range(tries):
        s1 = arr[0]
        if s1 % 2 == 0:
            out = arr[lo:hi].copy()
            if arr[0] == s1:
                return out
        time.sleep(0)
    return None


class _Mailbox:
    """Views over the two shared-memory blocks (owner creates them, the child attaches)."""

    def __init__(self, max_waypoints: int, stats_size: int, names: tuple[str, str] | None = None):
        self.max_waypoints, self.stats_size = int(max_waypoints), int(stats_size)
        state_bytes = 8 * HDR + FAULT_BYTES + 8 * 3 * self.stats_size
        cmd_bytes = 8 * (C_HDR + 6 * self.max_waypoints)
        if names is None:
            self.shm_state = shared_memory.SharedMemory(create=True, size=state_bytes)
            self.shm_cmd = shared_memory.SharedMemory(create=True, size=cmd_bytes)
            self.owner = True
        else:
            self.shm_state = shared_memory.SharedMemory(name=names[0])
            self.shm_cmd = shared_memory.SharedMemory(name=names[1])
            self.owner = False
        buf = self.shm_state.buf
        self.state = np.ndarray((HDR,), np.float64, buf, 0)
        self.fault = np.ndarray((FAULT_BYTES,), np.uint8, buf, 8 * HDR)
        off = 8 * HDR + FAULT_BYTES
        n = self.stats_size
        self.rings = tuple(np.ndarray((n,), np.float64, buf, off + 8 * n * k) for k in range(3))
        self.cmd = np.ndarray((C_HDR + 6 * self.max_waypoints,), np.float64, self.shm_cmd.buf, 0)
        if self.owner:
            self.state[:] = 0.0
            self.cmd[:C_HDR] = 0.0

    @property
    def names(self) -> tuple[str, str]:
        return self.shm_state.name, self.shm_cmd.name

    def fault_text(self) -> str:
        snap = None
        for _ in range(1000):
            s1 = self.state[SEQ]
            if s1 % 2 == 0:
                n = int(self.state[FAULT_LEN])
                raw = bytes(self.fault[:max(0, min(n, FAULT_BYTES))])
                if self.state[SEQ] == s1:
                    snap = raw
                    break
            time.sleep(0)
        return (snap or b"").decode("utf-8", "replace")

    def close(self) -> None:
        # Drop the numpy views first: a SharedMemory cannot close while views export its buffer.
        self.state = self.fault = self.cmd = None
        self.rings = ()
        for shm in (self.shm_state, self.shm_cmd):
            try:
                shm.close()
            except (BufferError, OSError):
                pass
            if self.owner:
                try:
                    shm.unlink()
                except FileNotFoundError:
                    pass


class WaypointStreamer:
    """Streams a list of joint waypoints through one ruckig generator, rest to rest at each."""

    def __init__(self, inner):
        self.inner = inner
        self.waypoints: np.ndarray | None = None
        self.index = 0

    def reset(self, q, dq=None, ddq=None) -> None:
        self.inner.reset(q, dq, ddq)
        self.waypoints, self.index = None, 0

    def set_target(self, q, dq=None) -> None:
        w = np.asarray(q, dtype=float)
        self.waypoints = w.reshape(1, -1) if w.ndim == 1 else w
        self.index = 0
        self.inner.set_target(self.waypoints[0])

    def request_stop(self) -> float:
        self.waypoints = None          # a stop ends the list; the index says how far it got
        return self.inner.request_stop()

    def step(self):
        q, dq, ddq, done = self.inner.step()
        w = self.waypoints
        if done and w is not None and self.index < len(w) - 1:
            self.index += 1
            self.inner.set_target(w[self.index])
            done = False
        return q, dq, ddq, done


class _QuitFlag:
    """``run_realtime``'s stop event: the owner's quit flag, the owner gone, or SIGTERM/SIGHUP."""

    def __init__(self, cmd: np.ndarray, parent_pid: int):
        self.cmd, self.parent_pid = cmd, parent_pid
        self.signum = 0              # the terminating signal that arrived (0: none)

    def on_signal(self, signum, frame) -> None:
        if not self.signum:
            self.signum = int(signum)

    def is_set(self) -> bool:
        return self.signum != 0 or self.cmd[C_QUIT] != 0.0 or os.getppid() != self.parent_pid


class _MailboxLoop(ControlLoop):
    """A ControlLoop that takes its commands from, and publishes its state to, the mailbox."""

    def attach(self, box: _Mailbox) -> None:
        self.box = box
        self._gen = 0.0
        self._stops = 0.0
        self._resets = 0.0
        self._fault_pub = ""

    def _poll_commands(self) -> None:
        cmd = self.box.cmd
        if cmd[C_GEN] != self._gen:
            hdr = _seq_read(cmd, 0, C_HDR, tries=1)
            if hdr is not None:
                n = int(hdr[C_COUNT])
                body = _seq_read(cmd, C_HDR, C_HDR + 6 * n, tries=1)
                if body is not None and cmd[C_GEN] == hdr[C_GEN]:
                    self._gen = hdr[C_GEN]
                    if n:
                        self.set_target(body.reshape(n, 6))
            # else: the owner is mid-write; look again next cycle
        if cmd[C_STOPS] != self._stops:
            self._stops = cmd[C_STOPS]
            self.request_stop()
        if cmd[C_RESETS] != self._resets:
            # The operator's reset (rare; it may block on a state read): clear the gate's latch
            # and the loop's fault, and hold where the arm is.
            self._resets = cmd[C_RESETS]
            self._finish_stop()            # one call on the control interface at a time
            reset = getattr(self.robot, "reset", None)
            if reset is not None:
                reset()
            try:
                self.clear_fault()
            except ConnectionError as e:
                self._halt(f"link lost: {e}")

    def _stop_arm(self) -> None:
        """servoStop, sent from a helper thread when the driver's stop blocks (ur_rtde waits for the
        controller's answer with the GIL released: ~1 s over a link delayed 0.5 s each way, and
        3 s and more on a loaded host once the watchdog had stopped the script). Sent from the
        loop, the loop published nothing meanwhile, so the owner could not see the arm come to
        rest ("rest not confirmed" with the arm at rest). The loop goes on reading and publishing
        the state; it sends nothing else on the control interface while the stop is in flight
        (no watchdog kicks: if the stop takes longer than the watchdog's period, the controller
        stops the program, which stops the arm too)."""
        inner = getattr(self.robot, "robot", self.robot)       # GatedRobot -> the driver
        if not getattr(inner, "blocking_stop", False):
            super()._stop_arm()
            return
        if self._stop_in_flight():
            return
        self._stopper = threading.Thread(target=super()._stop_arm, name="servo-stop", daemon=True)
        self._stopper.start()

    def _stop_in_flight(self) -> bool:
        th = getattr(self, "_stopper", None)
        return th is not None and th.is_alive()

    def _finish_stop(self, timeout: float = 5.0) -> None:
        th = getattr(self, "_stopper", None)
        if th is not None:
            th.join(timeout)

    def _halt(self, reason: str) -> None:
        if reason.startswith("ConnectionError: "):          # one wording for every lost-link path
            reason = "link lost: " + reason[len("ConnectionError: "):]
        super()._halt(reason)
        # Publish the reason before the loop stops the arm: ur_rtde's servoStop waits for the
        # controller's answer, which a frozen stream delays by seconds.
        self.publish()

    def tick(self) -> bool:
        self._poll_commands()
        before = self.last_state
        ok = super().tick()
        if self.fault and self.last_state is before:
            self._observe_after_link_loss()
        self.publish()
        return ok

    def _observe_after_link_loss(self) -> None:
        """The state read failed after a fault (the link is down): watch the arm through the
        driver's read-only path, so the owner can confirm it came to rest. Nothing is commanded."""
        inner = getattr(self.robot, "robot", self.robot)       # GatedRobot -> the driver
        observe = getattr(inner, "observed_state", None)
        st = None
        if observe is not None:
            try:
                st = observe()
            except ConnectionError:
                st = None
        if st is not None:
            self.last_state = st                  # connected=False: the control link is still down
        elif self.last_state is not None and self.last_state.connected:
            # the last good state is all there is: say it is not live
            self.last_state = dataclasses.replace(self.last_state, connected=False)

    def publish(self) -> None:
        s = self.box.state
        st = self.last_state
        stats = self.stats
        s[SEQ] += 1.0                               # odd: writing
        if st is not None:
            s[T] = st.t
            s[Q] = st.q
            s[DQ] = st.dq
            s[POSE] = st.tcp_pose
            s[TCP_SPEED] = st.tcp_speed
            s[TCP_FORCE] = st.tcp_force
            s[ROBOT_MODE] = st.robot_mode
            s[SAFETY_MODE] = st.safety_mode
            s[SAFETY_BITS] = st.safety_status_bits
            s[RUNTIME] = st.runtime_state
            s[CONNECTED] = st.connected
        w = self.streamer.waypoints
        s[WP_INDEX] = self.streamer.index
        if w is not None:
            s[WP_COUNT] = len(w)
        s[DONE] = self.done
        s[GEN_APPLIED] = self._gen
        s[STOPS_APPLIED] = self._stops
        s[RESETS_APPLIED] = self._resets
        s[CYCLES] = stats.n
        s[OVER_2X] = stats.over_2x
        s[MISSED] = stats.missed
        s[MAX_ERR] = stats.max_abs_err
        s[MAX_COMPUTE] = stats.max_compute
        s[HEARTBEAT] = time.monotonic()
        if self.force_trip_at is not None:
            s[FORCE_TRIP_T] = self.force_trip_at
        if self.fault is not self._fault_pub:       # rare: only when the reason changes
            raw = self.fault.encode("utf-8", "replace")[:FAULT_BYTES]
            self.box.fault[:len(raw)] = np.frombuffer(raw, np.uint8)
            s[FAULT_LEN] = len(raw)
            self._fault_pub = self.fault
        s[SEQ] += 1.0                               # even: done


def _tcp_kinematics(robot, robot_cfg, kin, given: bool, tolerance: float):
    """The kinematics the child's gate checks limits with: at the TCP the controller reports.

    A real controller applies its own TCP offset (set on the pendant) to every pose it
    reports and to its safety limits. With a TCP from the owner (the planner's) the two must
    agree, or the gate would check a point the arm is not at: startup fails with the
    difference. Without one, the controller's TCP is taken. The mock arm is built on ``kin``."""
    if robot_cfg.get("type") != "ur_rtde":
        return kin
    from planning.frames import pose_to_matrix
    from planning.ur5e import UR5e
    st = robot.state()
    q = np.asarray(st.q, dtype=float)
    base_T_tcp = pose_to_matrix(st.tcp_pose)
    if given:
        off = float(np.linalg.norm(kin.fk(q)[:3, 3] - base_T_tcp[:3, 3]))
        if off > tolerance:
            raise ValueError(f"the controller's TCP is {off * 1000:.1f} mm from the planner's (flange_T_tcp z "
                             f"{kin.flange_T_tcp[2, 3]:.4f} m) (fix: set the TCP offset on the pendant to the "
                             f"gripper's, or geometry.gripper.tcp_depth)")
        return kin
    base_T_flange = UR5e(np.eye(4)).fk(q)
    return UR5e(np.linalg.inv(base_T_flange) @ base_T_tcp)


def _child_main(names, robot_cfg, limits_cfg, opts) -> None:
    # Ctrl-C reaches the whole process group: the owner decides, the child must not die mid-stop.
    # SIGTERM/SIGHUP (systemd, a closed terminal, the owner's terminate()) end the loop with a stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    box = _Mailbox(opts["max_waypoints"], opts["stats_size"], names)
    quit_flag = _QuitFlag(box.cmd, opts["parent_pid"])
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, quit_flag.on_signal)
    robot = None

    def fail(msg: str) -> None:
        raw = msg.encode("utf-8", "replace")[:FAULT_BYTES]
        box.state[SEQ] += 1.0
        box.fault[:len(raw)] = np.frombuffer(raw, np.uint8)
        box.state[FAULT_LEN] = len(raw)
        box.state[STATUS] = FAILED
        box.state[SEQ] += 1.0

    try:
        from drivers.clock import WallClock
        from drivers.factory import make_robot
        from planning.motion import JointStreamer
        from planning.ur5e import UR5e
        from safety.gate import GatedRobot, SafetyGate
        from safety.limits import limits_from_config
        from safety.monitors import ForceMonitor

        clock = WallClock()
        kin = UR5e(opts["flange_T_tcp"])
        robot = make_robot(robot_cfg, clock=clock, kin=kin)
        robot.connect()                             # before any thread of ours starts
        # the mock arm lives in this process (it dies and hangs with the loop): no watchdog to arm
        wd = opts["watchdog_hz"] if robot_cfg.get("type") != "mock" else None
        kin = _tcp_kinematics(robot, robot_cfg, kin, opts["flange_T_tcp"] is not None, opts["tcp_tolerance"])
        limits = limits_from_config(limits_cfg, opts["geometry"], kin)
        gated = GatedRobot(robot, SafetyGate(limits, kin), stop_decel=opts["stop_decel"])
        # the collision check at 500 Hz on the measured wrench, with the limits the gate uses
        # (the supervisor's ForceMonitor stays as a second layer)
        force = ForceMonitor(limits.tcp_force, limits.force_samples) if opts["force_check"] else None
        period = opts["period"]
        streamer = WaypointStreamer(JointStreamer(dt=period, v_max=opts["v_max"], a_max=opts["a_max"]))
        loop = _MailboxLoop(gated, streamer, clock, period=period, lookahead=opts["lookahead"],
                            gain=opts["gain"], stop_decel=opts["stop_decel"], stale_limit=opts["stale_limit"],
                            stats_size=opts["stats_size"], stats_arrays=box.rings, kick_watchdog=bool(wd),
                            force_monitor=force, force_stop_decel=opts["force_stop_decel"])
        loop.attach(box)
        loop.sync_from_robot()
        loop.publish()
    except Exception as e:  # noqa: BLE001 -- reported to the owner, who raises it
        fail(f"startup: {type(e).__name__}: {e}")
        if robot is not None:
            try:
                robot.disconnect()
            except Exception:  # noqa: BLE001, S110
                pass
        box.close()
        return

    def arm_watchdog() -> None:
        # Armed last, right before the loop's first kick (after enter_realtime's full collector
        # pass, which takes over a watchdog period on a loaded host); nothing moves before it.
        # From here a dead or hung child stops the arm on the controller.
        if wd:
            robot.set_watchdog(wd)
            robot.kick_watchdog()
        box.state[WATCHDOG_HZ] = float(wd or 0.0)
        loop.publish()
        box.state[STATUS] = RUNNING             # the owner's start() returns now

    try:
        loop.run_realtime(quit_flag, priority=opts["priority"], cpu=opts["cpu"], lock_memory=opts["lock_memory"],
                          on_start=arm_watchdog)
    except Exception as e:  # noqa: BLE001 -- reported to the owner (start() raises it while STARTING)
        if box.state[STATUS] == STARTING:
            fail(f"startup: controller watchdog: {type(e).__name__}: {e}")
        else:
            loop._halt(f"control loop: {type(e).__name__}: {e}")
    finally:
        # run_realtime's own finally sent servoStop (it returns once the arm is at rest)
        if loop.rt_status is not None:
            box.state[FIFO] = float(loop.rt_status.fifo)
        if quit_flag.signum:
            _observe_stop(loop)
            loop._halt(f"control process stopped by {_signal_name(quit_flag.signum)}: servoStop sent, "
                       f"control script stopped")
        loop.publish()
        try:
            robot.disconnect()               # stops the control script (ur_rtde: stopScript)
        except Exception:  # noqa: BLE001, S110 -- best effort on the way out
            pass
        box.state[STATUS] = EXITED
        box.close()
    if quit_flag.signum:
        raise SystemExit(128 + quit_flag.signum)


def _observe_stop(loop, timeout: float = 2.0) -> None:
    """After the stop on a signal: read the arm until it is at rest, so the owner sees where it stopped."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            st = loop.robot.state()
        except Exception:  # noqa: BLE001 -- the link may be what is failing
            return
        loop.last_state = st
        if float(np.max(np.abs(st.dq))) < 1e-3:
            return
        time.sleep(0.004)


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


@dataclass
class ControlState:
    """What the control process last published (a copy; ``age`` on the owner's monotonic clock)."""

    t: float
    q: np.ndarray
    dq: np.ndarray
    tcp_pose: np.ndarray
    tcp_speed: np.ndarray
    tcp_force: np.ndarray       # [F (N), M (N m)] at the TCP, as the driver reports it
    robot_mode: int
    safety_mode: int
    safety_status_bits: int
    runtime_state: int
    connected: bool
    waypoint_index: int
    waypoint_count: int
    done: bool
    targets_applied: int        # generation of the last waypoint list the loop took
    stops_applied: int
    resets_applied: int
    cycles: int
    age: float                  # s since the loop last published
    alive: bool


class ControlProcess:
    """A ControlLoop in a child process; see the module doc. Not thread-safe for writers
    beyond its own lock: one owner calls set_targets/request_stop."""

    def __init__(self, robot_cfg: dict, limits_cfg: dict | None = None, *, period: float = 0.002,
                 v_max=None, a_max=None, lookahead: float = 0.1, gain: float = 300.0, stop_decel: float = 10.0,
                 stale_limit: int = 25, priority: int | None = 80, cpu: int | None = None,
                 lock_memory: bool = True, max_waypoints: int = 1024, stats_size: int = 1 << 16,
                 start_method: str = "spawn", start_timeout: float = 60.0, flange_T_tcp=None, geometry=None,
                 tcp_tolerance: float = 0.003, watchdog_hz: float | None = 10.0, force_check: bool = True,
                 force_stop_decel: float = 20.0, hang_limit: float | None = None):
        from drivers.clock import WallClock
        from drivers.factory import make_robot
        from planning.ur5e import UR5e
        from safety.limits import limits_from_config
        if start_method not in ("spawn", "forkserver"):
            # fork would copy the owner's threads' locks and any ur_rtde state: never.
            raise ValueError(f"start_method: 'spawn' or 'forkserver', got {start_method!r}")
        if not period > 0:
            raise ValueError(f"period: must be > 0, got {period}")
        # watchdog_hz: the controller stops the program when no kick came for 1/this s (None: not armed,
        # tests of the loop alone); it must leave room for a few missed cycles
        if watchdog_hz is not None and not (0 < watchdog_hz <= 0.25 / period):
            from planning.validate import ConfigError
            raise ConfigError(f"control.watchdog_hz: must be in (0, {0.25 / period:g}] Hz (a watchdog period of "
                              f"4 control cycles or more), got {watchdog_hz:g} (fix: 10)")
        # flange_T_tcp: the planner's TCP (the gate checks limits there; a real controller's must
        # match it); None: the controller's own (ur_rtde) or the model's default (mock).
        # geometry: the cell's, for the limits' defaults (workspace box, tray keep-out plane).
        kin = UR5e(flange_T_tcp)
        # Validate the configs here, so bad YAML is a ConfigError in the owner, not a dead child.
        make_robot(dict(robot_cfg), clock=WallClock(), kin=kin)
        limits_from_config(limits_cfg, geometry, kin)
        self.robot_cfg, self.limits_cfg = dict(robot_cfg), limits_cfg
        self.period = float(period)
        self.opts = {
            "period": self.period, "lookahead": float(lookahead), "gain": float(gain),
            "stop_decel": float(stop_decel), "stale_limit": int(stale_limit), "priority": priority, "cpu": cpu,
            "lock_memory": bool(lock_memory), "max_waypoints": int(max_waypoints), "stats_size": int(stats_size),
            "v_max": np.asarray(kin.v_max if v_max is None else v_max, dtype=float) * np.ones(6),
            "a_max": np.asarray(kin.a_max if a_max is None else a_max, dtype=float) * np.ones(6),
            "parent_pid": os.getpid(),
            "flange_T_tcp": None if flange_T_tcp is None else kin.flange_T_tcp.copy(), "geometry": geometry,
            "tcp_tolerance": float(tcp_tolerance),
            "watchdog_hz": None if watchdog_hz is None else float(watchdog_hz), "force_check": bool(force_check),
            "force_stop_decel": float(force_stop_decel),
        }
        # a running child silent for this long is hung (fault()); by then the controller's watchdog
        # has stopped the program (3 of its periods, at least 0.5 s: a loaded host stalls a while)
        self.hang_limit = float(hang_limit) if hang_limit is not None else max(
            0.5, 3.0 / watchdog_hz if watchdog_hz else 1.0)
        self.start_method = start_method
        self.start_timeout = float(start_timeout)
        self._box: _Mailbox | None = None
        self._proc = None
        self._lock = threading.Lock()
        self._gen = 0
        self._last_fault = ""

    # -- life cycle -------------------------------------------------------------------
    def start(self) -> Self:
        if self._proc is not None:
            raise ControlProcessError("start: already started (fix: close() first)")
        self._box = _Mailbox(self.opts["max_waypoints"], self.opts["stats_size"])
        ctx = mp.get_context(self.start_method)
        self._proc = ctx.Process(target=_child_main, name="control-loop", daemon=True,
                                 args=(self._box.names, self.robot_cfg, self.limits_cfg, self.opts))
        self._proc.start()
        t_end = time.monotonic() + self.start_timeout
        while self._box.state[STATUS] == STARTING and self._proc.is_alive() and time.monotonic() < t_end:
            time.sleep(0.01)
        status = self._box.state[STATUS]
        if status != RUNNING:
            why = self._box.fault_text() or (
                f"no answer within {self.start_timeout:.0f} s" if self._proc.is_alive()
                else f"exited ({_describe_exit(self._proc.exitcode)})")
            self.close()
            raise ControlProcessError(f"control process did not start: {why}")
        return self

    def close(self, timeout: float = 10.0) -> LoopSummary | None:
        """Stop the loop (the arm is stopped by the child on its way out), join, free the memory.
        Returns the final stats (None if never started). Safe to call twice."""
        proc, box = self._proc, self._box
        if proc is None and box is None:
            return None
        summary = None
        if box is not None:
            box.cmd[C_QUIT] = 1.0
        if proc is not None:
            proc.join(timeout)
            if proc.is_alive():
                proc.terminate()
                proc.join(2.0)
            if proc.is_alive():
                proc.kill()
                proc.join(2.0)
        if box is not None:
            self._last_fault = self.fault()
            if box.state[CYCLES] > 0:
                summary = self.stats()
            box.close()
        self._proc, self._box = None, None
        return summary

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def _require(self, what: str) -> _Mailbox:
        if self._box is None:
            raise ControlProcessError(f"{what}: control process not started (fix: start() first)")
        return self._box

    # -- commands ---------------------------------------------------------------------
    def set_targets(self, q_waypoints) -> int:
        """Replace the waypoint list (N x 6 joint angles, or one 6-vector); returns its generation."""
        box = self._require("set_targets")
        if not self.alive:
            raise ControlProcessError(f"set_targets: the control process is not running ({self.fault()})")
        w = np.asarray(q_waypoints, dtype=float)
        if w.ndim == 1:
            w = w.reshape(1, -1)
        if w.ndim != 2 or w.shape[1] != 6 or len(w) == 0:
            raise ValueError(f"set_targets: expected (N, 6) joint waypoints, got shape {np.shape(q_waypoints)}")
        if len(w) > box.max_waypoints:
            raise ValueError(f"set_targets: {len(w)} waypoints, at most {box.max_waypoints} "
                             f"(fix: ControlProcess(max_waypoints=...))")
        if not np.all(np.isfinite(w)):
            raise ValueError("set_targets: waypoints must be finite")
        with self._lock:
            cmd = box.cmd
            self._gen += 1
            cmd[C_SEQ] += 1.0
            cmd[C_HDR:C_HDR + w.size] = w.reshape(-1)
            cmd[C_COUNT] = len(w)
            cmd[C_GEN] = self._gen
            cmd[C_SEQ] += 1.0
            return self._gen

    def request_stop(self) -> None:
        """Jerk-limited stop to rest (the rest of the waypoint list is dropped)."""
        box = self._require("request_stop")
        with self._lock:
            box.cmd[C_STOPS] += 1.0

    def reset_fault(self) -> int:
        """After the operator's reset: clear the gate's latch and the loop's fault; the loop
        holds the arm where it is until new targets come. Returns the reset count to wait for
        in ``state().resets_applied``. (A protective stop on the real arm must be unlocked on
        the pendant first; restarting the control script is the driver's ``reupload_script``.)"""
        box = self._require("reset_fault")
        with self._lock:
            box.cmd[C_RESETS] += 1.0
            return int(box.cmd[C_RESETS])

    # -- reads ------------------------------------------------------------------------
    def state(self) -> ControlState:
        box = self._require("state")
        s = _seq_read(box.state, 0, HDR)
        if s is None:
            raise ControlProcessError("state: the control process kept writing (no consistent read)")
        return ControlState(
            t=float(s[T]), q=s[Q].copy(), dq=s[DQ].copy(), tcp_pose=s[POSE].copy(),
            tcp_speed=s[TCP_SPEED].copy(), tcp_force=s[TCP_FORCE].copy(),
            robot_mode=int(s[ROBOT_MODE]), safety_mode=int(s[SAFETY_MODE]), safety_status_bits=int(s[SAFETY_BITS]),
            runtime_state=int(s[RUNTIME]), connected=bool(s[CONNECTED]), waypoint_index=int(s[WP_INDEX]),
            waypoint_count=int(s[WP_COUNT]), done=bool(s[DONE]), targets_applied=int(s[GEN_APPLIED]),
            stops_applied=int(s[STOPS_APPLIED]), resets_applied=int(s[RESETS_APPLIED]), cycles=int(s[CYCLES]),
            age=time.monotonic() - float(s[HEARTBEAT]) if s[HEARTBEAT] else float("inf"), alive=self.alive)

    def final_state(self) -> ControlState | None:
        """What a child that exited on its own published last (after its stop); None while it
        runs, when it died without a word (SIGKILL, a crash), or after close()."""
        if self._box is None or self.alive or self._box.state[STATUS] != EXITED:
            return None
        return self.state()

    def stats(self) -> LoopSummary:
        """Period-error percentiles over the child's ring window, computed here (not in the loop)."""
        box = self._require("stats")
        s = _seq_read(box.state, 0, HDR)
        if s is None:
            raise ControlProcessError("stats: no consistent read")
        # The rings are copied without the lock: a sample or two may be one cycle newer.
        ls = LoopStats(self.period, box.stats_size, tuple(r.copy() for r in box.rings))
        ls.n, ls.over_2x, ls.missed = int(s[CYCLES]), int(s[OVER_2X]), int(s[MISSED])
        ls.max_abs_err, ls.max_compute = float(s[MAX_ERR]), float(s[MAX_COMPUTE])
        return ls.summary()

    @property
    def watchdog_hz(self) -> float:
        """The controller watchdog's frequency the child armed (0: not armed)."""
        return 0.0 if self._box is None else float(self._box.state[WATCHDOG_HZ])

    @property
    def exitcode(self) -> int | None:
        return None if self._proc is None else self._proc.exitcode

    def force_trip_t(self) -> float | None:
        """Wall-clock (monotonic) time the child's 500 Hz force check tripped; None if it did not."""
        if self._box is None:
            return None
        t = float(self._box.state[FORCE_TRIP_T])
        return t if t else None

    def fault(self) -> str:
        """Why streaming stopped ("" while it runs); a child that died, or exited unasked, says so."""
        if self._box is None:
            return self._last_fault
        text = self._box.fault_text()
        proc = self._proc
        if proc is not None and not proc.is_alive():
            exited = self._box.state[STATUS] == EXITED
            if not exited or self._box.cmd[C_QUIT] == 0.0:
                died = f"control process {'exited' if exited else 'died'} ({_describe_exit(proc.exitcode)})"
                return f"{died}; last fault: {text}" if text else died
        elif not text and proc is not None and self._box.state[STATUS] == RUNNING:
            beat = float(self._box.state[HEARTBEAT])
            age = time.monotonic() - beat if beat else 0.0
            if age > self.hang_limit:
                return f"control process hung: no cycle published for {age:.2f} s ({self.watchdog_note()})"
        return text

    def watchdog_note(self) -> str:
        """What stops the arm when the child cannot: for the owner's fault reason."""
        hz = self.watchdog_hz
        if not hz:
            return "no controller watchdog armed"
        return f"the controller's watchdog stops the program {1.0 / hz:.2f} s after the last kick"


def _describe_exit(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        return _signal_name(-code)
    if code > 128:                          # the child's own exit on SIGTERM/SIGHUP: 128 + signum
        return f"exit code {code}, {_signal_name(code - 128)}"
    return f"exit code {code}"
