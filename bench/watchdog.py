"""The controller's watchdog and the child's force check, measured on the loopback UR controller.

1. Watchdog stop time: a ControlProcess (the real ur_rtde driver in its child, the
   controller's watchdog armed at ``--hz``) streams a joint move; mid-motion the child is
   killed (``--signal KILL``, or hung with ``STOP``). Measured from the signal to (a) the
   controller's program stopped and (b) the simulated arm at rest (every joint under
   1e-3 rad/s), read from the simulator's own status (its process, its clock).
2. Force trip: mid-motion an external force (``--newtons``, over limits.tcp_force) is put on
   the simulated TCP; measured from the injection to the child's trip (its loop's clock)
   and to the simulated arm at rest.

    .venv/bin/python bench/watchdog.py [--trials 10] [--hz 10] [--signal KILL] [--force-trials 5]

Prints the figures; asserts nothing. The judge is the loopback simulator (drivers/ursim), which
runs ur_rtde 1.6.5's control script protocol: the watchdog stops the program when
``input_int_register_0`` is not updated within 1/hz s (rtde_set_watchdog, action "stop").
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.control_process import ControlProcess
from drivers.ursim.process import start_simulator
from planning.ur5e import UR5e

REST = 1e-3          # rad/s
MOVING = 0.2         # rad/s on joint 0: mid-motion
# stale_limit: as cell/build.py's for the loopback simulator (Python on this host, its stream stalls)
OPTS = {"priority": None, "lock_memory": False, "start_timeout": 45.0, "v_max": np.full(6, 0.5),
        "a_max": np.full(6, 2.0), "stale_limit": 150}


def start_moving(sim, hz: float, limits: dict | None = None, timeout: float = 10.0) -> ControlProcess:
    """A control process on the simulator, mid-way through a 0.8 rad move of joint 0."""
    sim.inject("reset", q=UR5e.HOME_Q.tolist())
    cp = ControlProcess({"type": "ur_rtde", "host": sim.host}, {"tcp_speed": 1.0, **(limits or {})},
                        watchdog_hz=hz, **OPTS).start()
    q0 = cp.state().q
    cp.set_targets(q0 + np.r_[0.8, 0, 0, 0, 0, 0])
    t_end = time.monotonic() + timeout
    while abs(cp.state().dq[0]) < MOVING:
        if time.monotonic() > t_end or cp.fault():
            cp.close()
            raise RuntimeError(f"the arm did not start moving ({cp.fault() or 'no fault'})")
        time.sleep(0.002)
    return cp


def watch_stop(sim, t0: float, timeout: float = 3.0) -> tuple[float | None, float | None, dict]:
    """Seconds from t0 (monotonic) to the program stopped and to the simulated arm at rest."""
    stopped = rest = None
    st = {}
    while time.monotonic() - t0 < timeout:
        st = sim.status()
        now = time.monotonic()
        if stopped is None and st["runtime_state"] != "PLAYING":
            stopped = now - t0
        if rest is None and np.abs(st["dq"]).max() < REST:
            rest = now - t0
        if stopped is not None and rest is not None:
            break
    return stopped, rest, st


def watchdog_trial(sim, hz: float, sig: int) -> dict:
    cp = start_moving(sim, hz)
    try:
        t_kill = time.monotonic()
        os.kill(cp.pid, sig)
        stopped, rest, st = watch_stop(sim, t_kill)
        if sig == signal.SIGSTOP:
            time.sleep(max(0.0, cp.hang_limit + 0.1 - (time.monotonic() - t_kill)))
        fault = cp.fault()
        if sig == signal.SIGSTOP:
            os.kill(cp.pid, signal.SIGCONT)
        return {"stopped": stopped, "rest": rest, "reason": st.get("reason", ""), "fault": fault}
    finally:
        cp.close()


def force_trial(sim, hz: float, newtons: float, limits: dict) -> dict:
    cp = start_moving(sim, hz, limits)
    try:
        rep = sim.inject("force", newtons=newtons, duration=1.0)
        t_inj = float(rep["at"])                    # the simulator's monotonic clock: the same source
        _, rest, _ = watch_stop(sim, t_inj)
        t_trip = cp.force_trip_t()
        return {"trip": None if t_trip is None else t_trip - t_inj, "rest": rest, "fault": cp.fault()}
    finally:
        cp.close()


def repeat(trial, n: int, max_tries: int | None = None) -> tuple[list, list]:
    """n trials of ``trial()``; a trial whose arm never got moving (on a loaded host: a starved loop
    too slow to reach the speed in time, or a watchdog stop of a program it kicked too late) is
    retried and its reason kept. Returns (results, lost reasons)."""
    runs, spurious = [], []
    for _ in range(max_tries or 3 * n):
        if len(runs) == n:
            break
        try:
            runs.append(trial())
        except RuntimeError as e:
            spurious.append(str(e))
    return runs, spurious


def _ms(x) -> str:
    x = [v for v in x if v is not None]
    if not x:
        return "n/a"
    return f"p50 {np.percentile(x, 50) * 1e3:6.1f} ms  max {max(x) * 1e3:6.1f} ms  (n={len(x)})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--hz", type=float, default=10.0, help="the watchdog's minimum frequency (control.watchdog_hz)")
    ap.add_argument("--signal", default="KILL", choices=("KILL", "STOP"))
    ap.add_argument("--force-trials", type=int, default=5)
    ap.add_argument("--newtons", type=float, default=60.0, help="injected force (limits.tcp_force is 40 N)")
    a = ap.parse_args(argv)
    sig = getattr(signal, f"SIG{a.signal}")
    sim = start_simulator(None, noisy=False, unlock_delay_s=0.2, max_lifetime_s=600.0)
    try:
        runs, spurious = repeat(lambda: watchdog_trial(sim, a.hz, sig), a.trials)
        print(f"watchdog {a.hz:g} Hz (period {1e3 / a.hz:.0f} ms), SIG{a.signal} of the control process mid-motion "
              f"(joint 0 at >= {MOVING} rad/s), {len(runs)} trials, loopback UR controller:")
        print(f"  trials lost before the signal (the arm never got moving; retried): "
              f"{len(spurious)}" + (f" ({'; '.join(sorted(set(spurious)))})" if spurious else ""))
        print(f"  signal -> program stopped on the controller: {_ms([r['stopped'] for r in runs])}")
        print(f"  signal -> simulated arm at rest:            {_ms([r['rest'] for r in runs])}")
        print(f"  controller's reason: {sorted({r['reason'] for r in runs})}")
        print(f"  owner's fault: {runs[-1]['fault']!r}")
        if a.force_trials:
            lim = {"tcp_force": 40.0, "force_samples": 3}
            fr, lost = repeat(lambda: force_trial(sim, a.hz, a.newtons, lim), a.force_trials)
            print(f"force trip: {a.newtons:g} N injected mid-motion (limits.tcp_force {lim['tcp_force']:g} N, "
                  f"force_samples {lim['force_samples']}), {len(fr)} trials ({len(lost)} lost before the injection):")
            print(f"  injection -> child's trip (its 500 Hz loop): {_ms([r['trip'] for r in fr])}")
            print(f"  injection -> simulated arm at rest (zero joint speed): {_ms([r['rest'] for r in fr])}")
            print(f"  owner's fault: {fr[-1]['fault']!r}")
    finally:
        sim.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
