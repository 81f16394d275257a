"""The laid strip judged against the job's target after the fingers open (issue 13 item 4).

A placement that ends DONE with the tip off the target must say so: the cell looks at the strip
at rest after the retreat, and the median of the tips it sees against the job's target decides.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TIP_TOLERANCE = 0.005   # m: the simulated strip's success criterion (cell/world.py placement_report)


@dataclass(frozen=True)
class LaidCheck:
    seen: int                 # usable frames
    tip_x: float              # m, median observed tip along the plane's x (nan: none seen)
    error: float              # m, signed tip_x - target (nan: none seen)
    ok: bool | None           # None: not verified (no usable frame)
    reason: str

    def to_json(self) -> dict:
        return {"seen": self.seen, "tip_x": self.tip_x, "error": self.error, "ok": self.ok, "reason": self.reason}


def laid_check(tip_xs, target_x: float, tol: float = TIP_TOLERANCE) -> LaidCheck:
    xs = np.asarray([x for x in tip_xs if x is not None and math.isfinite(x)], dtype=float)
    if len(xs) == 0:
        return LaidCheck(0, math.nan, math.nan, None, "laid tip not verified: no usable frame of the strip at rest")
    tip = float(np.median(xs))
    err = tip - float(target_x)
    if abs(err) > tol:
        return LaidCheck(len(xs), tip, err, False,
                         f"laid tip {err * 1e3:+.1f} mm from the target (tolerance {tol * 1e3:.1f} mm, "
                         f"{len(xs)} frame(s) at rest)")
    return LaidCheck(len(xs), tip, err, True, f"laid tip {err * 1e3:+.1f} mm from the target")
