"""How far stage III can lay the strip before the fingers open (issue 13 item 3).

With the fingers closed and the tip pinned, every quasi-static state of the strip is a stage III
configuration (l, k, L~): a flat part [0, l] and an elastica from a lift-off inflection (the laid
part carries no moment, so the curvature is zero where it leaves the tray). The gripper pose --
its height, its tilt, any wrist roll that keeps the grasp -- follows from (l, k, L~), so "a lower
tilt" or "a wrist motion as the fingers lower" are points of this set, not moves outside it. The
most the closed fingers can lay is therefore the largest l at which some (k, L~) passes every
constraint with the fingers in the goal band: ``ceiling`` finds it on a dense (k, L~) grid, and
``binding`` names the constraints that stop the next step (the ones that, dropped alone, admit a
configuration there).

Why tilting does not help (measured on the bundled jobs, see tests/test_planner.py): the finger
pads reach b = thickness / 2 + finger_width across the strip on the jaw axis, which lies in the
placement plane, so a tool leaning by an angle a from vertical (either way) lowers one pad by
b sin(a) below the exit point (finger_width 22 mm, thickness 6 mm: 4 mm at 10 deg, 12 mm at 30). With the lowest pad
held at the clearance the exit rises by as much, and the strip, which must still rise to it from
an inflection, leaves more of itself in the air than with the fingers vertical.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planning import constraints as C
from planning import stages as S

K_GRID = np.arange(0.30, 0.95, 0.005)          # beyond 0.95 c_PC collapses (DESIGN §4)
LT_RATIO = np.geomspace(0.04, 3.0, 200)       # x L_f


@dataclass(frozen=True)
class Reach:
    laid_m: float                # largest l with a valid configuration in the band (0: none)
    laid_fraction: float         # of the free length L_f
    k: float
    Lt: float
    finger_height_m: float
    gripper_phi: float           # rad: the strip's tangent at the fingers (pi/2: tool vertical)
    blocked_at_m: float          # the first l tried past laid_m
    binding: tuple               # constraint names that, dropped alone, admit a configuration there


def _evaluate(setup: S.Setup, tol: C.Tolerances, tcp_offset: float, band: float, l: float,
              k: np.ndarray, Lt: np.ndarray):
    b = S.stage3(setup, np.full(k.shape, l), k, Lt)
    masks: dict = {}
    code, low = C.batch_codes(setup, b, tol, tcp_offset, with_fingers=True, masks=masks)
    masks["finger band"] = low > band
    ok = (code == C.OK) & ~masks["finger band"]
    return ok, low, b.gripper[:, 2], masks


def binding(masks: dict) -> tuple:
    """Constraints that, each dropped alone, leave some configuration valid (sorted by how many)."""
    out = []
    for name, m in masks.items():
        others = np.zeros_like(m)
        for n2, m2 in masks.items():
            if n2 != name:
                others |= m2
        free = int(np.count_nonzero(m & ~others))
        if free:
            out.append((free, name))
    return tuple(name for _, name in sorted(out, reverse=True))


def ceiling(setup: S.Setup, tol: C.Tolerances, tcp_offset: float, band: float,
            step: float = 0.005, start: float = 0.0, ks=K_GRID, Lt_ratio=LT_RATIO) -> Reach:
    """The most-rolled closed-finger state with the fingers at most ``band`` above the tray: l from
    ``start`` in steps of ``step`` x L_f until a level has no valid (k, L~) on the grid."""
    L_f = setup.L_f
    K, R = np.meshgrid(np.asarray(ks, dtype=float), np.asarray(Lt_ratio, dtype=float) * L_f)
    k, Lt = K.ravel(), R.ravel()
    best = Reach(0.0, 0.0, float("nan"), float("nan"), float("nan"), float("nan"), 0.0, ())
    l = start
    while l < L_f - 1e-6:
        ok, low, phi, masks = _evaluate(setup, tol, tcp_offset, band, l, k, Lt)
        if not ok.any():
            return Reach(best.laid_m, best.laid_fraction, best.k, best.Lt, best.finger_height_m,
                         best.gripper_phi, l, binding(masks))
        j = int(np.flatnonzero(ok)[np.argmin(low[ok])])
        best = Reach(l, l / L_f, float(k[j]), float(Lt[j]), float(low[j]), float(phi[j]), l, ())
        l += step * L_f
    return best
