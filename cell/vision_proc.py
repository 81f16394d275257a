"""Perception in its own process (real-time runs): frames in, estimates out, over a pipe.

Threads share the GIL, and perception's numpy work holds it for tens of milliseconds at a
time, which is enough to make the 500 Hz loop thread miss its state deadlines. The child
builds its own ``vision.pipeline.Perception`` from the models folder and the camera model;
the parent's vision thread sends the frame (the logged bytes' decoded image) with the
planned node and blocks on the reply, which releases the GIL.

One request is on the pipe at a time (a lock): a ``close()`` from the main thread while the
vision thread waits for a reply must not interleave its bytes with a frame's, or the child
reads a torn message (the UnpicklingError once seen at shutdown).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import threading
import time


def _child(conn, models_dir, camera_doc, threads, segment_window=True, segmenter_precision="int8", thresholds=None,
           model_sha256=None, model_sha256_source=""):
    from drivers.camera import Frame
    from drivers.camera_model import PinholeCamera
    from planning.job import job_from_dict
    from planning.stages import PlanNode
    from vision.pipeline import Perception
    try:
        perception = Perception(models_dir, PinholeCamera.from_dict(camera_doc, "camera"), threads=threads,
                                thresholds=thresholds, model_sha256=model_sha256,
                                model_sha256_source=model_sha256_source,
                                segment_window=segment_window, segmenter_precision=segmenter_precision)
        perception.warm_up()
    except Exception as e:  # noqa: BLE001 -- a bad model file: the parent reports it and stops
        conn.send(("failed", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", None))
    jobs = {}
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError, pickle.UnpicklingError):   # the parent went away mid-message
            return
        if msg is None:
            # nothing to flush: skip the interpreter's teardown (torch's takes over a second)
            conn.close()
            os._exit(0)
        # VisionProcess.set_appearance / set_rest_curvature: a setting that fails leaves the child
        # as it was and says why
        setters = {"appearance": perception.set_appearance, "rest_curvature": perception.set_rest_curvature}
        if isinstance(msg[0], str) and msg[0] in setters:
            try:
                setters[msg[0]](msg[1])
                reply = ("ok", None)
            except Exception as e:  # noqa: BLE001
                reply = ("error", f"{type(e).__name__}: {e}")
            try:
                conn.send(reply)
            except (OSError, BrokenPipeError):
                return
            continue
        image, t, index, node_doc, job_doc = msg
        key = repr(job_doc)
        if key not in jobs:
            jobs[key] = job_from_dict(job_doc, "job")
        try:
            node = None if node_doc is None else PlanNode.from_json(node_doc)   # None: perception says why
            reply = ("ok", perception.process(Frame(image=image, t=t, index=index), node, jobs[key]))
        except Exception as e:  # noqa: BLE001 -- never kill the child on one frame
            reply = ("error", f"{type(e).__name__}: {e}")
        try:
            conn.send(reply)
        except (OSError, BrokenPipeError):                    # the parent closed its end: done
            return


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process (Linux /proc), None where unreadable."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


class VisionProcess:
    """``process(frame, node, job)`` like Perception, computed in a child process."""

    def __init__(self, models_dir, camera_model, threads: int | None = 1, ready_timeout: float = 120.0,
                 segment_window: bool = True, segmenter_precision: str = "int8", thresholds=None,
                 model_sha256: dict | None = None, model_sha256_source: str = "", wait: bool = True):
        """``wait=False``: return once the child is started; ``wait_ready()`` waits for it (the
        owner starts its other parts meanwhile: the child's imports and model loads take tens of
        seconds on a loaded host)."""
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child, args=(child, None if models_dir is None else str(models_dir),
                                                      camera_model.to_dict(), threads, segment_window,
                                                      segmenter_precision,
                                                      None if thresholds is None else str(thresholds),
                                                      dict(model_sha256 or {}), model_sha256_source),
                                  daemon=True)
        self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self._closed = False
        self._ready = False
        self._ready_timeout, self._t_start = float(ready_timeout), time.monotonic()
        if wait:
            self.wait_ready()

    def wait_ready(self, stall_s: float = 60.0) -> None:
        """Wait until the child has loaded and warmed the networks: its imports and first
        inferences take seconds, which the first live frame (LOAD's length) must not wait for.

        RuntimeError once the child has used ``ready_timeout`` s of CPU time, or used none for
        ``stall_s`` s (hung), or exited. CPU time, not the wall clock: the start-up takes ~7 s of
        the child's CPU time, 20 s wall at load 17 on this 2-core host and over 120 s beside two
        busy loops at load 20, where a wall limit failed a child that was merely waiting for a
        core (the wall clock where /proc is not readable)."""
        if self._ready:
            return
        ready_timeout, pid = self._ready_timeout, self._proc.pid
        cpu_seen, progress_at = 0.0, time.monotonic()
        why = None
        while not self._conn.poll(0.25):
            now, cpu = time.monotonic(), _cpu_seconds(pid)
            if not self._proc.is_alive():
                why = f"exited with code {self._proc.exitcode}"
            elif cpu is None:
                if now - self._t_start > ready_timeout:
                    why = f"not ready within {ready_timeout:.0f} s"
            elif cpu >= ready_timeout:
                why = f"not ready after {cpu:.0f} s of its CPU time"
            elif cpu > cpu_seen:
                cpu_seen, progress_at = cpu, now
            elif now - progress_at > stall_s:
                why = f"not ready, and no CPU time used for {stall_s:.0f} s (hung after {cpu:.1f} s)"
            if why is not None:
                break
        try:
            kind, why = self._conn.recv() if why is None else ("failed", why)
        except (EOFError, OSError):
            kind, why = "failed", f"exited with code {self._proc.exitcode}"
        if kind != "ready":
            self.close(timeout=1.0)
            raise RuntimeError(f"vision process: {why}")
        self._ready = True

    def process(self, frame, node, job):
        from planning.job import job_to_dict
        d = job_to_dict(job)
        doc = {k: v for k, v in d.items() if k in ("name", "dlo", "surface", "plane", "start", "target", "clearance")}
        with self._lock:
            if self._closed:
                raise RuntimeError("vision process closed")
            try:
                self._conn.send((frame.image, float(frame.t), int(frame.index),
                                 None if node is None else node.to_json(), doc))
                kind, out = self._conn.recv()
            except (EOFError, OSError) as e:
                raise RuntimeError(f"vision process gone ({type(e).__name__})") from None
        if kind == "error":
            raise RuntimeError(out)
        return out

    def set_appearance(self, model_doc: dict) -> None:
        """Perception.set_appearance in the child (vision.adapt.AppearanceModel.to_dict())."""
        self._set("appearance", dict(model_doc))

    def set_rest_curvature(self, kappa0: float) -> None:
        """Perception.set_rest_curvature in the child."""
        self._set("rest_curvature", float(kappa0))

    def _set(self, what: str, value) -> None:
        with self._lock:
            if self._closed:
                raise RuntimeError("vision process closed")
            try:
                self._conn.send((what, value))
                kind, out = self._conn.recv()
            except (EOFError, OSError) as e:
                raise RuntimeError(f"vision process gone ({type(e).__name__})") from None
        if kind == "error":
            raise RuntimeError(out)

    def close(self, timeout: float = 5.0) -> None:
        """Ask the child to exit after the request in flight (if any) has its reply; kill it if it
        does not. Safe to call twice."""
        got = self._lock.acquire(timeout=timeout)
        try:
            if not self._closed and got:
                try:
                    self._conn.send(None)
                except (OSError, BrokenPipeError):
                    pass
            self._closed = True
        finally:
            if got:
                self._lock.release()
        self._proc.join(timeout=timeout if got else 0.5)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)
        try:
            self._conn.close()
        except OSError:
            pass
