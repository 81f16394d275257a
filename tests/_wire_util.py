"""Shared pieces of the tests that drive the loopback UR controller simulator over the wire."""
from __future__ import annotations

import time

# a short unlock delay keeps protective-stop tests quick; the child stops itself if a test dies
SIM_KW = {"unlock_delay_s": 0.2, "max_lifetime_s": 120.0}


def wait_until(pred, timeout=3.0, period=0.005):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(period)
    return bool(pred())

