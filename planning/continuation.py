"""Quasi-static continuation check of a plan's stage II: does a real strip take the planned bow?

The first stage II nodes press a nearly straight column on its end; for those gripper poses
both bows are stable and the strip's natural curl (and any imperfection) decides which one it
takes (DESIGN §5: the touch is a pitchfork). The planner's closed form cannot see that, so a
plan is checked here against the simulated rod (``drivers.sim.strip.SimStrip``, gravity on):
the strip hangs from the transport's last pose, is lowered onto the touch and stepped from
each node's shape to the next node's gripper pose (``substeps`` straight sub-moves, as the cell
streams them), and after every stage II node its shape is compared with the planned one at the
same fraction of the free length. A case holds when the largest deviation stays within ``tol``
and the tip does not slide. The plan is guaranteed its bow only when every case holds:

- the rest curvature at +bound and at -bound (``curls``), or, where the cell mirrors the strip
  to agree with the plan (cell/curl.py), the agreeing sign only, from the bound down to what
  LOAD can resolve;
- a nearly straight strip: curl 0 with a small initial bow of either sign, and the smallest
  curl LOAD cannot resolve, of either sign.

A strip straighter than LOAD resolves takes the bow its own imperfection favours: no gripper
path at the touch was found that beats an opposing 0.25-2 mm bow quasi-statically (tilts, clamp
turns, sideways steps, drags, a low-load pre-bend; bench/touch_bow.py), because with the tip stuck
the strip's fixed imperfection acts from the first contact while any imposed asymmetry grows with
the press. The choice is deterministic, though, and the touch amplifies it (a 0.25 mm bow is a
visible 8 mm bow 1 mm into the press), so the cell uses the touch as its curl sensor: a strip seen
on the other bow at the touch is lifted, touched again, and if it picks that bow again (its own
choice, not a push) the wrist turns by pi, which mirrors its imperfection (cell/runtime.py
``_unpress``). ``turn=True`` checks exactly that: a case that bows the other way before its tip
slides is followed again mirrored, and the plan guarantees its bow when that keeps it
(``CaseResult.guaranteed``).

``require`` raises ``PlanningError`` naming the case that fails. The check costs one rod run
per case (tens of ms each; ``ContinuationReport.seconds``): it is run after ``Planner.plan()``,
never inside the search.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

TOL_L = 0.05         # of the length: the strip "lands on the planned shape" (a wrong bow is off by 0.1-0.7 L)
SLIDE_TOL = 0.001    # m: the paper's non-slip condition while rolling
BOW_VISIBLE = 0.002  # m: a planned shape bowed this far from its chord has chosen its side


@dataclass(frozen=True)
class Case:
    """One strip the plan must survive: its natural curl and imperfection (in the placement plane)."""

    label: str
    rest_curvature: float = 0.0      # rad over the length (ModelError.rest_curvature)
    initial_bow: float = 0.0         # m (ModelError.initial_bow)


@dataclass(frozen=True)
class CaseResult:
    case: Case
    errors: list          # m: shape deviation after each stage II node
    slide: float          # m: the largest slide of a contact point while held, through stage II
    worst_node: int       # plan index of the largest deviation
    seconds: float
    tol: float = 0.01
    wrong_bow: int = -1   # plan index of the first stage II node where the strip bowed the other way (-1: none)
    touch_offset: float = 0.0   # m: where the tip touched down, along the plane's x, less the planned touch
    after_turn: CaseResult | None = None   # the same strip through the turned tool (turn=True, wrong bow only)
    # m: the slide up to the node where it bowed the other way (where the cell sees it and lifts;
    # nan: as ``slide``). Without fail_fast ``slide`` goes on to the end of the plan
    slide_to_wrong: float = math.nan

    @property
    def max_error(self) -> float:
        return float(max(self.errors)) if self.errors else math.nan

    @property
    def branch_ok(self) -> bool:
        """The strip took the planned bow at every stage II node and its tip did not slide."""
        return bool(self.errors) and self.wrong_bow < 0 and self.slide <= SLIDE_TOL

    @property
    def slide_seen(self) -> float:
        """m: the slide the cell lets happen: up to the wrong bow where there is one."""
        return self.slide if self.wrong_bow < 0 or not math.isfinite(self.slide_to_wrong) else self.slide_to_wrong

    @property
    def turn_ok(self) -> bool:
        """It took the other bow before its tip slid (the cell sees it, lifts it and turns the wrist)
        and, mirrored, it keeps the planned bow."""
        return (self.wrong_bow >= 0 and self.slide_seen <= SLIDE_TOL and self.after_turn is not None
                and self.after_turn.branch_ok)

    @property
    def guaranteed(self) -> bool:
        """The planned bow is the outcome: at once, or after the cell's turn of the wrist."""
        return self.branch_ok or self.turn_ok

    @property
    def shape_ok(self) -> bool:
        return bool(self.errors) and self.max_error <= self.tol

    @property
    def ok(self) -> bool:
        return self.branch_ok and self.shape_ok

    def to_json(self) -> dict:
        return {"label": self.case.label, "rest_curvature": self.case.rest_curvature,
                "initial_bow": self.case.initial_bow, "max_error": self.max_error, "slide": self.slide,
                "worst_node": self.worst_node, "wrong_bow": self.wrong_bow, "touch_offset": self.touch_offset,
                "branch_ok": self.branch_ok, "ok": self.ok, "seconds": self.seconds,
                "guaranteed": self.guaranteed, "slide_to_wrong": self.slide_seen,
                "after_turn": None if self.after_turn is None else self.after_turn.to_json()}


@dataclass(frozen=True)
class ContinuationReport:
    results: list = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.results)

    @property
    def branch_ok(self) -> bool:
        return all(r.branch_ok for r in self.results)

    @property
    def guaranteed(self) -> bool:
        return all(r.guaranteed for r in self.results)

    @property
    def failed(self) -> list:
        return [r for r in self.results if not r.ok]

    def summary(self) -> str:
        def one(r):
            if r.turn_ok:        # the figures of the turned strip, the one the cell goes on with
                a = r.after_turn
                return (f"{r.case.label}: the other bow at node {r.wrong_bow} (slide {r.slide_seen * 1e3:.1f} mm), "
                        f"turned {a.max_error * 1e3:.1f} mm, slide {a.slide * 1e3:.1f} mm")
            return (f"{r.case.label}: {r.max_error * 1e3:.1f} mm, slide {r.slide * 1e3:.1f} mm"
                    f"{'' if r.branch_ok else ' (wrong bow)'}")
        return "; ".join(one(r) for r in self.results)

    def to_json(self) -> dict:
        return {"ok": self.ok, "branch_ok": self.branch_ok, "guaranteed": self.guaranteed, "seconds": self.seconds,
                "cases": [r.to_json() for r in self.results]}


def bow_of(shape_xy) -> float:
    """Signed largest deviation (m) of a shape (tip first) from its tip-to-gripper chord: > 0 to
    the chord's left (what a clockwise natural curl bows to), < 0 to its right."""
    sh = np.asarray(shape_xy, dtype=float)
    a, b = sh[0, :2], sh[-1, :2]
    c = b - a
    dev = (c[0] * (sh[:, 1] - a[1]) - c[1] * (sh[:, 0] - a[0])) / max(float(np.hypot(*c)), 1e-12)
    return float(dev[np.argmax(np.abs(dev))])


def planned_bow(plan) -> int:
    """+1 / -1: the sign of the natural curl that agrees with the plan's stage II bow (0: no stage
    II). A strip whose natural curl is positive (counter-clockwise from the tip, ModelError) bows to
    the right of its tip-to-gripper chord when pressed; the planned bow is read from the first
    stage II shapes that bow visibly (the signed deviation of the shape from that chord)."""
    for n in plan.nodes:
        if n.stage != 2:
            continue
        d = bow_of(n.shape)
        if abs(d) > BOW_VISIBLE:
            return -1 if d > 0.0 else 1            # bowed to the chord's left (d > 0): a clockwise curl
    return 0


def default_cases(bound: float = 0.3, resolution: float = 0.03, bow: float = 0.001, agree: int = 0) -> list[Case]:
    """The strips a plan must survive. ``agree`` = 0: both curl signs up to ``bound``; +1/-1: the
    cell mirrors the strip so that a resolved curl has that sign, so the other sign is checked only
    below ``resolution`` (what LOAD cannot tell from straight), there also with an initial bow
    against the curl (an initial bow > 0 bows like a curl < 0)."""
    cases = []
    for sign in (1, -1):
        if agree == 0 or sign == agree:
            cases.append(Case(f"curl {sign * bound:+.2f}", sign * bound))
            if agree:
                cases.append(Case(f"curl {sign * resolution:+.2f}", sign * resolution))
        else:
            cases.append(Case(f"curl {sign * resolution:+.2f}", sign * resolution))
    if agree:
        cases.append(Case(f"curl {agree * resolution:+.2f}, bow {agree * bow * 1e3:+.1f} mm",
                          agree * resolution, agree * bow))
    cases += [Case(f"straight, bow {bow * 1e3:+.1f} mm", 0.0, bow),
              Case(f"straight, bow {-bow * 1e3:+.1f} mm", 0.0, -bow)]
    return cases


def _compare(strip, node) -> tuple[float, float]:
    """(absolute, about the tip): the largest distance between the strip's free part and the planned
    shape at the same arclength fraction (the planned strip may be a press margin shorter)."""
    sh = np.asarray(node.shape, dtype=float)
    u_plan = np.linspace(0.0, 1.0, len(sh))
    p = strip.shape()
    u = np.asarray(strip.s, dtype=float) / float(strip.Lf)
    px, py = np.interp(u, u_plan, sh[:, 0]), np.interp(u, u_plan, sh[:, 1])
    absolute = float(np.max(np.hypot(p[:, 0] - px, p[:, 1] - py)))
    # the shape about its tip: a curled strip touches down where its hanging tip was, off the
    # gripper's vertical (a touch-point offset, reported apart), and then follows from there
    dx, dy = p[0, 0] - px[0], p[0, 1] - py[0]
    return absolute, float(np.max(np.hypot(p[:, 0] - px - dx, p[:, 1] - py - dy)))


def follow_case(job, plan, case: Case, *, substeps: int = 4, gravity_scale: float = 1.0,
                engine: str = "rod", true_job=None, n_segments: int = 40, stage3: bool = False,
                tol: float | None = None, fail_fast: bool = False) -> CaseResult:
    """Drive the plan's gripper poses into a strip with ``case``'s curl and report how far it lands
    from each planned stage II shape (stage III too when ``stage3``). ``true_job``: the strip's own
    job (LOAD's planned job is a press margin shorter)."""
    from drivers.sim.engine import make_strip
    from drivers.sim.model_error import ModelError
    t0 = time.perf_counter()
    true_job = job if true_job is None else true_job
    tol = TOL_L * job.dlo.length if tol is None else float(tol)
    me = ModelError(gravity_scale=gravity_scale, rest_curvature=case.rest_curvature, initial_bow=case.initial_bow)
    strip = make_strip(engine, true_job.dlo, true_job.surface, me, n_segments)
    touch = [n for n in plan.nodes if n.stage == 1]
    later = [(i, n) for i, n in enumerate(plan.nodes) if n.stage >= 2 and (stage3 or n.stage == 2)]
    if not later:
        return CaseResult(case, [], 0.0, -1, time.perf_counter() - t0, tol)
    g0 = np.asarray((touch[-1] if touch else later[0][1]).gripper, dtype=float)
    strip.reset(g0 + np.array([0.0, 0.01, 0.0]))      # hanging 1 cm above the transport's end
    strip.update(g0)
    prev = g0
    errors, idx, wrong, touch_off, slide_wrong = [], [], -1, math.nan, math.nan
    for i, n in later:
        g = np.asarray(n.gripper, dtype=float)
        for f in np.linspace(0.0, 1.0, substeps + 1)[1:]:
            strip.update(prev + f * (g - prev))
        prev = g
        p = strip.shape()
        if not math.isfinite(touch_off):
            touch_off = float(p[0, 0] - np.asarray(n.shape)[0, 0])
        errors.append(_compare(strip, n)[1])
        idx.append(i)
        b_plan = bow_of(n.shape)
        if n.stage == 2 and wrong < 0 and abs(b_plan) > BOW_VISIBLE and bow_of(p[:, :2]) * b_plan <= 0.0:
            wrong = i
            slide_wrong = float(strip.slip_total)
        if fail_fast and (wrong >= 0 or strip.slip_total > SLIDE_TOL):
            break
    worst = idx[int(np.argmax(errors))]
    return CaseResult(case, errors, float(strip.slip_total), worst, time.perf_counter() - t0, tol, wrong,
                      touch_off, slide_to_wrong=slide_wrong)


def check(job, plan, cases=None, turn: bool = False, **kw) -> ContinuationReport:
    """Every case of ``cases`` (``default_cases()`` when None) through the plan's stage II; with
    ``turn``, a case that bows the other way before its tip slides is followed again mirrored (the
    cell's wrist turn, module doc)."""
    t0 = time.perf_counter()
    cases = default_cases() if cases is None else cases
    results = []
    for c in cases:
        r = follow_case(job, plan, c, **kw)
        if turn and r.wrong_bow >= 0 and r.slide_seen <= SLIDE_TOL:
            r = replace(r, after_turn=follow_case(job, plan, mirrored(c), **kw))
        results.append(r)
    return ContinuationReport(results, time.perf_counter() - t0)


def require(job, plan, cases=None, shape: bool = False, turn: bool = False, **kw) -> ContinuationReport:
    """``check``, raising ``PlanningError`` when the plan cannot guarantee its bow (some case bows
    the other way or slides, or with ``turn`` does so also through the turned tool; with ``shape``,
    also when one lands farther than its tolerance)."""
    from planning.planner import PlanningError
    kw.setdefault("fail_fast", True)
    rep = check(job, plan, cases, turn=turn, **kw)
    bad = [r for r in rep.results if not ((r.ok or (r.turn_ok and r.after_turn.shape_ok)) if shape else r.guaranteed)]
    if bad:
        b = bad[0]
        if b.after_turn is not None:
            b = b.after_turn                   # it bowed the other way, and turned it still fails
        what = ("bows the other way" if b.wrong_bow >= 0 else
                f"slides {b.slide * 1e3:.1f} mm" if b.slide > SLIDE_TOL else
                f"lands {b.max_error * 1e3:.1f} mm off the planned shape (tolerance {b.tol * 1e3:.0f} mm)")
        raise PlanningError(f"the plan cannot guarantee its stage II bow: a strip with {b.case.label} {what}",
                            where=f"stage II node {b.wrong_bow if b.wrong_bow >= 0 else b.worst_node}")
    return rep


def mirrored(case: Case) -> Case:
    """The same strip seen through a tool turned by pi about its approach axis (the plane sees its
    curl and imperfection mirrored)."""
    return replace(case, label=case.label + " (mirrored)", rest_curvature=-case.rest_curvature,
                   initial_bow=-case.initial_bow)
