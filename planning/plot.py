"""Plan picture: planned strip frames coloured by stage, start and target lines, gripper path.

Like the paper's "Five DLO frames sampled during placement": everything in the
placement plane (x along the tray, y up). Matplotlib's Agg backend, its bundled
DejaVu font only: nothing is fetched.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from planning.plan import Plan

STAGE_COLOURS = {1: "#1f77b4", 2: "#ff7f0e", 3: "#2ca02c"}
STAGE_NAMES = {1: "I transport", 2: "II tip rolling", 3: "III rolling placement"}


def _frames_to_draw(plan: Plan, per_stage: int) -> list[int]:
    idx = []
    for st in (1, 2, 3):
        ii = [i for i, n in enumerate(plan.nodes) if n.stage == st]
        if ii:
            pick = np.unique(np.linspace(0, len(ii) - 1, min(per_stage, len(ii))).round().astype(int))
            idx += [ii[j] for j in pick]
    return idx


def plot_plan(plan: Plan, path: str | Path, per_stage: int = 5, title: str | None = None) -> Path:
    """Write the plan picture (PNG) and return its path."""
    job = plan.job
    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=110)
    h = job.surface.height
    xs = np.concatenate([np.asarray(n.shape)[:, 0] for n in plan.nodes])
    lo, hi = float(xs.min()), float(xs.max())
    pad = 0.1 * max(hi - lo, job.dlo.length)
    ax.axhline(h, color="0.3", lw=2, label="tray surface")
    tip = plan.nodes[-1].base
    ax.axvline(tip[0], color="tab:red", ls="--", lw=1, label="target (tip touch)")
    first = plan.nodes[0]
    ax.axvline(first.gripper[0], color="tab:purple", ls=":", lw=1, label="start (hanging strip)")
    drawn = set()
    for i in _frames_to_draw(plan, per_stage):
        n = plan.nodes[i]
        sh = np.asarray(n.shape)
        lab = STAGE_NAMES[n.stage] if n.stage not in drawn else None
        drawn.add(n.stage)
        ax.plot(sh[:, 0], sh[:, 1], color=STAGE_COLOURS[n.stage], lw=2.5, alpha=0.85, label=lab)
        ax.plot(sh[-1, 0], sh[-1, 1], "s", color=STAGE_COLOURS[n.stage], ms=4)
    g = np.array([n.gripper for n in plan.nodes])
    ax.plot(g[:, 0], g[:, 1], color="k", lw=1, alpha=0.7, label="gripper path")
    ax.plot([lo - pad, hi + pad], [h, h], alpha=0.0)      # keep the whole tray line in view
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x along the placement plane [m]")
    ax.set_ylabel("height above the plane origin [m]")
    t = plan.meta.get("planning_time_s")
    ax.set_title(title or f"{job.name}: {job.dlo.name}, {plan.direction}ward, {len(plan.nodes)} nodes"
                 + (f", planned in {t:.2f} s" if t is not None else ""))
    ax.legend(loc="upper left", fontsize=8, framealpha=0.8)
    ax.grid(alpha=0.3)
    out = Path(path)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
