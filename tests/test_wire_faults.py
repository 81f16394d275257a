"""Faults on the wire, cell level: ``dlo-cell run JOB --dry-run --wire`` (the CLI's own ``main``, in
this process) against the loopback controller simulator, each fault injected into the simulator
while the arm moves (HOME). The real ur_rtde driver in the control process must detect it, and
the cell must end in FAULT with a reason that names it, the arm at rest and the session valid.
A package delay under the control process's stale-state limit is tolerated; one over it faults.

One simulator serves the whole file (``start_simulator`` is swapped for a function that hands
out the shared one and resets it between runs): each run still starts its own control process,
vision process and ur_rtde connection, as the CLI does.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")
pytest.importorskip("rtde_receive")

from _wire_util import wait_until

import drivers.ursim.process as ursim_process
from cell.build import WIRE_STALE_CYCLES
from cell.cli import main as cli_main
from cell.session import has_footer, read_session
from planning.ur5e import UR5e

JOB = "config/jobs/default.yaml"
MOVING = 0.1           # rad/s: the arm is mid-motion above this joint speed (HOME cruises at 0.12+)
REST = 1e-3            # rad/s: at rest below


class _Shared:
    """The shared simulator, handed out by the fake ``start_simulator``; ``stop`` is the file's."""

    def __init__(self):
        self.handle = None
        self.kw = None

    def start(self, host=None, config=None, **kw):
        if self.handle is None:
            self.kw = dict(kw)
            # the lifetime is a backstop only (the simulator also exits when this process does): the
            # whole file took over 5 min on a loaded host and the simulator must outlive it
            self.handle = _real_start(host, config, max_lifetime_s=3600.0, **kw)
        assert kw == self.kw, "run.py started its simulator with other settings than the shared one"
        return _Proxy(self.handle)


class _Proxy:
    """What run.py gets: the shared handle, except that its ``stop`` leaves the simulator running."""

    def __init__(self, handle):
        self._h = handle

    def __getattr__(self, name):
        return getattr(self._h, name)

    def stop(self, *a, **k):
        pass


_real_start = ursim_process.start_simulator


@pytest.fixture(scope="module")
def shared():
    s = _Shared()
    ursim_process.start_simulator = s.start
    try:
        yield s
    finally:
        ursim_process.start_simulator = _real_start
        if s.handle is not None:
            s.handle.stop()


class Injector(threading.Thread):
    """Watches the simulator; once the arm moves, injects ``fault`` (then ``then(self)``, if given),
    then watches for the simulated arm at rest.

    Two windows, each its own: ``move_timeout`` for the arm to start moving (the CLI's start-up --
    imports, the control process and above all the vision process loading its models -- took
    70 s at load 11 on this 2-core host; a 30 s window shared with the rest watch left an
    injection at 29 s one second to see the arm at rest), and ``rest_timeout`` after the injection.
    An arm that never moves ends the run (SIGINT: run.py's stop) so that the test says so instead
    of timing out."""

    def __init__(self, sim, fault, kw=None, then=None, move_timeout=200.0, rest_timeout=10.0):
        super().__init__(name="injector", daemon=True)
        self.sim, self.fault, self.kw, self.then = sim, fault, kw or {}, then
        self.move_timeout, self.rest_timeout = move_timeout, rest_timeout
        self.at = None               # monotonic time of the injection
        self.rest_at = None          # ... and of the simulated arm at rest after it
        self.dq_at = 0.0
        self.error = None
        self.quit = threading.Event()

    def run(self):
        try:
            t_end = time.monotonic() + self.move_timeout
            while not self.quit.is_set() and time.monotonic() < t_end:
                try:
                    dq = float(np.abs(self.sim.status()["dq"]).max())
                except ursim_process.SimulatorError as e:
                    if "did not answer" not in str(e):
                        raise
                    continue                    # a starved simulator answers late: ask again
                if self.at is None and dq > MOVING:
                    self.dq_at = dq
                    self.sim.inject(self.fault, **self.kw)
                    self.at = time.monotonic()
                    t_end = self.at + self.rest_timeout
                    if self.then is not None:
                        self.then(self)
                elif self.at is not None and dq < REST:
                    self.rest_at = time.monotonic()
                    return
                time.sleep(0.01)
            if self.at is None and not self.quit.is_set():
                self.error = f"the arm did not move within {self.move_timeout:.0f} s: nothing injected"
                os.kill(os.getpid(), signal.SIGINT)          # run.py brings the cell to ABORT
        except Exception as e:  # noqa: BLE001 -- reported by the test
            self.error = e


def _run(shared, tmp_path, fault, kw=None, then=None):
    """One CLI run with ``fault`` injected mid-motion. Returns (exit code, output, session, injector, s)."""
    if shared.handle is not None:
        shared.handle.inject("reset", q=UR5e.HOME_Q.tolist())
    log = tmp_path / f"{fault}.mcap"
    holder = {}

    def start(*a, **k):                      # the injector starts once run.py has its simulator
        p = shared.start(*a, **k)
        if shared.handle is not None and "inj" not in holder:
            holder["inj"] = Injector(shared.handle, fault, kw, then)
            holder["inj"].start()
        return p

    ursim_process.start_simulator = start
    t0 = time.monotonic()
    try:
        rc = cli_main(["run", JOB, "--dry-run", "--wire", "--yes", "--quiet", "--log", str(log)])
    finally:
        ursim_process.start_simulator = shared.start
        inj = holder.get("inj")
        if inj is not None:
            inj.quit.set()
            inj.join(5.0)
    t_end = time.monotonic()
    wall = t_end - t0
    assert inj is not None, "run.py never started its simulator: no injector"
    assert inj.error is None, f"the injector failed: {inj.error!r}"
    assert inj.at is not None, f"the arm never moved (rc {rc}): nothing was injected"
    assert has_footer(log), f"{log} has no footer (rc {rc})"
    d = read_session(log)
    assert d.complete, d.problem
    tr = _transitions(d)
    inj.wall, inj.shutdown = wall, t_end - tr[-1]["t"]      # run; end transition -> CLI returned
    return rc, d, inj, wall


def _transitions(d):
    return [m for _, m in d.topic("/cell/events") if m["kind"] == "transition"]


def _assert_at_rest(shared, d):
    st = shared.handle.status()
    assert np.abs(st["dq"]).max() < REST, f"the simulated arm is still moving: {st}"
    states = d.topic("/robot/state")
    assert states, "the session logged no robot state"
    last = max(abs(v) for v in states[-1][1]["dq"])
    assert last < 1e-2, f"the last logged state moves at {last:.4f} rad/s"


def _s(x) -> str:
    return "never" if x is None else f"{x:.2f} s"


@pytest.mark.timeout(360)      # a loaded 2-core host: start-up alone took 70 s (the vision process's models)
@pytest.mark.parametrize("fault,kw,words", [
    ("protective_stop", {}, ("protective stop",)),
    ("emergency_stop", {}, ("emergency stop",)),
    ("program_stop", {}, ("program stopped",)),
    ("drop_connection", {"refuse_s": 1.0}, ("link lost", "connection")),
    ("delay", {"seconds": 0.5, "duration": 1.0}, ("state stream", "stale")),
])
def test_a_wire_fault_mid_motion_ends_the_run_in_fault_with_its_reason_and_the_arm_at_rest(
        shared, tmp_path, capfd, fault, kw, words):
    rc, d, inj, wall = _run(shared, tmp_path, fault, kw)
    out = capfd.readouterr()                 # fd level: the child processes' output too
    text = out.out + out.err
    tr = _transitions(d)
    assert tr, "the session has no transitions"
    to_fault = tr[-1]["t"] - inj.at
    to_rest = None if inj.rest_at is None else inj.rest_at - inj.at
    print(f"{fault}: run {wall:.1f} s; injection -> simulated arm at rest {_s(to_rest)}, -> {tr[-1]['dst']} "
          f"{to_fault:.2f} s; end -> exit {inj.shutdown:.2f} s; {tr[-1]['cause']}", file=sys.__stderr__)
    assert "Traceback" not in text and "UnpicklingError" not in text, text
    assert tr[-1]["dst"] == "FAULT", f"ended in {tr[-1]['dst']} ({tr[-1]['cause']}), not FAULT"
    assert rc == 1, f"exit {rc}: {text[-2000:]}"
    assert tr[-1]["src"] == "HOME", f"the fault came in {tr[-1]['src']}, not while HOME moved: {tr[-1]}"
    assert to_rest is not None, f"the simulated arm was not seen at rest within the injector's watch: {tr[-1]}"
    assert to_fault < 4.0, f"FAULT {to_fault:.2f} s after the injection (the rest timeout is 4 s): {tr[-1]}"
    cause = tr[-1]["cause"].lower()
    assert any(w in cause for w in words), tr[-1]["cause"]
    assert "at rest" in cause and "not confirmed" not in cause, tr[-1]["cause"]
    assert "FAILED (FAULT:" in text
    _assert_at_rest(shared, d)


@pytest.mark.timeout(360)
def test_a_package_delay_under_the_stale_limit_is_tolerated(shared, tmp_path, capfd):
    """50 ms both ways for 1 s (the control process stops the arm after 0.3 s without a new state):
    the run goes on; once the delay is over an operator stop ends it (ABORT, exit 130)."""
    def stop_after_the_delay(inj):
        time.sleep(1.5)
        inj.stopped_at = time.monotonic()
        os.kill(os.getpid(), signal.SIGINT)      # run.py's handler: bring the arm to rest, ABORT

    rc, d, inj, wall = _run(shared, tmp_path, "delay", {"seconds": 0.05, "duration": 1.0}, then=stop_after_the_delay)
    out = capfd.readouterr()                 # fd level: the child processes' output too
    text = out.out + out.err
    tr = _transitions(d)
    assert tr, "the session has no transitions"
    print(f"delay 50 ms: run {wall:.1f} s; end -> exit {inj.shutdown:.2f} s; {tr[-1]['cause']}", file=sys.__stderr__)
    assert "FAULT" not in [t["dst"] for t in tr], f"a tolerated delay faulted: {[t for t in tr if t['dst'] == 'FAULT']}"
    assert rc == 130, f"exit {rc}: {text[-2000:]}"
    assert tr[-1]["dst"] == "ABORT" and "operator stop" in tr[-1]["cause"], tr[-1]
    assert "at rest" in tr[-1]["cause"] and "NOT at rest" not in tr[-1]["cause"], tr[-1]
    _assert_at_rest(shared, d)


@pytest.mark.timeout(60)
def test_the_control_process_gates_at_the_controllers_tcp_and_publishes_the_tcp_force():
    """The child's gate checks limits at the TCP: the planner's, which must match the TCP the
    controller reports (a mismatch fails the start, naming it), or else the controller's own."""
    from drivers.control_process import ControlProcess, ControlProcessError
    from planning.frames import CellGeometry, GripperGeometry
    from planning.ur5e import flange_T_tcp_for

    sim = _real_start(None, tcp_offset=[0.0, 0.0, 0.174, 0.0, 0.0, 0.0], noisy=False, max_lifetime_s=60.0)
    # the stale-state limit the CLI gives the loopback simulator (its stream stalls on a loaded host;
    # the real controller's default of 25 cycles froze this test at load 20)
    opts = {"priority": None, "lock_memory": False, "start_timeout": 45.0, "stale_limit": WIRE_STALE_CYCLES}
    try:
        wrong = flange_T_tcp_for(GripperGeometry(tcp_depth=0.03))      # 30 mm short of the controller's TCP
        with pytest.raises(ControlProcessError, match=r"controller's TCP is 30\.0 mm from the planner's"):
            ControlProcess({"type": "ur_rtde", "host": sim.host}, {}, flange_T_tcp=wrong, **opts).start()
        sim.inject("reset")
        geometry = CellGeometry()                                     # the gate's tray keep-out comes from it
        # (a high TCP speed limit: the move is fast, only the keep-out plane may trip)
        with ControlProcess({"type": "ur_rtde", "host": sim.host}, {"tcp_speed": 1.0}, flange_T_tcp=flange_T_tcp_for(),
                            geometry=geometry, v_max=np.full(6, 0.6), a_max=np.full(6, 3.0), **opts) as cp:
            st = cp.state()
            assert np.allclose(st.tcp_pose, sim.status()["tcp_pose"], atol=1e-4)
            assert st.tcp_force.shape == (6,) and np.all(np.isfinite(st.tcp_force))
            assert st.tcp_speed.shape == (6,) and np.abs(st.tcp_speed).max() < 1e-3
            # a target below the tray plane trips the child's gate: it has the geometry's keep-out plane
            q_low = UR5e(flange_T_tcp_for()).ik(_below_tray(st.tcp_pose, geometry), st.q)
            assert q_low is not None
            cp.set_targets(q_low)
            assert wait_until(lambda: bool(cp.fault()), 20.0), cp.state()
            assert "tray" in cp.fault() or "keep" in cp.fault(), cp.fault()
            assert cp.state().tcp_pose[2] > geometry.base_T_tray[2]    # stopped above the plane
    finally:
        sim.stop()


def _below_tray(tcp_pose, geometry):
    """The current TCP pose moved 5 mm under the tray plane (z of base_T_tray)."""
    from planning.frames import pose_to_matrix
    T = pose_to_matrix(tcp_pose)
    T[2, 3] = float(geometry.base_T_tray[2]) - 0.005
    return T
