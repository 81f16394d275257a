"""Monitors: conditions that must stop the cell, checked every control or supervisor cycle.

Each monitor's ``check(now, robot_state, camera_t, loop_stats) -> Trip | None``
is cheap and side-effect free apart from its own small memory (debounce
counters, the last time a timestamp advanced). ``now`` and every timestamp are
on the same clock (the SimClock in dry runs). Robot state is duck-typed on the
RobotState fields (t, tcp_force, safety_mode, safety_status_bits,
runtime_state, connected); loop_stats on LoopStats (``missed``, ``over_2x``).
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass

# UR safety modes (RTDE) in which the arm may move: NORMAL, REDUCED.
_MOVING_MODES = (1, 2)
_MODE_NAMES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
               6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
BIT_PROTECTIVE = 1 << 2
BIT_EMERGENCY = 1 << 7
BIT_SAFEGUARD = 1 << 4
BIT_VIOLATION = 1 << 8
BIT_FAULT = 1 << 9
RUNTIME_PLAYING = 2
_RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}


@dataclass(frozen=True)
class Trip:
    kind: str      # emergency_stop | protective_stop | safety_mode | program_stopped | link_lost |
                   # state_stale | camera_stale | collision | deadline
    reason: str
    t: float


class SafetyModeMonitor:
    """Controller safety mode and status bits: protective / emergency stop -> FAULT."""

    def __init__(self, require_program: bool = True, program_grace: float = 0.006):
        self.require_program = require_program
        # s of state packages (the state's own clock) that a program stop with normal safety must
        # last before it trips as one: a safety stop may end the program a package before the
        # safety mode shows, and the cause must then name the safety stop
        self.program_grace = float(program_grace)
        self.reset()

    def reset(self) -> None:
        self._stopped_t = None        # state time a program stop (normal safety) was first seen

    def check(self, now, robot_state, camera_t=None, loop_stats=None) -> Trip | None:
        st = robot_state
        if st is None:
            return None                    # freshness is StateFreshnessMonitor's job
        if not getattr(st, "connected", True):
            return Trip("link_lost", "robot link lost", now)
        bits = int(getattr(st, "safety_status_bits", 1))
        mode = int(getattr(st, "safety_mode", 1))
        if bits & BIT_EMERGENCY or mode in (6, 7):
            return Trip("emergency_stop", f"emergency stop (safety mode {_MODE_NAMES.get(mode, mode)}, "
                                          f"bits 0x{bits:x})", now)
        if bits & BIT_PROTECTIVE or mode == 3:
            return Trip("protective_stop", f"protective stop (safety mode {_MODE_NAMES.get(mode, mode)}, "
                                           f"bits 0x{bits:x})", now)
        if bits & (BIT_SAFEGUARD | BIT_VIOLATION | BIT_FAULT) or mode not in _MOVING_MODES:
            return Trip("safety_mode", f"safety mode {_MODE_NAMES.get(mode, mode)} (bits 0x{bits:x})", now)
        if self.require_program and int(getattr(st, "runtime_state", RUNTIME_PLAYING)) != RUNTIME_PLAYING:
            t = float(getattr(st, "t", now))
            if self._stopped_t is None or t < self._stopped_t:
                self._stopped_t = t
            if t - self._stopped_t < self.program_grace - 1e-9:
                return None
            rs = int(st.runtime_state)
            # The same words as the driver's reason: whichever sees the stop first, the cause reads alike.
            return Trip("program_stopped", f"program stopped on the controller: control script not running "
                                           f"({_RUNTIME_NAMES.get(rs, f'runtime state {rs}')})", now)
        self._stopped_t = None
        return None


class StateFreshnessMonitor:
    """The robot state's timestamp must advance: stuck for more than ``timeout`` s -> link lost.

    Works whatever clock the timestamp is on (it watches for change, measured on
    ``now``); a state older than ``timeout`` on the host clock also trips.
    """

    def __init__(self, timeout: float = 0.05, same_clock: bool = True):
        self.timeout = float(timeout)
        self.same_clock = same_clock
        self.reset()

    def reset(self) -> None:
        self._last_t = None
        self._since = None

    def check(self, now, robot_state, camera_t=None, loop_stats=None) -> Trip | None:
        if robot_state is None:
            if self._since is None:
                self._since = now
            if now - self._since > self.timeout:
                return Trip("state_stale", f"no robot state for {now - self._since:.3f} s", now)
            return None
        t = float(robot_state.t)
        if self._last_t is None or t != self._last_t:
            self._last_t, self._since = t, now
        stuck = now - self._since
        if stuck > self.timeout:
            return Trip("state_stale", f"robot state timestamp frozen for {stuck * 1000:.0f} ms "
                                       f"(limit {self.timeout * 1000:.0f} ms)", now)
        if self.same_clock and now - t > self.timeout:
            return Trip("state_stale", f"robot state {(now - t) * 1000:.0f} ms old "
                                       f"(limit {self.timeout * 1000:.0f} ms)", now)
        return None


class CameraStalenessMonitor:
    """The latest camera frame must be younger than ``timeout`` (None: no frame since start)."""

    def __init__(self, timeout: float = 0.5):
        self.timeout = float(timeout)
        self.reset()

    def reset(self) -> None:
        self._start = None

    def check(self, now, robot_state=None, camera_t=None, loop_stats=None) -> Trip | None:
        if self._start is None:
            self._start = now
        if camera_t is None:
            if now - self._start > self.timeout:
                return Trip("camera_stale", f"no camera frame for {now - self._start:.2f} s", now)
            return None
        age = now - float(camera_t)
        if age > self.timeout:
            return Trip("camera_stale", f"camera frame {age:.2f} s old (limit {self.timeout:.2f} s)", now)
        return None


class ForceMonitor:
    """TCP force magnitude over ``limit`` N for ``samples`` consecutive checks -> collision.

    Food contact forces sit below the F/T noise; this guards against driving the
    fingers into the tray. The debounce keeps single noise spikes from tripping.
    """

    def __init__(self, limit: float = 40.0, samples: int = 3):
        self.limit = float(limit)
        self.samples = int(samples)
        self.reset()

    def reset(self) -> None:
        self._count = 0

    def check(self, now, robot_state, camera_t=None, loop_stats=None) -> Trip | None:
        if robot_state is None or getattr(robot_state, "tcp_force", None) is None:
            return None
        # scalar arithmetic, no array: the control child runs this every 2 ms cycle
        f = robot_state.tcp_force
        mag = math.sqrt(float(f[0]) ** 2 + float(f[1]) ** 2 + float(f[2]) ** 2)
        if not math.isfinite(mag):
            return Trip("collision", "TCP force reading is not finite", now)
        if mag > self.limit:
            self._count += 1
            if self._count >= self.samples:
                return Trip("collision", f"TCP force {mag:.1f} N over {self.limit:.1f} N "
                                         f"for {self._count} samples", now)
        else:
            self._count = 0
        return None


class DeadlineMonitor:
    """Control-loop deadline misses (``missed`` + ``over_2x``) over ``max_missed`` within ``window`` s."""

    def __init__(self, max_missed: int = 10, window: float = 1.0):
        self.max_missed = int(max_missed)
        self.window = float(window)
        self.reset()

    def reset(self) -> None:
        self._hist: collections.deque = collections.deque()

    @staticmethod
    def _count(stats) -> int:
        if isinstance(stats, dict):
            return int(stats.get("missed", 0)) + int(stats.get("over_2x", 0))
        return int(getattr(stats, "missed", 0)) + int(getattr(stats, "over_2x", 0))

    def check(self, now, robot_state=None, camera_t=None, loop_stats=None) -> Trip | None:
        if loop_stats is None:
            return None
        c = self._count(loop_stats)
        h = self._hist
        h.append((now, c))
        # Keep one sample at or before the window's start as the baseline.
        while len(h) >= 2 and h[1][0] <= now - self.window:
            h.popleft()
        missed = c - h[0][1]
        if missed > self.max_missed:
            return Trip("deadline", f"{missed} control deadlines missed within {self.window:.1f} s "
                                    f"(limit {self.max_missed})", now)
        return None


class MonitorSet:
    """All monitors; ``check`` returns the first trip (most severe first) or None."""

    def __init__(self, monitors):
        self.monitors = list(monitors)
        self.tripped: Trip | None = None

    @classmethod
    def from_limits(cls, limits, camera: bool = True, require_program: bool = True) -> MonitorSet:
        mons = [SafetyModeMonitor(require_program), StateFreshnessMonitor(limits.state_timeout),
                ForceMonitor(limits.tcp_force, limits.force_samples),
                DeadlineMonitor(limits.max_missed, limits.miss_window)]
        if camera:
            mons.append(CameraStalenessMonitor(limits.camera_timeout))
        return cls(mons)

    def reset(self) -> None:
        self.tripped = None
        for m in self.monitors:
            m.reset()

    def check(self, now, robot_state, camera_t=None, loop_stats=None) -> Trip | None:
        """Every monitor sees every sample (so debounce and freshness memories stay current)."""
        first = None
        for m in self.monitors:
            trip = m.check(now, robot_state, camera_t, loop_stats)
            if trip is not None and first is None:
                first = trip
        if first is not None and self.tripped is None:
            self.tripped = first
        return first
