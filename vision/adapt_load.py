"""Where the cell learns the job's appearance (vision/adapt.py): at LOAD, and from a recorded session.

``at_load(cell)`` runs in LOAD with the strip just grasped and the arm at the start pose: a few
frames of the strip hanging at the stage-I node, perceived and recorded like LOAD's own (so that
``dlo-cell adapt SESSION`` and replay see the very frames), teach the appearance; perception uses it
from then on (``set_appearance``), and the session's ``/cell/events`` gets ``appearance_adapted``
with the model (replay installs the same model at the same time) or ``appearance_failed``.

``session_views(data)`` gives the frames a session recorded at LOAD (the estimates with a stage-I
planned node before ``length_measured``) and, with ``stage1``, the transport's stage-I frames whose
estimate was usable (the estimated shape is then the known one).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from planning.validate import ConfigError
from vision.adapt import AppearanceModel, learn

EVENT = "appearance_adapted"
FAILED = "appearance_failed"


def at_load(cell, frames: int = 2, window: float = 1.0) -> str:
    """LOAD's adaptation (``perception.adapt``, on by default). Returns the note for LOAD's cause."""
    # the models perception loaded from its folder at start go into the session first: replay
    # installs what the session says, never what a folder holds by then
    models_dir = getattr(cell.cfg.perception, "models_dir", None)
    for path in sorted(Path(models_dir).glob("appearance-*.json")) if models_dir is not None else []:
        try:
            m = AppearanceModel.load(path)
        except ConfigError as e:
            cell._event(FAILED, reason=str(e))
            continue
        cell._event(EVENT, model=m.to_dict(), frames=[], used=bool(m.ok), file=str(path))
    if not getattr(cell.cfg.perception, "adapt", True):
        return ""
    node = getattr(cell, "_start_node", None)
    camera = cell.p.camera_model
    setter = getattr(cell.p.perception, "set_appearance", None)
    if node is None or camera is None or setter is None:
        return ""
    images, index = [], []
    for frame in cell._fresh_frames(window, lambda: len(images) < frames):
        # perceived and recorded as LOAD's frames are: the session then holds what was learned from
        est, dt = cell._perceive(frame, node)
        cell._record_estimate(frame, node, est, None, dt)
        _, img = cell._encode(frame.image)       # the decoded bytes the session holds
        images.append(img)
        index.append(int(frame.index))
    if not images:
        cell._event(FAILED, reason="no frame at LOAD")
        return "; appearance not learned (no frame)"
    try:
        model = learn(images, [node.shape] * len(images), camera, cell.job.dlo,
                      grippers=[node.gripper] * len(images), source="LOAD frames")
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
        cell._event(FAILED, reason=f"{type(e).__name__}: {e}", frames=index)
        return f"; appearance not learned ({e})"
    cell._event(EVENT, model=model.to_dict(), frames=index, used=bool(model.ok))
    if not model.ok:
        return f"; appearance learned but not used ({model.note})"
    setter(model.to_dict())
    return f"; appearance learned from {len(images)} frames (IoU {model.fit_iou:.2f})"


def recorded(data) -> list[tuple[float, AppearanceModel]]:
    """The models a session's LOAD installed, with their times (replay installs them alike)."""
    out = []
    for t, m in data.topic("/cell/events"):
        if m and m.get("kind") == EVENT and m.get("used") and isinstance(m.get("model"), dict):
            out.append((float(t), AppearanceModel.from_dict(m["model"], f"session event {EVENT} at t={t:.3f}")))
    return out


def session_views(data, stage1: bool = False, max_frames: int = 8):
    """(images, shapes, grippers, frame indices) a session recorded to learn from (see the module)."""
    from cell.replay import decode_image
    from planning.stages import PlanNode

    loaded = [t for t, m in data.topic("/cell/events") if m and m.get("kind") == "length_measured"]
    t_loaded = min(loaded) if loaded else math.inf
    images = {round(t, 6): m for t, m in data.topic("/camera/image") if m}
    load, later = [], []
    for t, est in data.topic("/vision/estimate"):
        if not est or est.get("planned_node") is None:
            continue
        node = est["planned_node"]
        img = images.get(round(t, 6))
        if int(node.get("stage", 0)) != 1 or img is None:
            continue
        pn = PlanNode.from_json(node)
        if t <= t_loaded:
            load.append((img, np.asarray(pn.shape, float), pn.gripper, int(est.get("frame", -1))))
        elif stage1 and float(est.get("confidence") or 0.0) >= 0.5 and not est.get("reason") and est.get("shape"):
            later.append((img, np.asarray(est["shape"], float), pn.gripper, int(est.get("frame", -1))))
    views = load[-max_frames:]
    if later and len(views) < max_frames:
        step = max(1, len(later) // (max_frames - len(views)))
        views += later[::step][: max_frames - len(views)]
    return ([decode_image(v[0]) for v in views], [v[1] for v in views], [v[2] for v in views],
            [v[3] for v in views])
