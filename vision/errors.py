"""The paper's three errors between an observed shape S^ and a planned shape S.

- shape error: mean distance between corresponding points (same s) over
  s in [0, L], metres;
- elastica error: distance between the parameter vectors (k, L~/L, s0/L~)
  after resolving the equivalent parameter sets to the one nearest the
  label: s0 = s0 + n L~ (the phase is compared mod 1) and, where the two
  parameter sets give the same curve (a straight strip: any s0, any L~; the
  mirror image s0 + L~/2 of a straight arc), the nearest representative;
- tangent error: mean |phi^(s) - phi(s)| (wrapped), radians.
The accuracy error is the weighted sum, the weights 1/sigma of each error
(vision.thresholds).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from planning import elastica

STRAIGHT_K = 1e-3   # below this modulus the arc is straight: s0 and L~ carry no shape


@dataclass(frozen=True)
class Errors:
    shape: float
    elastica: float
    tangent: float
    accuracy: float = float("nan")

    def as_dict(self) -> dict:
        return asdict(self)


def _resample(S: np.ndarray, n: int) -> np.ndarray:
    S = np.asarray(S, float)
    if len(S) == n:
        return S
    t0 = np.linspace(0.0, 1.0, len(S))
    t1 = np.linspace(0.0, 1.0, n)
    return np.stack([np.interp(t1, t0, S[:, j]) for j in range(S.shape[1])], axis=1)


def wrap(a):
    return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi


def shape_error(S_hat, S) -> float:
    """Mean point distance; both (n, >=2) sampled at the same s from 0 to L."""
    S = np.asarray(S, float)
    S_hat = _resample(S_hat, len(S))
    return float(np.mean(np.hypot(S_hat[:, 0] - S[:, 0], S_hat[:, 1] - S[:, 1])))


def tangent_error(S_hat, S) -> float:
    S = np.asarray(S, float)
    S_hat = _resample(S_hat, len(S))
    return float(np.mean(np.abs(wrap(S_hat[:, 2] - S[:, 2]))))


def phase_distance(p1, p2) -> float:
    """|p1 - p2| mod 1 folded to [0, 0.5]: s0 and s0 + L~ are one phase."""
    d = (float(p1) - float(p2)) % 1.0
    return min(d, 1.0 - d)


def _same_curve(k, s0a, s0b, Lt, arc, tol) -> bool:
    s = np.linspace(0.0, arc, 25)
    a = elastica.shape(k, s0a, Lt, s)
    b = elastica.shape(k, s0b, Lt, s)
    return float(np.max(np.hypot(a.x - b.x, a.y - b.y))) <= tol


def elastica_error(est: dict, label: dict, L: float, arc_length: float | None = None,
                   tol: float = 1e-4) -> float:
    """|| (k, L~/L, s0/L~)^ - (k, L~/L, s0/L~) || with the equivalences resolved.

    est, label: dicts with k, s0, Ltilde. ``arc_length``: the arc the
    parameters describe (L_f - l); used to test which alternatives draw the
    same curve (default L).
    """
    k1, k2 = float(est["k"]), float(label["k"])
    Lt1, Lt2 = float(est["Ltilde"]), float(label["Ltilde"])
    p1 = float(est["s0"]) / Lt1 if Lt1 > 0 else 0.0
    p2 = float(label["s0"]) / Lt2 if Lt2 > 0 else 0.0
    arc = float(arc_length if arc_length is not None else L)
    if k2 < STRAIGHT_K:
        # a straight label: every L~ and s0 draw it; only the modulus is comparable
        return abs(k1 - k2)
    dp = phase_distance(p1, p2)
    if k1 < STRAIGHT_K or _same_curve(k1, p1 * Lt1, (p1 + 0.5) * Lt1, Lt1, arc, tol):
        dp = min(dp, phase_distance(p1 + 0.5, p2))   # the mirror draws the same curve
    return float(np.sqrt((k1 - k2) ** 2 + ((Lt1 - Lt2) / L) ** 2 + dp ** 2))


def all_errors(S_hat, S, est: dict, label: dict, L: float, weights=None, arc_length=None) -> Errors:
    e_s = shape_error(S_hat, S)
    e_e = elastica_error(est, label, L, arc_length)
    e_t = tangent_error(S_hat, S)
    acc = float("nan")
    if weights is not None:
        w = weights if isinstance(weights, dict) else dict(zip(("shape", "elastica", "tangent"), weights))
        acc = float(w["shape"] * e_s + w["elastica"] * e_e + w["tangent"] * e_t)
    return Errors(shape=e_s, elastica=e_e, tangent=e_t, accuracy=acc)
