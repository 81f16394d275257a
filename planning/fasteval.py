"""Per-k tables of the unit-period elastica for fast batched shape evaluation.

An inflectional elastica with its tip at an inflection scales with its period:
(x, y)(s; k, L~) = L~ (x, y)(s / L~; k, 1), phi(s; k, L~) = phi(s / L~; k, 1). So
one table per (k, direction) of the tip-local shape (tip at the origin,
phi(0) = 0) over w = s / L~ in [0, W_MAX] gives every stage II/III shape by a
gather, a linear interpolation, a scale and a rotation: a few hundred ns per point
instead of the closed form's elliptic functions.

Rows are indexed by ik with k = ik * K_STEP (the planner's grid, ik >= 1).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from planning import elastica
from planning.stability import K_MAX, K_STEP
from planning.stability import _table as _cpc_table

W_MAX = 1.0        # stability needs s / L~ < c_PC(k) < 0.958
N_W = 1025         # linear interpolation error ~ 2e-6 L~ at k = 0.9
N_SI = 129         # polyline resolution of the self-intersection scan (ratio rounded down by < 1/128)


@dataclass(frozen=True)
class KTable:
    ks: np.ndarray          # (nk,) k per row; row i has k = (i + 1) K_STEP
    x: np.ndarray           # (nk, N_W) tip-local unit-period coordinates
    y: np.ndarray
    phi: np.ndarray
    kappa: np.ndarray       # curvature * L~
    c_pc: np.ndarray        # (nk,) stability ratio
    si_ratio: np.ndarray    # (nk,) s / L~ of the first self-crossing (inf when none below W_MAX)
    dw: float
    xyphi: np.ndarray = None  # (nk, N_W, 3) the same three columns interleaved: one gather per lookup
    kappa_max: np.ndarray = None  # (nk, N_W) max |kappa| L~ over [0, w]: the bend-radius check is one gather

    def max_curvature(self, k, ratio) -> np.ndarray:
        """Upper bound of max |kappa| L~ over w in [0, ratio] for any k between grid rows: the
        next sample at or beyond ``ratio`` and the larger of the two enclosing rows (the prefix
        maximum grows with w by construction, and with k since kappa_max = 8 k K(k) / L~)."""
        kf = np.clip(np.asarray(k, dtype=float) / K_STEP - 1.0, 0.0, len(self.ks) - 1.0)
        lo = np.floor(kf + 1e-9).astype(int)
        hi = np.minimum(np.ceil(kf - 1e-9).astype(int), len(self.ks) - 1)
        j = np.clip(np.ceil(np.asarray(ratio, dtype=float) / self.dw).astype(int), 0, N_W - 1)
        return np.maximum(self.kappa_max[lo, j], self.kappa_max[np.maximum(hi, lo), j])

    def row(self, k) -> np.ndarray:
        """Row index of grid values k (rounded to the grid)."""
        return np.clip(np.rint(np.asarray(k) / K_STEP).astype(int) - 1, 0, len(self.ks) - 1)

    def sample(self, rows, ratio, n: int = 101):
        """Tip-local unit-period (x, y, phi) at w = ratio * i / (n - 1): arrays (N, n)."""
        rows = np.asarray(rows)
        w = np.asarray(ratio, dtype=float)[:, None] * np.linspace(0.0, 1.0, n)[None, :]
        f = np.clip(w / self.dw, 0.0, N_W - 1 - 1e-9)
        j = f.astype(int)
        t = f - j
        r = rows[:, None]

        def lerp(a):
            return a[r, j] * (1.0 - t) + a[r, j + 1] * t

        return lerp(self.x), lerp(self.y), lerp(self.phi)


def _polyline_first_crossing(x: np.ndarray, y: np.ndarray) -> int | None:
    """Index of the first segment that crosses an earlier non-adjacent one, else None."""
    p = np.stack([x, y], axis=-1)
    a, b = p[:-1], p[1:]
    n = len(a)
    i, j = np.triu_indices(n, k=2)
    d1 = b[i] - a[i]
    d2 = b[j] - a[j]
    r = a[j] - a[i]
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    ok = np.abs(cross) > 1e-15
    t = np.where(ok, (r[:, 0] * d2[:, 1] - r[:, 1] * d2[:, 0]) / np.where(ok, cross, 1.0), -1.0)
    u = np.where(ok, (r[:, 0] * d1[:, 1] - r[:, 1] * d1[:, 0]) / np.where(ok, cross, 1.0), -1.0)
    hit = ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    if not hit.any():
        return None
    return int(j[hit].min())


def first_self_crossing(k: float, direction: str = "right", w_max: float = W_MAX) -> float:
    """s / L~ where the arc from an inflection tip first crosses itself (inf if not before w_max).

    Below k = sin(pi/4) the tangent stays inside an open half-plane (|theta| <= 2 asin k
    < pi/2 around the axis), so the arc is monotone along the axis and cannot cross.
    """
    if k < np.sin(np.pi / 4):
        return float("inf")
    w = np.linspace(0.0, w_max, N_SI)
    sh = elastica.shape(k, elastica.inflection_phase(1.0, direction), 1.0, w)
    # no crossing before the tangent has swept pi (the same half-plane argument along the arc)
    spread = np.maximum.accumulate(sh.phi) - np.minimum.accumulate(sh.phi)
    if spread[-1] < np.pi:
        return float("inf")
    j = _polyline_first_crossing(sh.x, sh.y)
    return float("inf") if j is None else float(w[j])


@lru_cache(maxsize=4)
def table(direction: str) -> KTable:
    """The per-k table for a rolling direction (once per process; kept on disk between processes
    by planning.tablecache: a fresh ``dlo-cell plan`` loads it instead of ~1 s of elliptic functions)."""
    from planning import tablecache
    ks, cpc = _cpc_table(K_STEP, K_MAX)
    w = np.linspace(0.0, W_MAX, N_W)

    def build():
        sh = elastica.shape(ks[:, None], elastica.inflection_phase(1.0, direction), 1.0, w[None, :])
        si = np.array([first_self_crossing(float(k), direction) for k in ks])
        return {"x": sh.x, "y": sh.y, "phi": sh.phi, "kappa": sh.kappa, "si": si}
    t = tablecache.load_or_build(f"ktable-{direction}", (K_STEP, K_MAX, W_MAX, N_W, N_SI), build)
    x, y, phi, kappa = (np.ascontiguousarray(t[n]) for n in ("x", "y", "phi", "kappa"))
    return KTable(ks=ks, x=x, y=y, phi=phi, kappa=kappa, c_pc=cpc, si_ratio=t["si"], dw=w[1] - w[0],
                  xyphi=np.ascontiguousarray(np.stack([x, y, phi], axis=-1)),
                  kappa_max=np.maximum.accumulate(np.abs(kappa), axis=1))
