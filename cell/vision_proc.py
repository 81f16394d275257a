"""Perception in its own process (real-time runs): frames in, estimates out, over a pipe.

Threads share the GIL, and perception's numpy work holds it for tens of milliseconds at a
time, which is enough to make the 500 Hz loop thread miss its state deadlines. The child
builds its own ``vision.pipeline.Perception`` from the models folder and the camera model;
the parent's vision thread sends the frame (the logged bytes' decoded image) with the
planned node and blocks on the reply, which releases the GIL.
"""
from __future__ import annotations

import multiprocessing as mp


def _child(conn, models_dir, camera_doc, threads):
    from drivers.camera import Frame
    from drivers.camera_model import PinholeCamera
    from planning.job import job_from_dict
    from planning.stages import PlanNode
    from vision.pipeline import Perception
    perception = Perception(models_dir, PinholeCamera.from_dict(camera_doc, "camera"), threads=threads)
    jobs = {}
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        image, t, index, node_doc, job_doc = msg
        key = repr(job_doc)
        if key not in jobs:
            jobs[key] = job_from_dict(job_doc, "job")
        try:
            est = perception.process(Frame(image=image, t=t, index=index), PlanNode.from_json(node_doc), jobs[key])
            conn.send(("ok", est))
        except Exception as e:   # never kill the child on one frame
            conn.send(("error", f"{type(e).__name__}: {e}"))


class VisionProcess:
    """``process(frame, node, job)`` like Perception, computed in a child process."""

    def __init__(self, models_dir, camera_model, threads: int | None = 1):
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child, args=(child, None if models_dir is None else str(models_dir),
                                                      camera_model.to_dict(), threads), daemon=True)
        self._proc.start()
        child.close()

    def process(self, frame, node, job):
        from planning.job import job_to_dict
        d = job_to_dict(job)
        doc = {k: v for k, v in d.items() if k in ("name", "dlo", "surface", "plane", "start", "target", "clearance")}
        self._conn.send((frame.image, float(frame.t), int(frame.index), node.to_json(), doc))
        kind, out = self._conn.recv()
        if kind == "error":
            raise RuntimeError(out)
        return out

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.kill()
