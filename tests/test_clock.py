"""Clocks: the lock-step SimClock (single-threaded and threaded) and the wall clock."""
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.clock import Clock, SimClock, WallClock


def test_both_clocks_satisfy_the_protocol():
    assert isinstance(SimClock(), Clock)
    assert isinstance(WallClock(), Clock)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 1.0, allow_nan=False), min_size=1, max_size=30))
def test_sim_clock_is_monotonic_and_sums_its_steps(steps):
    c = SimClock(t0=5.0)
    last = c.now()
    for dt in steps:
        c.advance(dt)
        assert c.now() >= last
        last = c.now()
    assert c.now() == pytest.approx(5.0 + sum(steps))


def test_sim_clock_sleep_until_advances_and_never_goes_back():
    c = SimClock()
    c.sleep_until(0.5)
    assert c.now() == 0.5
    c.sleep_until(0.2)             # in the past: no-op
    assert c.now() == 0.5
    c.sleep(0.25)
    assert c.now() == 0.75
    with pytest.raises(ValueError):
        c.advance(-1.0)


def test_threaded_lock_step_waits_for_the_owner():
    c = SimClock(auto_advance=False)
    woke = []

    def sleeper():
        c.sleep_until(0.010, timeout=5.0)
        woke.append(c.now())

    th = threading.Thread(target=sleeper)
    th.start()
    time.sleep(0.05)
    assert not woke                # nobody advanced time yet
    for _ in range(4):
        c.advance(0.002)
    time.sleep(0.02)
    assert not woke                # 8 ms < 10 ms
    c.advance(0.002)
    th.join(timeout=5.0)
    assert woke and woke[0] >= 0.010


def test_threaded_lock_step_times_out_instead_of_hanging():
    c = SimClock(auto_advance=False)
    with pytest.raises(TimeoutError, match="nobody advanced"):
        c.sleep_until(1.0, timeout=0.05)


def test_wall_clock_sleeps_until_the_deadline():
    c = WallClock()
    t0 = c.now()
    c.sleep_until(t0 + 0.02)
    assert c.now() >= t0 + 0.02
    assert abs(time.monotonic() - c.now()) < 0.01
