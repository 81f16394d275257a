"""Run a simulator in its own process and control it from the caller.

ur_rtde's constructors hold the GIL while they wait on sockets, so a simulator in the
client's process would freeze exactly when the client needs it: it always runs in a
child (``python -m drivers.ursim.process``). Parent and child speak JSON lines over the
child's stdin/stdout; the child's log goes to a file (``handle.log_path``). The child
exits when told to, when its stdin closes (the parent died), or after
``max_lifetime_s`` — so a crashed test cannot leave a simulator behind for long.

    sim = start_simulator("127.0.0.2")
    sim.inject("protective_stop")
    sim.stop()
"""
from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from dataclasses import asdict, fields
from pathlib import Path

from drivers.ursim.controller import SimConfig

ROOT = Path(__file__).resolve().parents[2]


class SimulatorError(RuntimeError):
    pass


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        try:
            proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            pass


def candidate_hosts(start: int = 2, count: int = 200) -> list[str]:
    """127.0.x.y addresses to try when the caller does not care which one it gets."""
    pid_part = os.getpid() % 200
    return [f"127.0.{(pid_part + i // 250) % 250 + 1}.{i % 250 + start}" for i in range(count)]


class SimulatorHandle:
    """A simulator child process: ``host``, ``inject(fault, **kw)``, ``status()``, ``stop()``."""

    def __init__(self, proc: subprocess.Popen, log_path: str):
        self.proc = proc
        self.log_path = log_path
        self.keep_log = False                   # True: keep the child's log even after a clean stop
        self.host: str | None = None
        self._lines: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._rid = 0                           # request id: the child echoes it in its reply
        self._reader = threading.Thread(target=self._read, name="ursim-handle", daemon=True)
        self._reader.start()
        self._finalizer = weakref.finalize(self, _kill, proc)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def _reply(self, timeout: float, rid: int | None = None) -> dict:
        """The reply to request ``rid``: a late reply to an earlier request that timed out is dropped
        (read as this one's, it answered a status with an injection's reply on a starved host)."""
        t_end = time.monotonic() + timeout
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, t_end - time.monotonic()))
            except queue.Empty:
                raise SimulatorError(f"simulator did not answer within {timeout:.1f} s (log: {self.log_path})")
            if line is None:
                raise SimulatorError(f"simulator exited (code {self.proc.poll()}); log: {self.log_path}\n"
                                     + self.log_tail())
            rep = json.loads(line)
            if rid is None or rep.get("id") == rid:
                rep.pop("id", None)
                return rep

    def request(self, op: str, timeout: float = 5.0, **kw) -> dict:
        with self._lock:
            if self.proc.poll() is not None:
                raise SimulatorError(f"simulator is not running (exit code {self.proc.returncode})")
            self._rid += 1
            self.proc.stdin.write(json.dumps({"op": op, "id": self._rid, **kw}) + "\n")
            self.proc.stdin.flush()
            rep = self._reply(timeout, self._rid)
        if "error" in rep:
            raise SimulatorError(rep["error"])
        return rep

    def inject(self, fault: str, **kw) -> dict:
        """Inject a fault (see drivers.ursim.simulator for the names and their arguments)."""
        return self.request("inject", fault=fault, kw=kw)

    def status(self) -> dict:
        return self.request("status")

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_tail(self, n: int = 30) -> str:
        try:
            return "".join(Path(self.log_path).read_text(errors="replace").splitlines(True)[-n:])
        except OSError:
            return ""

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc.poll() is None:
            try:
                self.request("stop", timeout=timeout)
            except (SimulatorError, OSError, ValueError):
                pass
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
        _kill(self.proc)
        if (self.proc.returncode == 0 or not self.log_tail(1)) and not self.keep_log:
            try:
                os.unlink(self.log_path)        # a clean run leaves nothing behind
            except OSError:
                pass
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except (OSError, ValueError):
                pass

    def __enter__(self) -> SimulatorHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start_simulator(host: str | None = "127.0.0.2", config: SimConfig | None = None, *,
                    ready_timeout: float = 30.0, **overrides) -> SimulatorHandle:
    """Start a simulator child bound to ``host`` (any 127.x.y.z; None picks a free one) and wait
    until its three ports accept connections. ``overrides`` set SimConfig fields."""
    cfg = config or SimConfig()
    known = {f.name for f in fields(SimConfig)}
    bad = set(overrides) - known
    if bad:
        raise TypeError(f"start_simulator: unknown SimConfig fields {sorted(bad)}")
    cfg_d = {**asdict(cfg), **overrides}
    hosts = candidate_hosts() if host is None else [host]
    fd, log_path = tempfile.mkstemp(prefix="ursim-", suffix=".log")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("OMP_NUM_THREADS", "1")
    proc = subprocess.Popen([sys.executable, "-m", "drivers.ursim.process"], cwd=str(ROOT), env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=fd, text=True, bufsize=1)
    os.close(fd)
    handle = SimulatorHandle(proc, log_path)
    proc.stdin.write(json.dumps({"hosts": hosts, "config": cfg_d}) + "\n")
    proc.stdin.flush()
    try:
        rep = handle._reply(ready_timeout)
    except SimulatorError:
        handle.stop(timeout=1.0)
        raise
    if "error" in rep:
        handle.stop(timeout=1.0)
        raise SimulatorError(rep["error"])
    handle.host = rep["ready"]
    return handle


# -- the child ------------------------------------------------------------------------------
def _child_main() -> int:
    import logging

    from drivers.ursim.simulator import Simulator

    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    sys.setswitchinterval(0.0005)          # the 500 Hz clock must not wait 5 ms for the GIL
    out = sys.stdout

    def send(obj) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    first = sys.stdin.readline()
    if not first:
        return 1
    req = json.loads(first)
    sim = None
    errors = []
    for h in req["hosts"]:
        try:
            sim = Simulator(SimConfig(**{**req["config"], "host": h})).start()
            break
        except OSError as e:
            errors.append(f"{h}: {e}")
        except ValueError as e:
            send({"error": str(e)})
            return 2
    if sim is None:
        send({"error": "could not bind: " + "; ".join(errors[:3])})
        return 3
    send({"ready": sim.cfg.host})
    import gc
    gc.freeze()                            # start-up objects never need collecting: shorter GC pauses

    done = threading.Event()

    def lifetime() -> None:
        while not done.wait(0.2):
            if sim.expired():
                logging.getLogger("ursim").warning("max lifetime reached: stopping")
                sim.stop()
                os._exit(0)

    threading.Thread(target=lifetime, daemon=True).start()
    try:
        for line in sys.stdin:
            rid = None
            try:
                msg = json.loads(line)
                op, rid = msg.get("op"), msg.get("id")
                if op == "stop":
                    send({"ok": True, "id": rid})
                    break
                if op == "inject":
                    send({"ok": True, **sim.inject(msg["fault"], **msg.get("kw", {})), "id": rid})
                elif op == "status":
                    send({"ok": True, **sim.status(), "id": rid})
                else:
                    send({"error": f"unknown op {op!r}", "id": rid})
            except Exception as e:          # report, keep serving
                send({"error": f"{type(e).__name__}: {e}", "id": rid})
    finally:
        done.set()
        sim.stop()
    return 0


if __name__ == "__main__":
    sys.exit(_child_main())
