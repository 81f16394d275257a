"""Which bow does a nearly straight strip take? Touch strategies against an opposing imperfection.

    .venv/bin/python bench/touch_bow.py [--job config/jobs/default.yaml] [--engine rod|mujoco]
                                        [--bows 0.25 0.5 1 2] [--curl 0.0] [--length-mm 0]
                                        [--strategies plan tilt:20 ...]

Each strategy replaces the plan's touch (the transport's last node and the first stage II node)
with its own gripper path, then drives the plan's gripper poses from stage II node ``m`` on
(planning/continuation.py's node-to-node stepping, gravity on). The strip is the job's true
strip (the plan is made for LOAD's length less the press margin, as the cell plans it) with a
stress-free initial bow that OPPOSES the planned bow (``--bows``, mm) and optionally a curl
(``--curl``, rad, positive = agreeing) and a length error (``--length-mm``). Strategies
(the sign makes each one favour the planned bow; angles in degrees, lengths in mm):

- ``plan``: the plan's own touch (straight down onto a nearly straight column).
- ``tilt:B``: the straight strip tilted B (gripper toward the rolling side), lowered vertically.
- ``turn:T``: straight down, the clamp turning T about the fingers during the last descent.
- ``side:D``: straight down to the touch, then a D sideways step toward the rolling side.
- ``drag:D``: an oblique descent, 2 D sideways per 5 mm down (the tip dragged on the tray).
- ``slide:B``: the straight strip tilted B past the friction cone and pressed along its axis
  (the tip slides; the cone fixes the direction of the tray's force).
- ``prebend:R,K``: a low-load bend of the stage II family before the press (L~ = R L_f, k from
  0 to K, the elastica's axis vertical), the strip's exact contact known.

Columns: the bow the strip chose on the touch (signed mm, planned < 0 for a right-rolling plan,
reported as "+" = planned), whether it SNAPPED (took the opposing bow first, then jumped), the
tip's slide during the touch and after it (mm), and whether every later stage II node kept the
planned bow. Printed figures only; the judge is the engine named.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

VISIBLE = 0.002     # m: a bow this large has chosen its side


def _interp(a, b, n):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return [a + f * (b - a) for f in np.linspace(0.0, 1.0, n + 1)[1:]]


def strategy_path(name: str, args: list[float], pj, plan, n_join: int = 6):
    """(gripper poses of the touch, index of the plan's stage II node the path joins)."""
    from planning import elastica
    i2 = min(i for i, n in enumerate(plan.nodes) if n.stage == 2)
    m = i2 + 3                                         # the third stage II node: a visible bow
    Lf, h = pj.dlo.free_length, pj.surface.height
    xt = float(np.asarray(plan.nodes[i2].shape)[0, 0])
    sg = 1.0 if pj.direction == "right" else -1.0
    lift = float(plan.nodes[i2 - 1].gripper[1] - plan.nodes[i2].gripper[1])
    join = plan.nodes[m].gripper
    top = np.array([xt, h + Lf + lift, math.pi / 2])
    bot = np.array([xt, h + Lf, math.pi / 2])
    if name == "plan":
        return [plan.nodes[i2 - 1].gripper, plan.nodes[i2].gripper], i2 + 1
    if name == "tilt":
        phi = math.pi / 2 - sg * math.radians(args[0])
        top = np.array([xt + Lf * math.cos(phi), h + lift + Lf * math.sin(phi), phi])
        bot = top - np.array([0.0, lift, 0.0])
        return [top, bot] + _interp(bot, join, n_join), m + 1
    if name == "turn":
        end = bot + np.array([0.0, 0.0, sg * math.radians(args[0])])
        return [top] + _interp(top, end, 6) + _interp(end, join, n_join), m + 1
    if name == "side":
        side = bot + np.array([sg * args[0] * 1e-3, 0.0, 0.0])
        return [top, bot] + _interp(bot, side, 4) + _interp(side, join, n_join), m + 1
    if name == "drag":
        d = args[0] * 1e-3
        a = top + np.array([-sg * d, 0.0, 0.0])
        b = bot + np.array([sg * d, -0.005 + lift, 0.0])
        return [a] + _interp(a, b, 10) + _interp(b, join, n_join), m + 1
    if name == "slide":
        phi = math.pi / 2 - sg * math.radians(args[0])
        t = np.array([math.cos(phi), math.sin(phi)])
        tip = np.array([xt, h])
        a = np.r_[tip + (Lf + lift) * t, phi]
        b = np.r_[tip + (Lf - 0.008) * t, phi]
        return [a] + _interp(a, b, 10) + _interp(b, join, n_join), m + 1
    if name == "prebend":
        ratio, kA = args[0], args[1]
        s0 = (0.25 if sg > 0 else 0.75)
        Lv = float(pj.dlo.free_length) + 0.0009        # the true strip: LOAD's length, the margin back
        Lt = ratio * Lv

        def grip(k):
            phi0 = math.pi / 2 + float(elastica.theta(k, s0 * Lt, Lt, 0.0))
            sh = elastica.shape(np.array([k]), s0 * Lt, Lt, np.array([Lv]), xt, h, phi0)
            return np.array([float(sh.x.ravel()[-1]), float(sh.y.ravel()[-1]), float(sh.phi.ravel()[-1])])
        start = np.array([xt, h + Lv, math.pi / 2])
        A = [grip(k) for k in np.linspace(0.0, kA, 9)[1:]]
        return [start + np.array([0.0, lift, 0.0]), start] + A + _interp(A[-1], join, n_join), m + 1
    raise SystemExit(f"--strategies: unknown strategy {name!r} (plan, tilt, turn, side, drag, slide, prebend)")


def run_case(job, plan, touch, m, *, curl=0.0, bow=0.0, length=0.0, engine="rod", substeps=4, n_seg=40):
    """Drive ``touch`` then the plan's stage II nodes from ``m`` into the strip; a dict of results."""
    from drivers.sim.engine import make_strip
    from drivers.sim.model_error import ModelError
    from planning import continuation as K
    Lt = job.dlo.length
    me = ModelError(gravity_scale=1.0, rest_curvature=curl, initial_bow=bow, length_scale=(Lt + length) / Lt)
    strip = make_strip(engine, job.dlo, job.surface, me, n_seg)
    g0 = np.asarray(touch[0], float)
    strip.reset(g0 + np.array([0.0, 0.01, 0.0]))
    strip.update(g0)
    prev = g0

    def go(g):
        nonlocal prev
        g = np.asarray(g, float)
        for f in np.linspace(0.0, 1.0, substeps + 1)[1:]:
            strip.update(prev + f * (g - prev))
        prev = g
    bows = []
    for g in touch[1:]:
        go(g)
        bows.append(K.bow_of(strip.shape()[:, :2]))
    slide_touch = float(strip.slip_total)
    wrong = -1
    for i in range(m, len(plan.nodes)):
        n = plan.nodes[i]
        if n.stage != 2:
            break
        go(n.gripper)
        b = K.bow_of(n.shape)
        if wrong < 0 and abs(b) > K.BOW_VISIBLE and K.bow_of(strip.shape()[:, :2]) * b <= 0.0:
            wrong = i
    planned = math.copysign(1.0, K.bow_of(plan.nodes[m].shape))
    chosen = next((b for b in bows if abs(b) > VISIBLE), bows[-1] if bows else 0.0)
    return {"first": chosen * planned, "end": bows[-1] * planned if bows else 0.0,
            "snap": bool(chosen * planned < 0 and bows and bows[-1] * planned > 0),
            "slide_touch": slide_touch, "slide_after": float(strip.slip_total) - slide_touch, "wrong": wrong}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--job", default=str(ROOT / "config" / "jobs" / "default.yaml"))
    ap.add_argument("--engine", default="rod")
    ap.add_argument("--bows", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0], help="opposing initial bow, mm")
    ap.add_argument("--curl", type=float, default=0.0, help="rad; > 0 agrees with the planned bow")
    ap.add_argument("--length-mm", type=float, default=0.0, help="true strip longer than the job by this")
    ap.add_argument("--strategies", nargs="+", default=["plan", "tilt:20", "turn:20", "side:8", "drag:30",
                                                        "slide:35", "prebend:3,0.3"])
    args = ap.parse_args(argv)
    from continuation import cell_plan

    from planning import continuation as K
    from planning.job import load_job
    job = load_job(Path(args.job))
    pj, plan = cell_plan(job)
    sign = K.planned_bow(plan)          # the curl sign that agrees; an initial bow > 0 bows left, like a curl < 0
    print(f"judge: {args.engine}; job {job.name} ({job.direction}); curl {args.curl:+.3f} (agreeing > 0); "
          f"length {args.length_mm:+.1f} mm; bows oppose the plan")
    print(f"{'strategy':16s} {'bow_mm':>6s} {'first_mm':>8s} {'touch_mm':>8s} {'snap':>4s} {'slide_t':>7s} "
          f"{'slide_2':>7s} {'kept':>4s} {'s':>5s}")
    for spec in args.strategies:
        name, _, rest = spec.partition(":")
        vals = [float(v) for v in rest.split(",")] if rest else []
        touch, m = strategy_path(name, vals, pj, plan)
        for b in args.bows:
            t0 = time.perf_counter()
            r = run_case(job, plan, touch, m, curl=sign * args.curl, bow=sign * b * 1e-3,
                         length=args.length_mm * 1e-3, engine=args.engine)
            print(f"{spec:16s} {b:6.2f} {r['first'] * 1e3:+8.1f} {r['end'] * 1e3:+8.1f} {'y' if r['snap'] else 'n':>4s} "
                  f"{r['slide_touch'] * 1e3:7.1f} {r['slide_after'] * 1e3:7.1f} {'y' if r['wrong'] < 0 else 'n':>4s} "
                  f"{time.perf_counter() - t0:5.2f}")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
