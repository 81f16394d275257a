"""Clocks every part of the cell reads: the wall clock, or a lock-step simulated clock.

Dry runs use ``SimClock`` so the mock robot, the simulated strip, the mock camera
and the monitors all see the same time, and a loaded machine cannot make a dry
run miss a deadline.

How a dry run steps (single-threaded, the default ``auto_advance=True``): the
owner of the run calls ``clock.advance(dt)`` (or ``sleep_until(t)``) and then
lets each part catch up lazily: the mock robot integrates its arm model in 2 ms
steps up to ``clock.now()`` when it is read or commanded, the mock camera renders
the frame due at ``now()``, the mock gripper moves its fingers. Whoever sleeps on
a SimClock *is* the time keeper: ``sleep_until(t)`` advances time to ``t``. So a
blocking ``move_j`` or ``gripper.wait()`` in a single-threaded dry run simply
moves simulated time forward.

Threaded lock-step (``auto_advance=False``): ``sleep_until`` blocks until some
other thread (the owner) ``advance``s time past ``t``. Use it when the parts run
in their own threads but must still be deterministic per step.
"""
from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Seconds on a monotonic time line (not the epoch)."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return once ``now() >= t`` (immediately when it already is)."""
        ...


class WallClock:
    """Monotonic wall time (``time.monotonic``; CLOCK_MONOTONIC, same source as perf_counter on Linux)."""

    is_simulated = False

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        dt = t - time.monotonic()
        if dt > 0:
            time.sleep(dt)

    def sleep(self, dt: float) -> None:
        self.sleep_until(self.now() + dt)


class SimClock:
    """Lock-step simulated time: it advances only when its owner steps it (deterministic)."""

    is_simulated = True

    def __init__(self, t0: float = 0.0, auto_advance: bool = True):
        self._t = float(t0)
        self.auto_advance = auto_advance
        self._cond = threading.Condition()

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> float:
        """Move time forward by ``dt`` >= 0 and wake threads sleeping until then; returns the new time."""
        if not dt >= 0:
            raise ValueError(f"SimClock.advance: dt must be >= 0, got {dt}")
        with self._cond:
            self._t += dt
            self._cond.notify_all()
            return self._t

    def advance_to(self, t: float) -> float:
        """Move time forward to ``t`` (no-op when already past it)."""
        with self._cond:
            if t > self._t:
                self._t = float(t)
                self._cond.notify_all()
            return self._t

    def sleep_until(self, t: float, timeout: float | None = None) -> None:
        if self.auto_advance:
            self.advance_to(t)
            return
        # Threaded lock-step: wait for the owner; ``timeout`` (wall seconds) guards tests against a hang.
        with self._cond:
            if not self._cond.wait_for(lambda: self._t >= t, timeout=timeout):
                raise TimeoutError(f"SimClock: nobody advanced time to {t:.6f} s (now {self._t:.6f} s)")

    def sleep(self, dt: float) -> None:
        self.sleep_until(self._t + dt)
