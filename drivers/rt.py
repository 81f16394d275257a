"""Real-time setup for the 500 Hz loop: gc off, SCHED_FIFO when permitted, memory locked, sleep-then-spin.

DESIGN §7: without real-time priority cycles are lost in 4 ms scheduler ticks and
a full garbage collection once paused 194 ms. So the loop thread freezes the
objects built during setup out of the collector (``gc.freeze``), turns the
collector off, asks for SCHED_FIFO (Linux applies it to the calling thread only)
and sleeps until ``spin`` before each deadline, then spins on the monotonic
clock: never a 100 % spin under FIFO, which would starve the machine.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import time
from dataclasses import dataclass

MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass
class RtStatus:
    gc_was_enabled: bool = True
    gc_frozen: bool = False
    fifo: bool = False
    fifo_priority: int = 0
    fifo_reason: str = "not requested"
    memory_locked: bool = False
    old_policy: int | None = None
    old_priority: int = 0
    affinity: tuple[int, ...] | None = None
    old_switch_interval: float | None = None

    def describe(self) -> str:
        fifo = f"SCHED_FIFO {self.fifo_priority}" if self.fifo else f"no SCHED_FIFO ({self.fifo_reason})"
        return f"{fifo}, gc {'frozen+disabled' if self.gc_frozen else 'enabled'}, " \
               f"mlockall {'yes' if self.memory_locked else 'no'}"


def _mlockall() -> bool:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0
    except (OSError, AttributeError):
        return False


def enter_realtime(priority: int | None = 80, lock_memory: bool = False, cpu: int | None = None,
                   switch_interval: float | None = 0.0005) -> RtStatus:
    """Call at the start of the loop thread, after setup. ``priority=None`` skips SCHED_FIFO.

    ``lock_memory`` (mlockall current+future) suits a dedicated control process only: in a
    process that also runs torch it would pin every later allocation. ``switch_interval``
    shortens how long another Python thread may keep the GIL once the loop thread wants it
    (CPython's default is 5 ms, longer than the period); restored on exit.
    """
    st = RtStatus(gc_was_enabled=gc.isenabled())
    if switch_interval is not None:
        st.old_switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(float(switch_interval))
    gc.collect()
    gc.freeze()           # everything allocated so far is never scanned again
    gc.disable()
    st.gc_frozen = True
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
            st.affinity = (cpu,)
        except OSError:
            pass
    if priority is not None:
        if not hasattr(os, "sched_setscheduler"):
            st.fifo_reason = "os.sched_setscheduler not available on this platform"
        else:
            try:
                st.old_policy = os.sched_getscheduler(0)
                st.old_priority = os.sched_getparam(0).sched_priority
                prio = max(os.sched_get_priority_min(os.SCHED_FIFO),
                           min(int(priority), os.sched_get_priority_max(os.SCHED_FIFO)))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
                st.fifo, st.fifo_priority, st.fifo_reason = True, prio, ""
            except PermissionError:
                st.fifo_reason = "not permitted (needs CAP_SYS_NICE or an rtprio limit)"
            except OSError as e:
                st.fifo_reason = f"refused: {e}"
    if lock_memory:
        st.memory_locked = _mlockall()
    return st


def _munlockall() -> None:
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or None).munlockall()
    except (OSError, AttributeError):
        pass


def exit_realtime(st: RtStatus) -> None:
    """Undo ``enter_realtime`` (the thread's scheduler policy, the collector, the memory lock)."""
    if st.memory_locked:
        _munlockall()
    if st.fifo and st.old_policy is not None:
        try:
            os.sched_setscheduler(0, st.old_policy, os.sched_param(st.old_priority))
        except OSError:
            pass
    if st.old_switch_interval is not None:
        sys.setswitchinterval(st.old_switch_interval)
    if st.gc_frozen:
        gc.unfreeze()
    if st.gc_was_enabled:
        gc.enable()


def sleep_until(deadline: float, spin: float = 0.001, now=time.monotonic, sleep=time.sleep) -> float:
    """Sleep until ``spin`` s before ``deadline`` (monotonic seconds), then spin; returns the wake time."""
    dt = deadline - now() - spin
    if dt > 0:
        sleep(dt)
    t = now()
    while t < deadline:
        t = now()
    return t
