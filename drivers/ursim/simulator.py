"""One simulated controller: the 500 Hz controller plus its three servers on one loopback address,
and the faults that can be injected into it.

Faults (``inject(name, **kw)``; the drivers' ``Fault`` names are accepted too):

- ``drop_connection`` / ``link_loss``: every client socket is closed and new connects are
  refused for ``refuse_s`` (default 1 s), like a pulled cable; ur_rtde's own reconnect
  attempt fails meanwhile.
- ``delay`` / ``latency_spike``: packages both ways are held ``seconds`` (default 0.05) for
  ``duration`` (default 1 s).
- ``freeze`` / ``frozen_state``: no state packages for ``seconds`` (default 3 s, beyond
  ur_rtde's 2.5 s receive timeout).
- ``protective_stop``, ``emergency_stop`` (``estop``), ``estop_release``, ``safeguard_stop``,
  ``safeguard_release``,
  ``program_stop`` (the operator presses stop on the pendant), ``watchdog`` / ``ik_failure``
  (a runtime error halts the control script), ``clear`` (ends link faults).
- ``force`` (``newtons`` default 60, ``direction`` default [0, 0, 1] (base), ``duration`` default 1 s):
  an external force on the TCP (a collision): the F/T reading shows it; over the controller's own
  force limit (``SimConfig.force_limit``, 150 N) the controller protective-stops.
- ``reset`` (``q`` optional): not a fault but the test hook of tests that share one simulator:
  every client dropped, every stop and link fault cleared, the arm powered and at rest (at ``q``).
"""
from __future__ import annotations

import logging
import time

import numpy as np

from drivers.ursim.controller import Controller, SimConfig
from drivers.ursim.dashboard import DashboardServer
from drivers.ursim.net import Listener
from drivers.ursim.rtde_server import RTDEServer
from drivers.ursim.script_port import ScriptServer

log = logging.getLogger("ursim")

FAULT_ALIASES = {
    "link_loss": "drop_connection", "drop": "drop_connection", "latency_spike": "delay",
    "frozen_state": "freeze", "estop": "emergency_stop", "e_stop": "emergency_stop",
    "operator_stop": "program_stop", "stop_program": "program_stop",
}
FAULTS = ("drop_connection", "delay", "freeze", "protective_stop", "emergency_stop", "estop_release",
          "safeguard_stop", "safeguard_release", "program_stop", "watchdog", "ik_failure", "force", "clear", "reset")


def is_loopback(host: str) -> bool:
    parts = host.split(".")
    return (len(parts) == 4 and parts[0] == "127" and all(p.isdigit() and 0 <= int(p) <= 255 for p in parts))


class Simulator:
    def __init__(self, cfg: SimConfig | None = None):
        self.cfg = cfg or SimConfig()
        if not is_loopback(self.cfg.host):
            raise ValueError(f"host {self.cfg.host!r}: the simulator binds loopback only (127.0.0.0/8)")
        self.ctl = Controller(self.cfg)
        h = self.cfg.host
        self.listeners = [Listener(h, self.cfg.rtde_port, "rtde"), Listener(h, self.cfg.dashboard_port, "dashboard"),
                          Listener(h, self.cfg.script_port, "script")]
        self.rtde = RTDEServer(self.ctl, self.listeners[0])
        self.dashboard = DashboardServer(self.ctl, self.listeners[1])
        self.script = ScriptServer(self.ctl, self.listeners[2])
        self.started_at = None

    def start(self) -> Simulator:
        """Bind all three ports (OSError if any is taken), then start the clock and the servers."""
        try:
            for lst in self.listeners:
                lst.bind()
        except OSError:
            for lst in self.listeners:
                lst.close()
            raise
        self.ctl.start()
        for lst in self.listeners:
            lst.start()
        self.started_at = time.monotonic()
        log.info("ursim on %s: RTDE %d, dashboard %d, script %d", self.cfg.host, self.cfg.rtde_port,
                 self.cfg.dashboard_port, self.cfg.script_port)
        return self

    def stop(self) -> None:
        for lst in self.listeners:
            lst.close()
        self.rtde.drop_all()
        self.dashboard.drop_all()
        self.script.drop_all()
        self.ctl.stop()

    def expired(self) -> bool:
        lim = self.cfg.max_lifetime_s
        return lim is not None and self.started_at is not None and time.monotonic() - self.started_at > lim

    def inject(self, fault: str, **kw) -> dict:
        name = FAULT_ALIASES.get(str(fault), str(fault))
        ctl = self.ctl
        if name == "drop_connection":
            refuse = float(kw.get("refuse_s", 1.0))
            for lst in self.listeners:
                lst.refuse(refuse)
            n = self.rtde.drop_all() + self.dashboard.drop_all() + self.script.drop_all()
            ctl.log_event(f"connections dropped ({n}), refusing new ones for {refuse:.2f} s")
            return {"dropped": n}
        if name == "delay":
            ctl.set_delay(float(kw.get("seconds", kw.get("delay", 0.05))), float(kw.get("duration", 1.0)))
        elif name == "freeze":
            ctl.set_freeze(float(kw.get("seconds", kw.get("duration", 3.0))))
        elif name == "protective_stop":
            ctl.protective_stop(kw.get("reason", "protective stop (injected)"))
        elif name == "emergency_stop":
            ctl.emergency_stop(kw.get("reason", "emergency stop pressed (injected)"))
        elif name == "estop_release":
            ctl.release_emergency_stop()
        elif name == "safeguard_stop":
            ctl.safeguard_stop(kw.get("reason", "safeguard stop (injected)"))
        elif name == "safeguard_release":
            ctl.release_safeguard_stop()
        elif name in ("watchdog", "ik_failure"):
            # The drivers' Fault names for a control-script runtime error: the program halts.
            ctl.runtime_error(kw.get("reason", "watchdog timeout" if name == "watchdog"
                                     else "inverse kinematics failed"))
        elif name == "program_stop":
            ctl.stop_program(kw.get("reason", "program stopped by the operator"))
        elif name == "force":
            d = np.asarray(kw.get("direction", [0.0, 0.0, 1.0]), dtype=float).reshape(3)
            n = float(np.linalg.norm(d))
            if not n > 0:
                raise ValueError("force: direction must be a non-zero 3-vector")
            ctl.set_contact(np.r_[d / n * float(kw.get("newtons", 60.0)), 0.0, 0.0, 0.0],
                            float(kw.get("duration", 1.0)))
            return {"fault": name, "at": time.monotonic()}
        elif name == "clear":
            ctl.clear_link_faults()
        elif name == "reset":
            n = self.rtde.drop_all() + self.dashboard.drop_all() + self.script.drop_all()
            for lst in self.listeners:
                lst.accept_again()
            ctl.reset(kw.get("q"))
            return {"fault": name, "dropped": n}
        else:
            raise ValueError(f"unknown fault {fault!r} (fix: one of {', '.join(FAULTS)})")
        return {"fault": name}

    def status(self) -> dict:
        st = self.ctl.status()
        st["host"] = self.cfg.host
        st["rtde_clients"] = self.rtde.count()
        return st
