"""thresholds.yaml from the cell's own nominal sessions.

`dlo-cell eval-vision` sets the weights and eps from perception's errors on frames rendered at
the plan: it measures perception. In the closed loop the estimate also differs from the plan
because the true strip does (stiffer or softer than the planner's model, under gravity, the
servo's lag), and with an accurate perception that difference is the larger: thresholds from
rendered frames alone then call every placement diverged (README, "Thresholds"). Here the errors
come from sessions of placements that went as they should (a lab's first nominal runs, or
``bench/campaign.py --log-dir``), as the cell logged them on ``/vision/errors``:

- weights: 1/sigma of each error over the decided frames (as eval-vision, the paper's rule; the
  elastica term only where the plan's k is at least ``elastica_min_k``, where the loop uses it);
- eps: the smallest value under which none of the sessions would have asked for a recovery (no
  ``n_frames`` consecutive decided frames above it, the loop's rule: frames it could not use do
  not break a run), times ``margin``.

Replaying the same sessions with the result asks for no recovery by construction; a different
set of nominal sessions is the check (README: bench/campaign.py with another seed).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cell.closed_loop import ClosedLoop, LoopParams
from planning.validate import ConfigError
from vision import thresholds as th

NAMES = th.NAMES
DECIDED = ("ok", "high", "recover")     # verdicts of frames the loop compared with eps


@dataclass(frozen=True)
class SessionErrors:
    """The decided frames of one session, in order: errors (N, 3), the plan's k and stage of each."""

    name: str
    errors: np.ndarray
    planned_k: np.ndarray
    regressor_sha256: str
    planned_stage: np.ndarray | None = None     # None: every frame counts as gated by k


def session_errors(data, name: str = "") -> SessionErrors:
    """The frames of a read session (cell.session.SessionData) the loop decided on."""
    ks = {}
    for _, est in data.topic("/vision/estimate"):
        node = est.get("planned_node") or {}
        if "frame" in est and "k" in node:
            ks[int(est["frame"])] = (float(node["k"]), int(node.get("stage", 0)))
    rows, k = [], []
    for _, d in data.topic("/vision/errors"):
        if d.get("verdict") not in DECIDED:
            continue
        e = [float(d.get(n, math.nan)) for n in NAMES]
        if not all(math.isfinite(v) for v in e):
            continue
        rows.append(e)
        k.append(ks.get(int(d.get("frame", -1)), (math.nan, 0)))
    sha = str(((data.provenance or {}).get("hashes") or {}).get("regressor", ""))
    kk = np.asarray(k, float).reshape(-1, 2)
    return SessionErrors(name or str(data.path), np.asarray(rows, float).reshape(-1, 3), kk[:, 0], sha,
                         kk[:, 1].astype(int))


def uses_elastica(s: SessionErrors, elastica_min_k: float) -> np.ndarray:
    """Frames whose error has the elastica term, by the loop's own rule (ClosedLoop.weights_for)."""
    rule = ClosedLoop(LoopParams(weights={n: 1.0 for n in NAMES}, eps=1.0, n_frames=1, elastica_min_k=elastica_min_k))
    stages = s.planned_stage if s.planned_stage is not None else [None] * len(s.planned_k)
    return np.array([("elastica" in rule.weights_for(float(k), None if st is None else int(st)))
                     for k, st in zip(s.planned_k, stages)], bool)


def weighted(s: SessionErrors, weights: dict, elastica_min_k: float) -> np.ndarray:
    """The loop's accuracy error of each frame."""
    w = np.array([weights[n] for n in NAMES], float)
    W = np.where(uses_elastica(s, elastica_min_k)[:, None], w[None], w[None] * np.array([1.0, 0.0, 1.0]))
    return (s.errors * W).sum(axis=1)


def run_level(e: np.ndarray, n_frames: int) -> float:
    """The largest eps at which ``n_frames`` consecutive values of ``e`` all exceed it: the max
    over windows of the window's min (0 when there are fewer frames than that)."""
    if len(e) < n_frames:
        return 0.0
    win = np.lib.stride_tricks.sliding_window_view(e, n_frames)
    return float(win.min(axis=1).max())


def derive(sessions: list[SessionErrors], n_frames: int = 3, margin: float = 1.25,
           elastica_min_k: float = 0.0) -> th.Thresholds:
    if not sessions:
        raise ConfigError("sessions: none given (fix: name the .mcap files of nominal placements)")
    shas = {s.regressor_sha256 for s in sessions}
    if len(shas) != 1:
        raise ConfigError(f"sessions: recorded with {len(shas)} different regressors ({', '.join(sorted(shas))[:80]}) "
                          f"(fix: derive from sessions of one model)")
    sha = next(iter(shas))
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        sha = "0" * 64     # perception without learned models (models_dir: null): no model to stamp
    if n_frames < 1:
        raise ConfigError(f"--n-frames: must be >= 1, got {n_frames}")
    if not margin >= 1.0:
        raise ConfigError(f"--margin: must be >= 1, got {margin}")
    E = np.vstack([s.errors for s in sessions])
    if len(E) < 20:
        raise ConfigError(f"sessions: {len(E)} decided frames in all (fix: give more or longer nominal sessions)")
    use_el = np.concatenate([uses_elastica(s, elastica_min_k) for s in sessions])
    sig = {"shape": float(np.std(E[:, 0])), "elastica": float(np.std(E[use_el, 1])) if use_el.sum() > 1 else 1.0,
           "tangent": float(np.std(E[:, 2]))}
    w = {n: 1.0 / max(sig[n], 1e-9) for n in NAMES}
    levels = {s.name: run_level(weighted(s, w, elastica_min_k), n_frames) for s in sessions}
    eps = margin * max(levels.values())
    if not eps > 0.0:
        raise ConfigError("sessions: every decided frame has zero error (fix: check the sessions are real placements)")
    acc = np.concatenate([weighted(s, w, elastica_min_k) for s in sessions])
    stats = {"method": "sessions", "sigma": sig, "margin": margin, "elastica_min_k": elastica_min_k,
             "frames": int(len(E)), "sessions": len(sessions),
             "weighted_p95": float(np.quantile(acc, 0.95)), "weighted_max": float(acc.max()),
             "run_levels": {Path(k).name: round(v, 4) for k, v in levels.items()}}
    return th.Thresholds(weights=w, eps=float(eps), n_frames=int(n_frames), model_sha256=sha,
                         stats=stats)
