"""Simulated strip: speed at camera rate, accuracy against the closed form, and the stage III
lift-off stability check (DESIGN.md §4). Prints figures; never asserts.

    .venv/bin/python bench/sim_strip.py            # all sections (~1-2 min on the 2-core VM)
    .venv/bin/python bench/sim_strip.py --quick    # fewer points
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.camera_model import looking_at_plane
from drivers.sim.model_error import ModelError
from drivers.sim.render import SceneRenderer
from drivers.sim.strip import SimStrip
from planning import elastica as el
from planning.job import Surface, load_dlo_profile

try:
    from planning.stability import c_pc as _c_pc
except ImportError:  # the planner's module is optional here: DESIGN §4 reference values
    _REF = {0.3: 0.9562, 0.5: 0.9524, 0.7: 0.9416, 0.85: 0.9003, 0.9: 0.8142}

    def _c_pc(k):
        return _REF[round(float(k), 2)]


def c_pc(k: float) -> float:
    return float(_c_pc(k))


def planned_path(job_path: str, fps: float = 30.0):
    """(t, gripper pose, node or None) at camera rate along the planner's plan for a job, and
    the plan; None when the planner is not available."""
    try:
        from planning.frames import CellGeometry
        from planning.job import load_job
        from planning.planner import Planner
        from planning.ur5e import UR5e
    except ImportError:
        return None, None
    job = load_job(job_path)
    plan = Planner(job, CellGeometry(), UR5e()).plan()
    nodes = plan.nodes
    ts = np.array([n.t for n in nodes])
    grip = np.array([n.gripper for n in nodes], dtype=float)
    frames = []
    for t in np.arange(ts[0], ts[-1] + 1e-9, 1.0 / fps):
        i = int(np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2))
        a = (t - ts[i]) / max(ts[i + 1] - ts[i], 1e-9)
        frames.append((float(t), grip[i] + a * (grip[i + 1] - grip[i]), None))
    frames += [(float(n.t), grip[j], n) for j, n in enumerate(nodes)]
    frames.sort(key=lambda f: (f[0], f[2] is None))
    return frames, plan


def bench_plans(quick: bool) -> None:
    print("== the planner's plans through the simulated strip (N=40, 30 fps) ==")
    jobs = sorted(Path(__file__).resolve().parent.parent.glob("config/jobs/*.yaml"))
    for jp in jobs[:1] if quick else jobs:
        t0 = time.perf_counter()
        frames, plan = planned_path(str(jp))
        if frames is None:
            print("planner not available: skipped")
            return
        t_plan = time.perf_counter() - t0
        job = plan.job
        variants = [("planner's model (no gravity)", ModelError.none()), ("gravity", ModelError())]
        if jp.stem == "default" or quick:
            variants += [("gravity, EI x0.85, mu x0.9", ModelError(stiffness_scale=0.85, friction_scale=0.9)),
                         ("gravity, grasp +2 mm (short)", ModelError(grasp_offset=0.002)),
                         ("gravity, grasp -2 mm (long)", ModelError(grasp_offset=-0.002))]
        for label, err in variants:
            sim = SimStrip(job.dlo, job.surface, err, 40)
            sim.reset(frames[0][1])
            dts, dev = [], []
            for t, g, node in frames:
                t0 = time.perf_counter()
                sim.update(g, t)
                dts.append(time.perf_counter() - t0)
                if node is not None and node.stage >= 2 and err == ModelError.none():
                    ref = np.asarray(node.shape, dtype=float)
                    s_ref = np.linspace(0.0, job.dlo.free_length, len(ref))
                    p = sim.shape()
                    xi = np.interp(s_ref, sim.s, p[:, 0])
                    yi = np.interp(s_ref, sim.s, p[:, 1])
                    dev.append(float(np.max(np.hypot(xi - ref[:, 0], yi - ref[:, 1]))))
            slip_held = sim.slip_total
            sim.release(frames[-1][0] + 0.1)
            dts = np.array(dts) * 1e3
            tip_target = float(plan.nodes[-1].base[0])
            kinds = sorted({e.kind for e in sim.events})
            print(f"{jp.stem:14s} {label:30s} {len(frames)} frames  update p50 {np.median(dts):.2f} ms  p95 "
                  f"{np.percentile(dts, 95):.2f}  max {dts.max():.1f}")
            extra = (f"  max |sim - planned shape| over stage II/III nodes {max(dev) * 1e3:.2f} mm"
                     if dev else "")
            print(f"{'':14s} slip held {slip_held * 1e3:.2f} mm, on release {sim.release_slip * 1e3:.2f} mm; "
                  f"tip error {sim.final_placement_error(tip_target) * 1e3:.2f} mm; flat {sim.is_flat(2e-3)}; "
                  f"events {kinds}{extra}")
        print(f"{'':14s} (planning took {t_plan:.1f} s)")


def bench_render(quick: bool) -> None:
    print("\n== SceneRenderer.render() per frame, 640x480, default style ==")
    dlo = load_dlo_profile("steak")
    cam = looking_at_plane((-0.12, 0.22, -0.03, 0.25), elevation=0.15)
    r = SceneRenderer(cam, dlo, tray=(0.0, (-0.15, 0.25)), rng=np.random.default_rng(0))
    Lt = 0.3
    xyphi = el.shape(0.6, Lt / 4, Lt, np.linspace(0, 0.18, 45), 0.0, 0.0, 0.4).xyphi()
    r.render(xyphi, xyphi[-1])
    ts = []
    for _ in range(10 if quick else 40):
        t0 = time.perf_counter()
        r.render(xyphi, xyphi[-1])
        ts.append(time.perf_counter() - t0)
    ts = np.array(ts) * 1e3
    print(f"render p50 {np.median(ts):.1f} ms  p95 {np.percentile(ts, 95):.1f} ms")


def bench_accuracy() -> None:
    print("\n== accuracy against independent oracles (gravity off unless stated) ==")
    dlo = load_dlo_profile("steak")
    for n in (20, 40, 80):
        sim = SimStrip(dlo, Surface(0.0, mu_dlo_tray=5.0, mu_tray_table=5.0), ModelError.none(), n)
        Lf = sim.Lf
        sim.reset([0.0, Lf, math.pi / 2])
        for t in np.linspace(0, 1, 50):
            phi0, Lt = math.pi / 2 * (1 - t) + 0.3 * t, Lf / (0.002 + 0.698 * t)
            sh = el.shape(0.5, Lt / 4, Lt, np.array([0.0, Lf]), 0.0, 0.0, phi0)
            sim.update([sh.x[-1], sh.y[-1], sh.phi[-1]])
        ref = el.shape(0.5, Lt / 4, Lt, sim.s, 0.0, 0.0, phi0)
        e = np.max(np.hypot(sim.shape()[:, 0] - ref.x, sim.shape()[:, 1] - ref.y))
        print(f"pinned tip, clamped gripper, k=0.5, L_f/L~=0.7, N={n:3d}: max shape error {e / Lf:.2e} L")
    for n in (20, 40, 80):
        sim = SimStrip(dlo, Surface(0.0), ModelError(gravity_scale=0.1), n)
        sim.reset([0.0, 0.1, 0.0])
        sag = 0.1 - sim.tip_position()[1]
        beam = sim.q * sim.Lf ** 4 / (8 * sim.EI)
        print(f"horizontal cantilever, gravity x0.1, N={n:3d}: sag {sag * 1e3:.4f} mm vs qL^4/8EI "
              f"{beam * 1e3:.4f} mm ({(sag / beam - 1) * 100:+.2f} %)")


def _kept(k: float, l_frac: float, ratio: float, n: int, phi0: float = 0.0) -> float:
    """Deviation (in L_f) after perturbing the suspended arc of a closed-form shape and
    re-minimising (tray unilateral, contact nodes stuck, no gravity).

    ``l_frac`` > 0: stage III, the laid part [0, l] flat on the tray and the arc from the
    lift-off inflection (phi = 0). ``l_frac`` = 0: stage II, the tip pinned at an inflection
    with tangent ``phi0``. ``ratio`` = (L_f - l) / (c_PC(k) L~)."""
    dlo = load_dlo_profile("steak")
    sim = SimStrip(dlo, Surface(0.0, mu_dlo_tray=50.0, mu_tray_table=50.0), ModelError.none(), n)
    Lf = sim.Lf
    l = l_frac * Lf
    Lt = (Lf - l) / (ratio * c_pc(k))
    s = sim.s
    base_phi = 0.0 if l_frac > 0 else phi0
    sh = el.shape(k, Lt / 4, Lt, np.maximum(s - l, 0.0), l, 0.0, base_phi)
    xy = np.column_stack([np.where(s <= l, s, sh.x), np.where(s <= l, 0.0, sh.y)])
    g = np.array([sh.x[-1], sh.y[-1], sh.phi[-1]])
    sim.reset(g, xy)
    sim.update(g + [0.0, 0.0, 1e-9])                    # the discrete equilibrium next to it
    ref = sim.shape()[:, :2].copy()
    arc = np.flatnonzero(s[:-1] >= l)                   # perturb the suspended arc only
    sim.theta[arc] += 2e-3 * np.random.default_rng(0).standard_normal(arc.size)
    sim.update(g)
    # lost if already the unperturbed minimisation left the closed form, or the perturbed one
    # did not come back
    return max(float(np.max(np.abs(ref - xy))), float(np.max(np.abs(sim.shape()[:, :2] - ref)))) / Lf


def _critical(k, l_frac, n, steps, phi0=0.0, lo=0.7, hi=1.6):
    """Bisection on ratio for the first loss of the shape; None if kept up to ``hi``."""
    if _kept(k, l_frac, hi, n, phi0) < 1e-3:
        return None, hi
    if _kept(k, l_frac, lo, n, phi0) > 1e-3:
        return -1.0, 0.0                                # not reproducible even at ``lo``
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if _kept(k, l_frac, mid, n, phi0) < 1e-3:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


def _verdict(crit, pm) -> str:
    if crit is None:
        return "kept up to 1.6 c_PC"
    if crit < 0:
        return "n/a: the shape is not reproduced even at 0.7 c_PC (it meets the tray)"
    return f"lost at ratio {crit:.3f} +- {pm:.3f}"


def bench_stage3(quick: bool) -> None:
    print("\n== lift-off stability: energy minimisation with the tray unilateral (no gravity, laid part\n"
          "   stuck, 2e-3 rad perturbation of the suspended arc) vs the pinned-clamped test L_f-l < c_PC(k) L~ ==")
    n = 60 if quick else 80
    steps = 5 if quick else 7
    ks = (0.5, 0.7) if quick else (0.3, 0.5, 0.7, 0.85)
    for k in ks:
        crit, pm = _critical(k, 0.0, n, steps, phi0=math.pi / 2)
        txt = _verdict(crit, pm)
        print(f"k={k:.2f} stage II control (tip pinned, phi(0)=pi/2): {txt}   (pinned-clamped predicts 1)")
        for lf in ((0.3,) if quick else (0.2, 0.5)):
            Lt = (1 - lf) / (0.7 * c_pc(k))
            arc = el.shape(k, Lt / 4, Lt, np.linspace(0, 1.6 * 0.7 * (1 - lf), 300), 0.0, 0.0, 0.0)
            crit, pm = _critical(k, lf, n, steps)
            txt = _verdict(crit, pm)
            dip = " (the arc would dip below the tray further on)" if arc.y[1:].min() < 0 else ""
            c = "" if crit is None or crit < 0 else f" = (L_f-l)/L~ {crit * c_pc(k):.3f}"
            print(f"k={k:.2f} stage III l={lf:.1f} L_f: {txt}{c}   c_PC = {c_pc(k):.4f}{dip}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    bench_plans(a.quick)
    bench_render(a.quick)
    bench_accuracy()
    bench_stage3(a.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
