"""Offline replay of a session: re-run perception and the closed loop's decisions on the logged frames.

For every frame the live run acted on, the session holds the image exactly as
perception saw it (the logged JPEG/PNG bytes), the planned node it was compared
with and the decision taken. Replay decodes the image, runs ``Perception.process``
again, feeds the same ``ClosedLoop`` (reset where the live run started a new
plan) and lists where the errors or the verdicts differ. With the same models
the replay is exact; a different model hash is reported up front.
"""
from __future__ import annotations

import base64
import math
import time
from dataclasses import dataclass, field

import numpy as np

from cell.closed_loop import ClosedLoop, LoopParams, Verdict, period_fraction
from cell.session import SessionData


@dataclass
class FrameResult:
    t: float
    frame: int
    stage: int | None
    logged_error: float
    replay_error: float
    logged_verdict: str | None
    replay_verdict: str | None
    components: dict = field(default_factory=dict)   # replayed shape / elastica / tangent errors
    # m, the observed centreline the cell's hanging-length watch reads (nan where not logged)
    logged_centreline: float = math.nan
    replay_centreline: float = math.nan

    @property
    def differs(self) -> bool:
        if self.logged_verdict != self.replay_verdict:
            return True
        a, b = self.logged_centreline, self.replay_centreline
        if math.isfinite(a) and not (math.isfinite(b) and abs(a - b) <= 1e-9):
            return True
        a, b = self.logged_error, self.replay_error
        if math.isnan(a) and math.isnan(b):
            return False
        return not (math.isfinite(a) and math.isfinite(b)) or abs(a - b) > 1e-6 * max(1.0, abs(a))


@dataclass
class ReplayResult:
    frames: list[FrameResult]
    transitions: list[dict]
    eps: float
    complete: bool
    problem: str
    model_note: str = ""
    missing_images: int = 0

    @property
    def differences(self) -> list[FrameResult]:
        return [f for f in self.frames if f.differs]

    def recoveries(self, which: str = "logged") -> list[float]:
        """Times of the closed loop's RECOVER verdicts, logged or replayed."""
        key = "logged_verdict" if which == "logged" else "replay_verdict"
        return [f.t for f in self.frames if getattr(f, key) == Verdict.RECOVER.value]

    def recovery_causes(self) -> list[tuple[float, str]]:
        """Every logged entry into RECOVER with its cause: the closed loop's accuracy verdicts, and
        the cell's other watches (no usable estimate for too long, the hanging length in the
        transport), which act on the estimates the replay compares but are not themselves re-run."""
        return [(float(m["t"]), str(m.get("cause", ""))) for m in self.transitions if m.get("dst") == "RECOVER"]


def _f(v) -> float:
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def decode_image(msg: dict):
    import cv2
    buf = np.frombuffer(base64.b64decode(msg["data"]), np.uint8)
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def session_job(data: SessionData):
    from planning.job import job_from_dict
    j = data.provenance.get("job")
    if not isinstance(j, dict):
        raise ValueError("the session has no job in its provenance")
    return job_from_dict({k: v for k, v in j.items() if k in ("name", "dlo", "surface", "plane", "start",
                                                                 "target", "clearance")}, "session job")


def session_loop_params(data: SessionData) -> LoopParams:
    d = data.provenance.get("loop_params")
    if not isinstance(d, dict):
        raise ValueError("the session has no loop_params in its provenance")
    return LoopParams(weights=dict(d["weights"]), eps=float(d["eps"]), n_frames=int(d["n_frames"]),
                      max_age=float(d.get("max_age", 0.2)), min_confidence=float(d.get("min_confidence", 0.5)),
                      elastica_min_k=float(d.get("elastica_min_k", 0.0)),
                      elastica_min_k_stages=tuple(int(s) for s in d.get("elastica_min_k_stages", (2, 3))))


def session_camera(data: SessionData):
    from drivers.camera_model import PinholeCamera
    return PinholeCamera.from_dict(data.provenance["camera_model"], "session camera_model")


def rest_curvatures(data) -> list:
    """[(frame index, kappa0)]: the rest curvature the cell gave perception (LOAD's measured curl,
    CellRun._set_rest_curvature; a wrist turn mirrors it) and the last frame perceived without it:
    a replay perceives the frames after that one with it."""
    return sorted((int(m.get("after_frame", -1)), float(m["kappa0"])) for t, m in data.topic("/cell/events")
                  if m is not None and m.get("kind") == "rest_curvature" and m.get("kappa0") is not None)


def apply_rest_curvature(curls: list, perception, frame_index: int) -> None:
    """Give ``perception`` the rest curvature the cell had set by frame ``frame_index`` (pops ``curls``)."""
    while curls and curls[0][0] < frame_index and hasattr(perception, "set_rest_curvature"):
        perception.set_rest_curvature(curls.pop(0)[1])


def replay(data: SessionData, perception, *, realtime: bool = False, on_frame=None) -> ReplayResult:
    """Re-run perception and the decisions; ``realtime`` paces the frames at their logged timing."""
    from drivers.camera import Frame
    from planning.stages import PlanNode

    import dataclasses
    job0 = session_job(data)
    job = job0
    # LOAD re-plans with the measured hanging length (less its press margin): perception saw
    # that job from then on, and so does the replay
    lengths = sorted((t, float(m["planned_now"])) for t, m in data.topic("/cell/events")
                     if m is not None and m.get("kind") == "length_measured" and m.get("planned_now") is not None)
    curls = rest_curvatures(data)
    from vision.adapt_load import recorded
    adapted = recorded(data)
    params = session_loop_params(data)
    loop = ClosedLoop(params)
    images = {}
    for t, m in data.topic("/camera/image"):
        if m is not None:
            images[round(t, 6)] = m
    errors_by_frame = {}
    for t, m in data.topic("/vision/errors"):
        if m is not None:
            errors_by_frame[(round(t, 6), m.get("frame"))] = m
    out: list[FrameResult] = []
    missing = 0
    gen = None
    wall0, t0 = time.monotonic(), None
    for t, est in data.topic("/vision/estimate"):
        if est is None or est.get("planned_node") is None:
            continue
        logged = errors_by_frame.get((round(t, 6), est.get("frame")), {})
        verdict = logged.get("verdict")
        img_msg = images.get(round(t, 6))
        if img_msg is None:
            missing += 1
            continue
        if realtime:
            t0 = t if t0 is None else t0
            delay = (t - t0) - (time.monotonic() - wall0)
            if delay > 0:
                time.sleep(delay)
        while adapted and adapted[0][0] <= t and hasattr(perception, "set_appearance"):
            perception.set_appearance(adapted.pop(0)[1])     # the appearance LOAD installed, when it did
        apply_rest_curvature(curls, perception, int(est.get("frame", -1)))
        while lengths and lengths[0][0] < t:      # LOAD perceives its frames, then re-plans
            Lf = lengths.pop(0)[1]
            job = dataclasses.replace(job0, dlo=dataclasses.replace(job0.dlo, length=Lf + job0.dlo.grasp_length))
        node = PlanNode.from_json(est["planned_node"])
        frame = Frame(image=decode_image(img_msg), t=t, index=int(est.get("frame", -1)))
        e = perception.process(frame, node, job)
        rv = None
        re = math.nan
        if verdict is not None:   # the live run acted on this frame: so does the replay
            g = logged.get("plan_generation", est.get("plan_generation"))
            if g != gen:
                loop.reset()
                gen = g
            now = _f(logged.get("decided_at"))
            d = loop.update(now if math.isfinite(now) else t, t, dict(e.errors or {}), e.confidence, e.reason,
                            planned_k=float(node.k), planned_stage=int(node.stage),
                            planned_q=period_fraction(node))
            rv, re = d.verdict.value, d.error
        fr = FrameResult(t=t, frame=int(est.get("frame", -1)), stage=logged.get("stage"),
                         logged_error=_f(logged.get("weighted")), replay_error=_f(re), logged_verdict=verdict,
                         replay_verdict=rv, components={k: _f((e.errors or {}).get(k))
                                                        for k in ("shape", "elastica", "tangent")},
                         logged_centreline=_f(est.get("centreline_length")),
                         replay_centreline=_f(getattr(e, "centreline_length", None)))
        out.append(fr)
        if on_frame is not None:
            on_frame(fr)
    transitions = [m for _, m in data.topic("/cell/events") if m and m.get("kind") == "transition"]
    return ReplayResult(frames=out, transitions=transitions, eps=params.eps, complete=data.complete,
                        problem=data.problem, missing_images=missing)


# ------------------------------------------------------------------------------ report
def stage_bands(transitions: list[dict], t_end: float) -> list[tuple[float, float, str]]:
    bands = []
    for i, tr in enumerate(transitions):
        t1 = transitions[i + 1]["t"] if i + 1 < len(transitions) else t_end
        bands.append((float(tr["t"]), float(t1), tr["dst"]))
    return bands


BAND_COLORS = {"TRANSPORT": "#dde8f7", "TIP_ROLL": "#f7eedd", "LAY": "#e2f3e0", "RECOVER": "#f6d5d5",
               "RELEASE": "#eeeeee", "RETREAT": "#f4f4f4", "HOME": "#f8f8ff", "LOAD": "#fafae6"}


def write_report(res: ReplayResult, out_dir, session_name: str) -> dict:
    """summary.json, summary.md, errors.png (traces with eps, stage bands, recoveries), boxplots.png."""
    import json
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fr = res.frames
    t = np.array([f.t for f in fr]) if fr else np.zeros(0)
    t_end = float(max([t.max() if t.size else 0.0] + [float(x["t"]) for x in res.transitions] or [0.0]))
    fig, axes = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    for ax in axes:
        for a, b, name in stage_bands(res.transitions, t_end):
            if name in BAND_COLORS:
                ax.axvspan(a, b, color=BAND_COLORS[name], lw=0)
    ax = axes[0]
    ax.plot(t, [f.logged_error for f in fr], ".-", ms=3, lw=0.8, label="logged weighted error")
    ax.plot(t, [f.replay_error for f in fr], "x", ms=3, label="replayed")
    ax.axhline(res.eps, color="r", ls="--", lw=1, label=f"eps = {res.eps:.3g}")
    for tr in res.recoveries("logged"):
        ax.axvline(tr, color="r", lw=1.5, alpha=0.6)
    ax.set_ylabel("accuracy error")
    ax.set_yscale("symlog", linthresh=max(res.eps, 1e-3))
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{session_name}: accuracy error per frame (bands: stages; red lines: recoveries)")
    ax = axes[1]
    for key, lab in (("shape", "shape error (m) x1000"), ("tangent", "tangent error (rad)")):
        v = np.array([f.components.get(key, math.nan) for f in fr])
        ax.plot(t, v * (1000 if key == "shape" else 1), lw=0.8, label=lab)
    ax.set_xlabel("t (s, cell clock)")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(10, 3.6))
    for ax, (key, unit) in zip(axes, (("shape", "m"), ("elastica", ""), ("tangent", "rad"))):
        v = np.array([f.components.get(key, math.nan) for f in fr])
        v = v[np.isfinite(v)]
        ax.boxplot([v] if v.size else [[0.0]], showmeans=True)
        ax.set_title(f"{key} error" + (f" ({unit})" if unit else ""))
        ax.set_xticks([])
        if v.size:
            ax.text(0.02, 0.98, f"{v.mean():.4g} +/- {v.std():.4g}\nmedian {np.median(v):.4g}",
                    transform=ax.transAxes, va="top", fontsize=8)
    fig.suptitle("error distributions over the replayed frames (the paper's box plots)")
    fig.tight_layout()
    fig.savefig(out / "boxplots.png", dpi=110)
    plt.close(fig)

    diffs = res.differences
    summary = {
        "session": session_name, "complete": res.complete, "problem": res.problem, "eps": res.eps,
        "frames": len(fr), "acted_frames": sum(1 for f in fr if f.logged_verdict is not None),
        "missing_images": res.missing_images, "differences": len(diffs),
        "recoveries_logged": res.recoveries("logged"), "recoveries_replayed": res.recoveries("replay"),
        "max_error_difference": float(max((abs(f.logged_error - f.replay_error) for f in fr
                                           if math.isfinite(f.logged_error) and math.isfinite(f.replay_error)),
                                          default=0.0)),
        "first_differences": [{"t": f.t, "frame": f.frame, "logged": [f.logged_verdict, f.logged_error],
                               "replay": [f.replay_verdict, f.replay_error]} for f in diffs[:20]],
        "transitions": res.transitions,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    md = [f"# Replay of {session_name}", "",
          f"- file complete: {res.complete}" + (f" ({res.problem})" if res.problem else ""),
          f"- frames replayed: {summary['frames']} ({summary['acted_frames']} acted on), "
          f"images missing: {res.missing_images}",
          f"- decisions that differ: {len(diffs)}; max |error difference| {summary['max_error_difference']:.3g}",
          f"- recoveries logged at {[round(x, 2) for x in summary['recoveries_logged']]}, "
          f"replayed at {[round(x, 2) for x in summary['recoveries_replayed']]}",
          "", "## Transitions", ""]
    md += [f"- {float(x['t']):.3f} s  {x['src']} -> {x['dst']} on {x['event']}: {x['cause']}" for x in res.transitions]
    md += ["", "![errors](errors.png)", "", "![box plots](boxplots.png)", ""]
    (out / "summary.md").write_text("\n".join(md))
    return summary
