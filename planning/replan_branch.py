"""Which bow the strip took at the touch, and the same stage II node on the other branch.

The first stage II nodes are a nearly straight column pressed on its end: for those gripper poses
the strip can bow either way (DESIGN §5, the touch is a pitchfork). A planned node fixes one bow
(s0 = L~/4 rolling right, 3 L~/4 rolling left); the mirror image about the vertical through the
tip is the other equilibrium for (nearly) the same gripper pose: the same k and L~, the inflection
phase moved by half a period (s0 + L~/2) and the tip tangent mirrored (phi0 -> pi - phi0).

The re-planner's ObservedState carries (phi0, k, L~) and no phase, so an observed strip on the
other branch re-plans as if it held the planned bow. The cell therefore judges the bow itself
(``bow`` on the observed shape against ``planned_bow_sign`` of the plan) and, on the other branch,
does not re-plan from it as if it were on the planned one.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

# m: a bow below this is a straight column (the pitchfork's own point): it has no side
MIN_BOW = 0.003


def bow(shape) -> float:
    """Signed bow (m) of a free-part shape (tip first, rows x, y[, phi] in the plane): the distance
    of the point farthest from the tip-gripper chord, positive to the left of the chord's direction
    (counter-clockwise from it). NaN for a shape without two distinct ends."""
    p = np.asarray(shape, dtype=float)
    if p.ndim != 2 or len(p) < 3 or not np.all(np.isfinite(p[:, :2])):
        return math.nan
    a, b = p[0, :2], p[-1, :2]
    d = b - a
    n = float(np.hypot(*d))
    if n < 1e-9:
        return math.nan
    rel = p[:, :2] - a
    dist = (d[0] * rel[:, 1] - d[1] * rel[:, 0]) / n       # cross product: + on the left
    i = int(np.argmax(np.abs(dist)))
    return float(dist[i])


def planned_bow_sign(nodes, min_bow: float = MIN_BOW) -> float:
    """The side the plan bows the strip to at the touch: the sign of the bow of its first stage II
    node (or stage III, without stage II) that bows by more than ``min_bow``; 0 if none does."""
    for n in nodes:
        if int(n.stage) in (2, 3):
            b = bow(n.shape)
            if math.isfinite(b) and abs(b) > min_bow:
                return math.copysign(1.0, b)
    return 0.0


def on_other_branch(shape, planned_sign: float, min_bow: float = MIN_BOW) -> bool:
    """The observed shape bows by more than ``min_bow`` to the side opposite the plan's."""
    b = bow(shape)
    return bool(planned_sign != 0.0 and math.isfinite(b) and abs(b) > min_bow
                and math.copysign(1.0, b) != planned_sign)


def other_branch_node(node):
    """A stage II node's mirror image about the vertical through its tip: the other bow's
    equilibrium (k and L~ kept, s0 + L~/2, phi0 -> pi - phi0, the shape mirrored). The gripper
    pose stays the planned one: it is where the arm holds the strip (perception anchors the
    fingers' end of the fit there), and at the first stage II nodes the column is within a few
    millimetres of vertical, so the mirror's own gripper is that close to it."""
    if int(node.stage) != 2:
        raise ValueError(f"other_branch_node: stage II nodes only, got stage {node.stage}")
    x_tip = float(node.base[0])
    shp = np.asarray(node.shape, dtype=float).copy()
    shp[:, 0] = 2.0 * x_tip - shp[:, 0]
    shp[:, 2] = math.pi - shp[:, 2]
    Lt = float(node.Ltilde)
    base = [x_tip, float(node.base[1]), math.pi - float(node.base[2])]
    return dataclasses.replace(node, s0=(float(node.s0) + 0.5 * Lt) % Lt, base=base,
                               psi=math.pi - float(node.psi), shape=shp, gripper=list(node.gripper),
                               q=None if node.q is None else list(node.q))
