"""The low-level layer's decision (the paper's Algorithm 1, last step), one frame at a time.

Per estimate: the weighted accuracy error
``e = w_shape*shape_err + w_elastica*elastica_err + w_tangent*tangent_err``
(weights, eps and N from thresholds.yaml) is compared with eps; N consecutive
usable frames above eps ask for a recovery (rest, re-plan from the observed
state, resume). An estimate older than ``max_age`` (its frame timestamp against
the clock), below ``min_confidence`` or not finite is never acted on: it
neither counts towards a recovery nor clears the count. The controller is a
pure function of the estimates it is fed, so replay reproduces it exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum


class Verdict(str, Enum):
    OK = "ok"              # e <= eps
    HIGH = "high"          # e > eps, fewer than N in a row
    RECOVER = "recover"    # e > eps for N frames in a row
    STALE = "stale"        # estimate too old: ignored
    UNUSABLE = "unusable"  # low confidence or NaN: ignored


@dataclass(frozen=True)
class LoopParams:
    weights: dict            # {"shape": w, "elastica": w, "tangent": w}
    eps: float
    n_frames: int
    max_age: float = 0.2
    min_confidence: float = 0.5
    # below this planned modulus the strip is nearly straight and its elastica parameters (L~, s0)
    # are not observable: the elastica term is left out of the error there (shape and tangent stay)
    elastica_min_k: float = 0.0
    # the planned stages the rule applies in. All three: at the touch the plan's last stage I node
    # is a straight strip (k ~ 0.005) and its L~ and s0 are as unobservable as in stage II's first
    # nodes (a false alarm at every touch otherwise). Sessions recorded before the field: (2, 3)
    elastica_min_k_stages: tuple = (1, 2, 3)
    # a planned arc that covers less than this fraction of its period L~ (the low stage II/III arcs,
    # planning.planner PlannerSettings.low_arc) draws nearly the same shape over a wide range of
    # L~: L~ is not observable there (default dry run: shape error 0.4-1.4 mm, tangent 0.01 rad,
    # and L~ off by ~0.6 L, an elastica error of 0.6 = 50 of the weighted error), so the elastica
    # term is left out as for a nearly straight node
    elastica_min_q: float = 0.4


@dataclass(frozen=True)
class Decision:
    t: float                 # frame timestamp
    verdict: Verdict
    error: float             # weighted accuracy error (nan when not computed)
    run: int                 # consecutive frames above eps after this one
    reason: str = ""

    def to_json(self) -> dict:
        return {"t": self.t, "verdict": self.verdict.value, "error": self.error, "run": self.run,
                "reason": self.reason}


def accuracy_error(errors: dict, weights: dict) -> float:
    """Weighted sum of the shape, elastica and tangent errors (nan if one is missing or not finite)."""
    total = 0.0
    for name, w in weights.items():
        v = errors.get(name)
        if v is None:
            return math.nan
        v = float(v)
        if not math.isfinite(v):
            return math.nan
        total += float(w) * v
    return total


@dataclass
class ClosedLoop:
    params: LoopParams
    run: int = 0
    decisions: list = field(default_factory=list)

    def reset(self) -> None:
        """After a re-plan the reference changes: the count starts again."""
        self.run = 0

    def weights_for(self, planned_k: float | None, planned_stage: int | None = None,
                    planned_q: float | None = None) -> dict:
        w = self.params.weights
        if (planned_q is not None and math.isfinite(planned_q) and planned_stage in (2, 3)
                and planned_q < self.params.elastica_min_q):
            return {k: v for k, v in w.items() if k != "elastica"}
        if planned_stage is not None and int(planned_stage) not in self.params.elastica_min_k_stages:
            return w
        if planned_k is not None and math.isfinite(planned_k) and planned_k < self.params.elastica_min_k:
            return {k: v for k, v in w.items() if k != "elastica"}
        return w

    def update(self, now: float, frame_t: float, errors: dict, confidence: float,
               reason: str = "", planned_k: float | None = None, planned_stage: int | None = None,
               planned_q: float | None = None) -> Decision:
        p = self.params
        age = now - frame_t
        if not math.isfinite(frame_t) or age > p.max_age:
            d = Decision(frame_t, Verdict.STALE, math.nan, self.run, f"estimate {age:.3f} s old > {p.max_age} s")
        else:
            e = accuracy_error(errors, self.weights_for(planned_k, planned_stage, planned_q))
            conf = float(confidence) if confidence is not None else math.nan
            if not math.isfinite(e) or not math.isfinite(conf) or conf < p.min_confidence:
                why = "error not finite" if not math.isfinite(e) else f"confidence {conf:.2f}"
                why += f" ({reason})" if reason else ""
                d = Decision(frame_t, Verdict.UNUSABLE, e, self.run, why)
            elif e > p.eps:
                self.run += 1
                v = Verdict.RECOVER if self.run >= p.n_frames else Verdict.HIGH
                d = Decision(frame_t, v, e, self.run,
                             f"accuracy error {e:.3g} > eps {p.eps:.3g} for {self.run} frame(s)")
            else:
                self.run = 0
                d = Decision(frame_t, Verdict.OK, e, 0)
        self.decisions.append(d)
        return d


def period_fraction(node) -> float:
    """The part of its period L~ a planned node's free arc covers: (L_f - l) / L~, L_f the length
    of the node's shape (nan without a period)."""
    import numpy as np
    sh = np.asarray(node.shape, dtype=float)
    L_f = float(np.sum(np.hypot(np.diff(sh[:, 0]), np.diff(sh[:, 1]))))
    Lt = float(node.Ltilde)
    return (L_f - float(node.l)) / Lt if Lt > 0.0 else math.nan
