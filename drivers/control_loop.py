"""The 500 Hz control loop: read the robot state, step the trajectory streamer, send servoJ.

``ControlLoop(robot, streamer, clock)`` streams ``streamer.step()`` to whatever
robot object it is given (the cell hands it a ``safety.gate.GatedRobot``, so every
command passes the gate). Two ways to run it:

- lock-step (dry runs, tests): the owner calls ``tick()`` and then advances the
  ``SimClock`` by one period (``run_for(seconds)`` does both);
- real time: ``run_realtime(stop_event)`` in its own thread or process, on the wall
  clock, with the collector frozen and off, SCHED_FIFO when permitted and
  sleep-then-spin to each deadline (drivers/rt.py). Nothing in the cycle logs,
  opens files or grows a container; ``LoopStats`` writes into preallocated rings.

Other threads talk to a running loop through ``set_target``/``request_stop``
(a mailbox applied at the start of the next cycle), and read ``last_state``,
``stats`` and ``fault``. The loop stops sending commands (and says why in
``fault``) when the state read fails (link lost), when the robot reports it may
not move (protective/emergency stop, program stopped), or when a command raises
(a safety trip from the gate). When the controller refuses a command (the script
halted), the state stream may show the reason a cycle later: the loop then waits up
to ``refusal_grace`` (10 ms, on its clock) and reports the robot's own stop reason
("protective stop") rather than the refusal. Deciding what happens next is the
supervisor's job. drivers/control_process.py runs this loop in its own process.
"""
from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

import numpy as np

from drivers import rt
from drivers.robot import RobotError, describe_stop


@dataclass
class LoopSummary:
    cycles: int
    p50: float          # s, |period error| percentiles over the ring window
    p99: float
    p999: float
    max: float          # s, max |period error| over the whole run
    over_2x: int        # cycles whose period exceeded 2x the nominal period (whole run)
    missed: int         # deadlines skipped because a cycle overran (whole run)
    compute_p99: float  # s, tick duration p99
    compute_max: float

    def line(self) -> str:
        us = 1e6
        return (f"cycles {self.cycles:7d}  period error p50 {self.p50 * us:7.1f} us  p99 {self.p99 * us:7.1f} us  "
                f"p99.9 {self.p999 * us:7.1f} us  max {self.max * us:8.1f} us  >2x period {self.over_2x:4d}  "
                f"missed {self.missed:4d}  tick p99 {self.compute_p99 * us:6.1f} us")


class LoopStats:
    """Cycle timing in preallocated rings (no allocation per cycle beyond the float boxes)."""

    def __init__(self, period: float, size: int = 1 << 16, arrays=None):
        """``arrays``: (period_err, late, compute) float64 views of length ``size`` to record
        into (shared memory, so another process can read the rings without copying here)."""
        self.period = float(period)
        self.size = int(size)
        if arrays is None:
            arrays = (np.zeros(self.size), np.zeros(self.size), np.zeros(self.size))
        for a in arrays:
            if a.shape != (self.size,) or a.dtype != np.float64:
                raise ValueError(f"LoopStats: arrays must be float64 of shape ({self.size},), got {a.shape} {a.dtype}")
        self.period_err, self.late, self.compute = arrays   # actual - nominal period; start - deadline; tick
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self.over_2x = 0
        self.missed = 0
        self.max_abs_err = 0.0
        self.max_compute = 0.0
        self.last_start = None
        self.last_end = 0.0

    def record(self, start: float, deadline: float, end: float) -> None:
        i = self.n % self.size
        if self.last_start is not None:
            actual = start - self.last_start
            err = actual - self.period
            self.period_err[i] = err
            if err < 0:
                err = -err
            self.max_abs_err = max(self.max_abs_err, err)
            if actual > 2.0 * self.period:
                self.over_2x += 1
        else:
            self.period_err[i] = 0.0
        self.late[i] = start - deadline
        c = end - start
        self.compute[i] = c
        self.max_compute = max(self.max_compute, c)
        self.last_start = start
        self.last_end = end
        self.n += 1

    def window(self, ring: np.ndarray) -> np.ndarray:
        k = min(self.n, self.size)
        if self.n <= self.size:
            return ring[:k].copy()
        i = self.n % self.size
        return np.concatenate([ring[i:], ring[:i]])

    def summary(self) -> LoopSummary:
        err = np.abs(self.window(self.period_err)[1:]) if self.n > 1 else np.zeros(1)
        comp = self.window(self.compute) if self.n else np.zeros(1)
        p50, p99, p999 = np.percentile(err, [50, 99, 99.9])
        return LoopSummary(self.n, float(p50), float(p99), float(p999), float(self.max_abs_err),
                           self.over_2x, self.missed, float(np.percentile(comp, 99)), float(self.max_compute))


class ControlLoop:
    def __init__(self, robot, streamer, clock, period: float = 0.002, lookahead: float = 0.1,
                 gain: float = 300.0, stop_decel: float = 10.0, kick_watchdog: bool = False,
                 stale_limit: int = 25, stats_size: int = 1 << 16, refusal_grace: float = 0.01,
                 stats_arrays=None, force_monitor=None, force_stop_decel: float = 20.0):
        if not period > 0:
            raise ValueError(f"ControlLoop: period must be > 0, got {period}")
        self.robot = robot
        self.streamer = streamer
        self.clock = clock
        self.period = float(period)
        self.lookahead = float(lookahead)
        self.gain = float(gain)
        self.stop_decel = float(stop_decel)
        # Kick the controller's watchdog every cycle the state read works, faulted or not: the
        # watchdog says "the loop is alive", so only a dead or hung loop (or link) lets it expire.
        self.kick = bool(kick_watchdog)
        # The measured TCP wrench checked every cycle (safety.monitors.ForceMonitor or None): a trip
        # latches the gate and stops the arm with ``force_stop_decel`` in the same cycle.
        self.force_monitor = force_monitor
        self.force_stop_decel = float(force_stop_decel)
        self.force_trip_at: float | None = None     # loop-clock time of the force trip (bench, tests)
        # Periods without a new state timestamp before the loop stops the arm (25 = 50 ms; 0 = never).
        # Counted on the loop's clock, not in ticks: a loop that overruns and skips cycles still
        # stops after stale_limit periods of a frozen stream.
        self.stale_limit = int(stale_limit)
        # After a refused command: how long to wait for the state to show why (s, loop clock).
        self.refusal_grace = float(refusal_grace)
        self.stats = LoopStats(period, stats_size, stats_arrays)
        self.fault = ""                 # why streaming stopped ("" while it runs)
        self.last_state = None
        self.last_command = None        # (q, dq, ddq, done) of the last cycle
        self.done = False
        self.stale_cycles = 0           # periods since the state timestamp last advanced (loop clock)
        self._fresh_at = None           # loop-clock time the state timestamp last advanced
        self._last_tick = None          # loop-clock time of the last state read
        self._deferred = False          # the last cycle put off the stale decision (its own stall)
        self.rt_status: rt.RtStatus | None = None
        self._mailbox: collections.deque = collections.deque()
        self._next_deadline = None

    # -- commands from other threads -------------------------------------------
    def set_target(self, q, dq=None) -> None:
        self._mailbox.append(("target", np.array(q, dtype=float), None if dq is None else np.array(dq, float)))

    def request_stop(self) -> None:
        self._mailbox.append(("stop", None, None))

    def sync_from_robot(self) -> None:
        """Start the streamer at the arm's measured state (call once before the first tick)."""
        st = self.robot.state()
        self.streamer.reset(np.asarray(st.q, dtype=float), np.asarray(st.dq, dtype=float))
        self.last_state = st
        self._fresh_at = self.clock.now()

    def clear_fault(self) -> None:
        """After the operator's reset: resume from the arm's state."""
        self.fault = ""
        self._mailbox.clear()
        self.sync_from_robot()

    # -- one cycle -----------------------------------------------------------------
    def _halt(self, reason: str) -> None:
        if not self.fault:
            self.fault = reason

    def tick(self) -> bool:
        """One cycle; True while commands are being streamed."""
        start = self.clock.now()
        deadline = start if self._next_deadline is None else self._next_deadline
        ok = self._cycle()
        self.stats.record(start, deadline, self.clock.now())
        return ok

    def _cycle(self) -> bool:
        robot = self.robot
        try:
            st = robot.state()
        except ConnectionError as e:
            self._halt(f"link lost: {e}")
            return False
        prev = self.last_state
        self.last_state = st
        if self.kick:
            self._kick()
        now = self.clock.now()
        if prev is None or st.t > prev.t or self._fresh_at is None:
            self._fresh_at = now
        # rounded: on the lock-step clock k periods of float steps must read as k
        self.stale_cycles = round(max(0.0, now - self._fresh_at) / self.period)
        # The loop's own stall is not the stream's: when this process was descheduled for half the
        # limit or more, the state just read may predate the driver's receive thread catching up
        # (it was descheduled too); a loaded host tripped "frozen" on streams that were not. One
        # more cycle decides (a frozen stream stops one cycle later; never more than one is deferred,
        # so a loop that stalls every cycle still stops a frozen stream).
        own_stall = self._last_tick is not None and now - self._last_tick >= 0.5 * self.stale_limit * self.period
        self._last_tick = now
        defer = own_stall and not self._deferred
        self._deferred = defer
        if self.stale_cycles >= self.stale_limit > 0 and not self.fault and not defer:
            # Streaming blind is unsafe: stop the arm (commands still reach the controller).
            self._halt(f"state stream frozen: timestamp unchanged for {self.stale_cycles} cycles")
            self._stop_arm()
            return False
        if not st.can_move:
            self._halt(st.reason or describe_stop(st.safety_mode, st.safety_status_bits, st.runtime_state,
                                                  st.connected))
            return False
        if self.fault:
            return False
        if self.force_monitor is not None and self._force_tripped(st, now):
            return False
        box = self._mailbox
        while box:
            kind, q, dq = box.popleft()
            if kind == "target":
                self.streamer.set_target(q, dq)
                self.done = False
            else:
                self.streamer.request_stop()
        cmd = self.streamer.step()
        self.last_command = cmd
        self.done = bool(cmd[3])
        try:
            robot.servo_j(cmd[0], self.period, self.lookahead, self.gain)
        except Exception as e:  # noqa: BLE001 -- a gate trip, a lost link, a refused command: stop streaming
            reason = self._stop_reason_after_refusal() if isinstance(e, RobotError) else ""
            self._halt(reason or f"{type(e).__name__}: {e}")
            self._stop_arm()
            return False
        return True

    def _kick(self) -> None:
        if self._stop_in_flight():
            return      # one call on the control interface at a time (the stop holds it)
        try:
            self.robot.kick_watchdog()
        except Exception:  # noqa: BLE001, S110 -- a refused kick (program stopped) shows in the state read
            pass

    def _force_tripped(self, st, now: float) -> bool:
        """The collision check on the measured wrench; on a trip: latch, fast stop, fault (this cycle)."""
        trip = self.force_monitor.check(now, st)
        if trip is None:
            return False
        self.force_trip_at = now
        self._halt(f"collision: {trip.reason}")
        halt = getattr(self.robot, "halt", None)           # GatedRobot: latch, then stop
        try:
            if halt is not None:
                halt(trip, decel=self.force_stop_decel)
            else:
                self.robot.servo_stop(self.force_stop_decel)
        except Exception:  # noqa: BLE001, S110 -- best effort: the fault is already set
            pass
        return True

    def _stop_reason_after_refusal(self) -> str:
        """The robot's own stop reason once a command was refused ("" if it does not show one).

        The controller halts the script (so servoJ is refused) up to a cycle before the
        state stream shows the safety mode: wait for ``refusal_grace`` of the stream's own
        time (controller timestamps) past the state current at the refusal, at most
        ``stale_limit`` periods on the loop's clock. Counted on the loop's clock alone, a
        loaded host's receive side lagged past it and a protective stop was reported as
        "servo_j: refused by the controller". Off the hot path: this runs only after a
        refusal. A simulated clock does not move while we wait, so it gets one re-read."""
        now = self.clock.now()
        t_ref = self.last_state.t if self.last_state is not None else -float("inf")
        deadline = now + max(self.refusal_grace, self.stale_limit * self.period)
        simulated = getattr(self.clock, "is_simulated", False)
        while True:
            try:
                st = self.robot.state()
            except ConnectionError as e:
                return f"link lost: {e}"
            if not st.can_move:
                self.last_state = st
                return st.reason or describe_stop(st.safety_mode, st.safety_status_bits, st.runtime_state,
                                                  st.connected)
            if simulated or st.t >= t_ref + self.refusal_grace or self.clock.now() >= deadline:
                return ""
            time.sleep(0.0005)

    def _stop_arm(self) -> None:
        try:
            self.robot.servo_stop(self.stop_decel)
        except Exception:  # noqa: BLE001, S110 -- best effort: the link may be what failed
            pass

    def _stop_in_flight(self) -> bool:
        """True while a stop sent from another thread waits for the controller (see control_process)."""
        return False

    def _finish_stop(self) -> None:
        """Before the loop's last stop: let one still in flight end (the base loop sends none)."""

    # -- lock-step -----------------------------------------------------------------
    def run_for(self, seconds: float, until_done: bool = False) -> int:
        """Tick and advance the clock one period at a time (a SimClock advances; a WallClock waits)."""
        n = round(seconds / self.period)
        t = self.clock.now()
        for i in range(n):
            self._next_deadline = t + i * self.period
            self.clock.sleep_until(self._next_deadline)
            self.tick()
            if self.fault or (until_done and self.done):
                self.clock.sleep_until(t + (i + 1) * self.period)
                return i + 1
        self.clock.sleep_until(t + n * self.period)
        return n

    # -- real time -------------------------------------------------------------------
    def run_realtime(self, stop_event: threading.Event, priority: int | None = 80, spin: float = 0.001,
                     cpu: int | None = None, lock_memory: bool = False, on_start=None) -> LoopSummary:
        """Run on the wall clock until ``stop_event`` is set; call from the loop's own thread/process.
        ``on_start()`` runs once the loop is set up for real time (after the collector's full pass),
        right before the first cycle: what must be followed by a cycle at once (arming a watchdog)."""
        if getattr(self.clock, "is_simulated", False):
            raise ValueError("run_realtime needs the wall clock (a SimClock only moves in lock-step)")
        now = time.monotonic
        period = self.period
        st = rt.enter_realtime(priority, lock_memory=lock_memory, cpu=cpu)
        self.rt_status = st
        try:
            if on_start is not None:
                on_start()
            deadline = now() + period
            while not stop_event.is_set():
                self._next_deadline = deadline
                rt.sleep_until(deadline, spin, now)
                self.tick()
                deadline += period
                t = now()
                if t > deadline:          # overran into the next cycle(s): skip them, do not burst
                    skipped = int((t - deadline) / period) + 1
                    self.stats.missed += skipped
                    deadline += skipped * period
        finally:
            rt.exit_realtime(st)
            self._finish_stop()
            try:
                self.robot.servo_stop(self.stop_decel)
            except Exception:  # noqa: BLE001, S110 -- best effort on the way out
                pass
        return self.stats.summary()

    def start_thread(self, stop_event: threading.Event, **kw) -> threading.Thread:
        th = threading.Thread(target=self.run_realtime, args=(stop_event,), kwargs=kw,
                              name="control-loop", daemon=True)
        th.start()
        return th
