"""Faults on the wire, cell level: ``dlo-cell run JOB --dry-run --wire`` (the CLI's own ``main``, in
this process) against the loopback controller simulator, each fault injected into the simulator
while the arm moves (HOME). The real ur_rtde driver in the control process must detect it, and
the cell must end in FAULT with a reason that names it, the arm at rest and the session valid.
A package delay under the control process's stale-state limit is tolerated; one over it faults.

One simulator and one vision process serve the whole file (``start_simulator`` and
``VisionProcess`` are swapped for functions that hand out the shared ones; the simulator is reset
between runs): each run still starts its own control process and ur_rtde connection, as the CLI
does. The vision process is not what these tests look at (tests/test_run_wire.py runs the CLI with
its own), and its start-up (imports, two networks loaded and warmed) was most of each run's.

The simulator's arm is watched from here (``Injector``): once it moves, the fault is injected; an
arm that never moves is reported with where the run ended, and the run's own start-up limits
(the vision process's, the control process's) decide how long start-up may take.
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
from cell import vision_proc
from cell.build import WIRE_STALE_CYCLES, WIRE_WATCHDOG_HZ
from cell.cli import main as cli_main
from cell.session import has_footer, read_session
from planning.ur5e import UR5e

JOB = "config/jobs/default.yaml"
# rad/s: the arm is mid-motion above this joint speed. HOME's joint caps give it 0.125 rad/s on the
# base joint (cell.build.wire_robot), but a loop that overruns skips cycles and its trajectory
# slows with it: beside two busy loops the simulated arm peaked at 0.09 and at 0.041 rad/s
MOVING = 0.02
REST = 1e-3            # rad/s: at rest below
# s: from the simulated arm at rest to the run's FAULT: the owner's rest window (recovery.rest_timeout,
# 3 s of the state stream's time, cell.runtime.StreamWindow) plus the end of the run
REST_WINDOW = 4.0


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
    """What run.py gets: the shared object, except that its ``keep`` methods (``stop``) do nothing:
    the simulator (the vision process) outlives the run."""

    def __init__(self, obj, keep=("stop",)):
        self._h, self._keep = obj, keep

    def __getattr__(self, name):
        if name in self._keep:
            return lambda *a, **k: None
        return getattr(self._h, name)


_real_start = ursim_process.start_simulator
_RealVision = vision_proc.VisionProcess


class _SharedVision:
    """The one VisionProcess of the file, built on the first run's arguments; ``close`` is the file's."""

    def __init__(self):
        self.vp = None
        self.args = None

    def __call__(self, *a, **k):
        k = dict(k)
        wait = k.pop("wait", True)
        if self.vp is None or self.vp._closed:          # a run whose start failed closed it
            self.args = (a, k)
            self.vp = _RealVision(*a, wait=wait, **k)
        assert _key(a, k) == _key(*self.args), "build_parts asked for another vision process than the shared one"
        return _Proxy(self.vp, keep=("close",))


def _key(a, k):
    """The vision process's arguments as plain data (the camera model is built anew by each run)."""
    plain = lambda v: v.to_dict() if hasattr(v, "to_dict") else v
    return repr(([plain(v) for v in a], {n: plain(v) for n, v in sorted(k.items())}))


@pytest.fixture(scope="module")
def shared():
    s, vision = _Shared(), _SharedVision()
    ursim_process.start_simulator = s.start
    vision_proc.VisionProcess = vision
    try:
        yield s
    finally:
        ursim_process.start_simulator = _real_start
        vision_proc.VisionProcess = _RealVision
        if vision.vp is not None:
            vision.vp.close()
        if s.handle is not None:
            s.handle.stop()


class Injector(threading.Thread):
    """Watches the simulator; once the arm moves, injects ``fault`` (then ``then(self)``, if given),
    then watches for the simulated arm at rest for ``rest_timeout`` s.

    It waits for the arm to move as long as the run goes on (``quit`` is set when it returned): the
    CLI's start-up -- imports, the control process, the vision process loading its models -- took
    70 s at load 11 and over 200 s beside two busy loops on this 2-core host, and the run's own
    start-up limits are the ones that must decide (a fixed window here failed runs that were
    merely slow)."""

    def __init__(self, sim, fault, kw=None, then=None, rest_timeout=10.0):
        super().__init__(name="injector", daemon=True)
        self.sim, self.fault, self.kw, self.then = sim, fault, kw or {}, then
        self.rest_timeout = rest_timeout
        self.at = None               # monotonic time of the injection
        self.rest_at = None          # ... and of the simulated arm at rest after it
        self.dq_at = 0.0
        self.dq_max = 0.0            # the fastest joint speed seen before the injection
        self.late = 0                # status requests the simulator answered late
        self.error = None
        self.quit = threading.Event()

    def run(self):
        try:
            t_end = still = None
            while not self.quit.is_set() and (t_end is None or time.monotonic() < t_end):
                try:
                    dq = float(np.abs(self.sim.status()["dq"]).max())
                except ursim_process.SimulatorError as e:
                    if "did not answer" not in str(e):
                        raise
                    self.late += 1
                    continue                    # a starved simulator answers late: ask again
                self.dq_max = max(self.dq_max, dq)
                if dq >= REST:
                    still = None
                elif still is None:
                    still = time.monotonic()
                if self.at is None and self.dq_max > 10 * REST and still is not None \
                        and time.monotonic() - still > 3.0:
                    # HOME's move ended (a choppy stream pauses it for a moment, not 3 s) without
                    # reaching MOVING: nothing will be injected; end the run now (run.py's Ctrl-C)
                    # instead of planning and placing for minutes
                    self.error = f"the HOME move ended at {self.dq_max:.3f} rad/s peak, under {MOVING} rad/s"
                    os.kill(os.getpid(), signal.SIGINT)
                    return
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
    t_end = None
    try:
        rc = cli_main(["run", JOB, "--dry-run", "--wire", "--yes", "--quiet", "--log", str(log)])
        t_end = time.monotonic()
    finally:
        ursim_process.start_simulator = shared.start
        inj = holder.get("inj")
        if inj is not None:
            if t_end is not None and inj.at is not None and inj.is_alive():
                # the run may end before the arm rests (a dead control child leaves the stop to
                # the controller's watchdog, and the owner says "rest not confirmed" at once):
                # the shared simulator outlives the run, so watch it to the end of the rest window
                inj.join(max(0.0, inj.at + inj.rest_timeout - time.monotonic()) + 0.5)
            inj.quit.set()
            inj.join(5.0)
    t_end = t_end if t_end is not None else time.monotonic()
    wall = t_end - t0
    assert inj is not None, f"run.py never started its simulator (rc {rc}): nothing was injected"
    assert inj.error is None, f"the injector failed: {inj.error!r}"
    assert log.exists(), f"the run (rc {rc}) wrote no session at {log}"
    assert has_footer(log), f"{log} has no footer (rc {rc})"
    d = read_session(log)
    assert d.complete, f"the session is not complete (rc {rc}): {d.problem}"
    tr = _transitions(d)
    assert tr, f"the session has no transitions (rc {rc})"
    assert inj.at is not None, (f"the arm never moved in {wall:.0f} s (rc {rc}; the run ended in {tr[-1]['dst']}: "
                                f"{tr[-1]['cause']}): nothing was injected")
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


def _assert_no_traceback(text):
    for word in ("Traceback", "UnpicklingError"):
        if word in text:
            i = text.index(word)
            raise AssertionError(f"the run's output has a {word}: {text[max(0, i - 200):i + 2000]}")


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
    end = tr[-1]
    to_fault = end["t"] - inj.at
    to_rest = None if inj.rest_at is None else inj.rest_at - inj.at
    print(f"{fault}: run {wall:.1f} s; injection -> simulated arm at rest {_s(to_rest)}, -> {end['dst']} "
          f"{to_fault:.2f} s; end -> exit {inj.shutdown:.2f} s; late status answers {inj.late}; {end['cause']}",
          file=sys.__stderr__)
    _assert_no_traceback(text)
    assert end["dst"] == "FAULT", f"ended in {end['dst']} ({end['cause']}), not FAULT"
    assert rc == 1, f"exit {rc}, not 1 (FAULT): {text[-2000:]}"
    assert end["src"] == "HOME", f"the fault came in {end['src']}, not while HOME moved: {end}"
    assert to_rest is not None, (f"the simulated arm was not seen at rest within {inj.rest_timeout:.0f} s of the "
                                 f"injection: {end}")
    cause = end["cause"].lower()
    if fault == "drop_connection" and "control process died (sigsegv)" in cause:
        # ur_rtde 1.6.5 can segfault when its link drops under it (why it runs in the control
        # child): the owner cannot confirm rest and says so; the controller's watchdog, no longer
        # kicked, must have stopped the arm within its period (plus the deceleration)
        assert "not confirmed" in cause and "watchdog" in cause, f"a dead child's FAULT must say so: {end['cause']}"
        assert to_rest <= 1.0 / WIRE_WATCHDOG_HZ + 1.0, (
            f"the controller's watchdog ({1.0 / WIRE_WATCHDOG_HZ:.2f} s) did not bring the arm to rest: "
            f"at rest {to_rest:.2f} s after the injection")
        assert "FAILED (FAULT:" in text, f"the CLI's summary line does not say FAILED (FAULT: ...): {text[-2000:]}"
        st = shared.handle.status()          # the session's last state is from before the death
        assert np.abs(st["dq"]).max() < REST, f"the simulated arm is still moving: {st}"
        return
    assert any(w in cause for w in words), f"the FAULT's cause names none of {words}: {end['cause']}"
    assert "at rest" in cause and "not confirmed" not in cause, \
        f"the FAULT does not confirm the arm at rest (the simulated arm was, {to_rest:.2f} s after): {end['cause']}"
    # the run ends once rest is confirmed: within the rest window after the arm came to rest
    assert to_fault < to_rest + REST_WINDOW, (f"FAULT {to_fault:.2f} s after the injection, {to_fault - to_rest:.2f} s "
                                              f"after the simulated arm was at rest: {end}")
    assert "FAILED (FAULT:" in text, f"the CLI's summary line does not say FAILED (FAULT: ...): {text[-2000:]}"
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
    print(f"delay 50 ms: run {wall:.1f} s; end -> exit {inj.shutdown:.2f} s; {tr[-1]['cause']}", file=sys.__stderr__)
    _assert_no_traceback(text)
    assert "FAULT" not in [t["dst"] for t in tr], f"a tolerated delay faulted: {[t for t in tr if t['dst'] == 'FAULT']}"
    assert getattr(inj, "stopped_at", None) is not None, f"the operator stop after the delay was never sent: {tr[-1]}"
    assert rc == 130, f"exit {rc}, not 130 (the operator stop): {text[-2000:]}"
    assert tr[-1]["dst"] == "ABORT" and "operator stop" in tr[-1]["cause"], \
        f"the run did not end in ABORT by the operator stop: {tr[-1]}"
    assert "at rest" in tr[-1]["cause"] and "NOT at rest" not in tr[-1]["cause"], \
        f"the ABORT does not confirm the arm at rest: {tr[-1]}"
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
    # and its watchdog frequency (a normal-priority child here stalls past 100 ms: at 10 Hz the
    # controller stopped the program under load before the gate could trip)
    opts = {"priority": None, "lock_memory": False, "start_timeout": 45.0, "stale_limit": WIRE_STALE_CYCLES,
            "watchdog_hz": WIRE_WATCHDOG_HZ}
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
            sim_pose = sim.status()["tcp_pose"]
            assert np.allclose(st.tcp_pose, sim_pose, atol=1e-4), \
                f"the child publishes TCP pose {st.tcp_pose}, the simulator reports {sim_pose}"
            assert st.tcp_force.shape == (6,) and np.all(np.isfinite(st.tcp_force)), \
                f"the child publishes no finite TCP force: {st.tcp_force}"
            assert st.tcp_speed.shape == (6,) and np.abs(st.tcp_speed).max() < 1e-3, \
                f"the arm at rest publishes TCP speed {st.tcp_speed}"
            # a target below the tray plane trips the child's gate: it has the geometry's keep-out plane
            q_low = UR5e(flange_T_tcp_for()).ik(_below_tray(st.tcp_pose, geometry), st.q)
            assert q_low is not None, "no IK for the pose 5 mm under the tray plane"
            cp.set_targets(q_low)
            assert wait_until(lambda: bool(cp.fault()), 20.0), \
                f"a target under the tray plane did not trip the child's gate in 20 s: {cp.state()}"
            assert "tray" in cp.fault() or "keep" in cp.fault(), f"the trip does not name the tray plane: {cp.fault()}"
            z = cp.state().tcp_pose[2]
            assert z > geometry.base_T_tray[2], f"the TCP went under the tray plane (z {z:.4f} m) before the stop"
    finally:
        sim.stop()


def _below_tray(tcp_pose, geometry):
    """The current TCP pose moved 5 mm under the tray plane (z of base_T_tray)."""
    from planning.frames import pose_to_matrix
    T = pose_to_matrix(tcp_pose)
    T[2, 3] = float(geometry.base_T_tray[2]) - 0.005
    return T
