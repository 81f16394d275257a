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

from drivers.camera_model import looking_at_plane  # noqa: E402
from drivers.sim.model_error import ModelError, ModelErrorBounds  # noqa: E402
from drivers.sim.render import SceneRenderer  # noqa: E402
from drivers.sim.strip import SimStrip  # noqa: E402
from planning import elastica as el  # noqa: E402
from planning.job import Surface, load_dlo_profile  # noqa: E402

try:
    from planning.stability import c_pc as _c_pc
except ImportError:  # the planner's module is optional here: DESIGN §4 reference values
    _REF = {0.3: 0.9562, 0.5: 0.9524, 0.7: 0.9416, 0.85: 0.9003, 0.9: 0.8142}

    def _c_pc(k):
        return _REF[round(float(k), 2)]


def c_pc(k: float) -> float:
    return float(_c_pc(k))


def placement_path(Lf: float, k_end: float = math.sin(math.pi / 4), ratio2: float = 0.6,
                   clearance: float = 0.01, n1: int = 30, n2: int = 60, n3: int = 90):
    """Gripper poses of a whole placement on closed-form shapes, rightward, target tip x = 0:
    I straight hanging transport; II tip rolling with the tip force kept normal to the tray
    (2 asin k = pi/2 - phi(0)); III rolling placement at fixed (k, L~) until the fingers are
    ``clearance`` above the tray."""
    out = []
    for t in np.linspace(0.0, 1.0, n1):                       # I: transport to above the target
        out.append(("I", np.array([-0.06 * (1 - t), Lf + 0.04 * (1 - t), math.pi / 2])))
    for t in np.linspace(0.0, 1.0, n2)[1:]:                   # II
        phi0 = math.pi / 2 * (1 - t)
        k = math.sin(0.5 * (math.pi / 2 - phi0)) if t < 1 else k_end
        Lt = Lf / (0.002 + (ratio2 - 0.002) * t)
        sh = el.shape(max(k, 1e-4), Lt / 4, Lt, np.array([0.0, Lf]), 0.0, 0.0, phi0)
        out.append(("II", np.array([sh.x[-1], sh.y[-1], sh.phi[-1]])))
    Lt = Lf / ratio2
    for l in np.linspace(0.0, 0.95 * Lf, n3)[1:]:           # III
        sh = el.shape(k_end, Lt / 4, Lt, np.array([Lf - l]), l, 0.0, 0.0)
        g = np.array([sh.x[-1], sh.y[-1], sh.phi[-1]])
        if g[1] < clearance:
            break
        out.append(("III", g))
    return out


def bench_speed(quick: bool) -> None:
    print("== update() at camera rate along a whole placement (gravity on, model error sampled) ==")
    bounds = ModelErrorBounds(stiffness_scale=(0.8, 1.25), length_scale=(0.98, 1.02), gravity_scale=(1.0, 1.0),
                              grasp_offset=(-0.002, 0.002), friction_scale=(0.8, 1.2))
    rng = np.random.default_rng(1)
    for name in ("steak", "salmon", "bass_fillet", "yellow_cheese")[: 2 if quick else 4]:
        dlo = load_dlo_profile(name)
        err = bounds.sample(rng)
        sim = SimStrip(dlo, Surface(0.0, mu_dlo_tray=0.6, mu_tray_table=0.5), err, 40)
        path = placement_path(dlo.free_length)
        sim.reset(path[0][1])
        times, iters = {"I": [], "II": [], "III": []}, []
        for i, (stage, g) in enumerate(path):
            t0 = time.perf_counter()
            sim.update(g, i / 30.0)
            times[stage].append(time.perf_counter() - t0)
            iters.append(sim.last_solve.iterations)
        t0 = time.perf_counter()
        sim.release(len(path) / 30.0)
        t_rel = time.perf_counter() - t0
        allt = np.concatenate([np.array(v) for v in times.values()]) * 1e3
        per = "  ".join(f"{k} p50 {np.median(v) * 1e3:.2f}" for k, v in times.items() if v)
        print(f"{name:14s} {len(path)} frames: update p50 {np.median(allt):.2f} ms  p95 "
              f"{np.percentile(allt, 95):.2f}  max {allt.max():.2f}   ({per})  Newton it/frame "
              f"{np.mean(iters):.1f}   release {t_rel * 1e3:.0f} ms")
        print(f"{'':14s} model error EI x{err.stiffness_scale:.2f} L x{err.length_scale:.3f} grasp "
              f"{err.grasp_offset * 1e3:+.1f} mm mu x{err.friction_scale:.2f}:  tip error "
              f"{sim.final_placement_error(0.0) * 1e3:.2f} mm, slip {sim.slip_total * 1e3:.2f} mm "
              f"(release {sim.release_slip * 1e3:.2f}), flat {sim.is_flat(1e-3)}, events "
              f"{sorted({e.kind for e in sim.events})}")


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


def _stage3_kept(k: float, l_frac: float, ratio: float, n: int) -> float:
    """Deviation (in L_f) after perturbing a closed-form stage III shape and re-minimising,
    tray unilateral, contact nodes stuck. ``ratio`` = (L_f - l) / (c_PC(k) L~)."""
    dlo = load_dlo_profile("steak")
    sim = SimStrip(dlo, Surface(0.0, mu_dlo_tray=5.0, mu_tray_table=5.0), ModelError.none(), n)
    Lf = sim.Lf
    l = l_frac * Lf
    Lt = (Lf - l) / (ratio * c_pc(k))
    s = sim.s
    sh = el.shape(k, Lt / 4, Lt, np.maximum(s - l, 0.0), l, 0.0, 0.0)
    xy = np.column_stack([np.where(s <= l, s, sh.x), np.where(s <= l, 0.0, sh.y)])
    g = np.array([sh.x[-1], sh.y[-1], sh.phi[-1]])
    sim.reset(g, xy)
    sim.theta[: sim.N] += 2e-3 * np.random.default_rng(0).standard_normal(sim.N)
    sim.update(g + [0.0, 0.0, 1e-9])
    return float(np.max(np.abs(sim.shape()[:, :2] - xy))) / Lf


def bench_stage3(quick: bool) -> None:
    print("\n== stage III lift-off stability: energy minimisation with the tray unilateral vs the\n"
          "   pinned-clamped test on the suspended arc (L_f - l < c_PC(k) L~) ==")
    n = 60 if quick else 100
    ks = (0.5, 0.7) if quick else (0.3, 0.5, 0.7, 0.85)
    ls = (0.3,) if quick else (0.2, 0.5)
    print(f"N = {n} segments; 'kept' = deviation < 1e-2 L_f after a 2e-3 rad perturbation")
    for k in ks:
        for lf in ls:
            lo, hi = 0.8, 1.25
            if _stage3_kept(k, lf, lo, n) > 1e-2 or _stage3_kept(k, lf, hi, n) < 1e-2:
                print(f"k={k:.2f} l={lf:.1f} L_f: no transition in [{lo}, {hi}] c_PC")
                continue
            for _ in range(6 if quick else 9):
                mid = 0.5 * (lo + hi)
                if _stage3_kept(k, lf, mid, n) < 1e-2:
                    lo = mid
                else:
                    hi = mid
            crit = 0.5 * (lo + hi)
            print(f"k={k:.2f} l={lf:.1f} L_f: sim loses the shape at (L_f-l)/L~ = {crit * c_pc(k):.4f}"
                  f"   c_PC(k) = {c_pc(k):.4f}   ratio {crit:.4f} (+-{(hi - lo) / 2:.4f})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    bench_speed(a.quick)
    bench_render(a.quick)
    bench_accuracy()
    bench_stage3(a.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
