"""Heavy elastica solve time (planning/heavy.py): per stage II node along a path, warm-started
by the previous node, for strips from the stiff mock-up to meat-soft, against the closed form
evaluated on the same nodes in the same process.

    .venv/bin/python bench/heavy.py [--nodes 40] [--n 100]
    .venv/bin/python bench/heavy.py --threshold [--job config/jobs/default.yaml]
    .venv/bin/python bench/heavy.py --plan [--job config/jobs/default.yaml] [--EI 6.5e-5]
    .venv/bin/python bench/heavy.py --perception SESSION.mcap [--every 3]

Prints p50/p95 per node and the clamp residual; nothing is asserted. ``--threshold``: where the
gravity-free plan stops being the strip's shape. The job is planned once (its shapes do not depend
on EI), then the simulated rod (drivers/sim/strip.py, gravity on, via planning.continuation.follow_case)
is driven through the plan's stage II and III gripper poses at load ratios from 0.1 to 1000, and
the largest deviation of the rod from the planned shapes (about the tip) is printed per load ratio:
the judge is the rod, which shares no code with the planner. planning/heavy.py
GRAVITY_FREE_MAX_LOAD_RATIO comes from this table.

``--plan``: the job with its EI replaced, planned (the heavy planner past the threshold): CPU per
plan, the heavy solves per node (p50/p95), then the rod (40 segments, gravity on, friction) driven
through the planned gripper poses for a straight strip and for 0.03 rad of curl each way: its
largest deviation from the planned stage II and III shapes and its tip slide.
``--perception``: a dry run's session of a heavy plan (frames rendered from the soft rod): every
``--every``-th stage II/III frame perceived twice, on the gravity-free fit alone and with the
heavy refinement (vision/heavy_refine.py), each estimate's shape against the rod's true shape
(/sim/truth): the judge is the rod.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from planning import elastica as el
from planning import heavy as hv
from planning.job import load_dlo_profile


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=40)
    ap.add_argument("--n", type=int, default=100, help="RK4 steps per arc")
    ap.add_argument("--threshold", action="store_true", help="the gravity-free plan against the rod over load ratios")
    ap.add_argument("--plan", action="store_true", help="plan the job at --EI and drive the rod through it")
    ap.add_argument("--EI", type=float, default=6.5e-5)
    ap.add_argument("--engine", default="rod", choices=("rod", "mujoco"), help="the judge of --plan")
    ap.add_argument("--perception", metavar="SESSION", help="heavy vs gravity-free perception on a session's frames")
    ap.add_argument("--every", type=int, default=3)
    ap.add_argument("--job", default=str(Path(__file__).resolve().parent.parent / "config" / "jobs" / "default.yaml"))
    a = ap.parse_args(argv)
    if a.threshold:
        return threshold(a.job)
    if a.plan:
        return plan_bench(a.job, a.EI, a.engine)
    if a.perception:
        return perception_bench(a.perception, a.every)
    steak = load_dlo_profile("stiff_mockup")       # the steak's geometry, the mock-up's EI first
    Lf = steak.free_length
    w = hv.weight_per_length(steak)
    path = [(math.pi / 2 * (1 - t) + 0.4 * t, 0.3, Lf / (0.05 + 0.6 * t)) for t in np.linspace(0.05, 1, a.nodes)]
    print(f"stage II path of {a.nodes} nodes, L_f {Lf * 1e3:.0f} mm, w {w:.2f} N/m, RK4 {a.n} steps")
    for EI in (steak.EI, 1e-3, 3e-4):
        times, res, ok = [], [], 0
        delta = np.zeros(3)        # the last node's heavy solution minus its gravity-free one
        t_cf = []
        for phi0, k, Lt in path:
            s0 = Lt / 4
            t0 = time.perf_counter()
            g = el.shape(k, s0, Lt, Lf, 0.0, 0.0, phi0)
            t_cf.append(time.perf_counter() - t0)
            grip = (float(g.x), float(g.y), float(g.phi))
            # warm start: this node's gravity-free solution moved by the last node's weight correction
            free = np.array([phi0, *el.tip_force(EI, k, s0, Lt, phi0)], dtype=float)
            guess = free + delta
            t0 = time.perf_counter()
            sol = hv.solve_stage2((0.0, 0.0), grip, EI=EI, w=w, L_f=Lf, guess=guess, n=a.n)
            times.append(time.perf_counter() - t0)
            res.append(sol.residual)
            if sol.residual < 1e-6 * Lf:
                ok += 1
                delta = np.array([sol.phi0, *sol.R]) - free
        t = np.array(times) * 1e3
        print(f"EI {EI:.1e} (load ratio {w * Lf ** 3 / EI:6.1f}): solved {ok}/{len(path)}, per node p50 "
              f"{np.percentile(t, 50):.1f} ms, p95 {np.percentile(t, 95):.1f} ms; closed form p50 "
              f"{np.percentile(np.array(t_cf) * 1e3, 50):.3f} ms; worst residual {max(res) * 1e3:.2g} mm")
    # the forward map in the planner's own coordinates: an initial value problem per node, the
    # whole path in one batch; a node stays valid only if its heavy arc stays above the tray
    P = np.array(path)
    s0 = P[:, 2] / 4
    free_end = el.shape(P[:, 1:2], s0[:, None], P[:, 2:3], np.array([[Lf]]), 0.0, 0.0, P[:, 0:1])
    for EI in (steak.EI, 1e-3, 3e-4, 3e-5):
        Rx, Ry = el.tip_force(EI, P[:, 1], s0, P[:, 2], P[:, 0])
        t0 = time.perf_counter()
        arc = hv.integrate(0.0, 0.0, P[:, 0], el.curvature(P[:, 1], s0, P[:, 2], 0.0), np.stack([Rx, Ry], -1),
                           EI=EI, w=w, L_f=Lf, n=a.n)
        dt = time.perf_counter() - t0
        above = np.min(arc.y[:, 1:], axis=1) >= -1e-4
        moved = np.hypot(arc.x[:, -1] - free_end.x[:, 0], arc.y[:, -1] - free_end.y[:, 0])
        print(f"forward map, EI {EI:.1e} (load ratio {w * Lf ** 3 / EI:7.1f}): {len(path)} nodes in one batch "
              f"{dt * 1e3:.1f} ms; {int(above.sum())}/{len(path)} stay above the tray; the weight moves the "
              f"clamp by up to {np.max(moved) * 1e3:.1f} mm")
    return 0


def threshold(job_path: str) -> int:
    import dataclasses

    from planning import continuation as K
    from planning.job import load_job
    from planning.planner import Planner
    job = load_job(job_path)
    t0 = time.perf_counter()
    plan = Planner(job).plan()
    w = hv.weight_per_length(job.dlo)
    Lf = job.dlo.free_length
    n2 = sum(1 for n in plan.nodes if n.stage == 2)
    n3 = sum(1 for n in plan.nodes if n.stage == 3)
    print(f"{job.name}: planned in {time.perf_counter() - t0:.1f} s ({n2} stage II, {n3} stage III nodes); "
          f"w {w:.2f} N/m, L_f {Lf * 1e3:.0f} mm; the rod (40 segments, gravity on) through the plan")
    print(f"{'load ratio':>10} {'EI':>9} {'stage II max':>12} {'stage III max':>13} {'tip slide':>9} {'bow':>5}")
    from cell.curl import expected_bow
    # a strip curled the way the plan bows, by the least curl LOAD resolves (cell/curl.py turns the
    # wrist so that a resolved curl agrees): the touch's pitchfork is LOAD's business, not gravity's,
    # and a larger curl is itself a deviation from the plan (0.1 rad: 8 mm at load ratio 0.1)
    case = K.Case("agreeing curl", 0.03 * expected_bow(job.direction))
    print(f"case: rest curvature {case.rest_curvature:+.2f} rad (agrees with the planned bow)")
    for lr in (0.1, 1.0, 10.0, 20.0, 30.0, 50.0, 100.0, 200.0, 500.0):
        EI = w * Lf ** 3 / lr
        tj = dataclasses.replace(job, dlo=dataclasses.replace(job.dlo, EI=EI))
        r = K.follow_case(job, plan, case, true_job=tj, stage3=True)
        st = [n.stage for n in plan.nodes if n.stage >= 2]
        st = st[:len(r.errors)]
        e2 = max((e for e, s_ in zip(r.errors, st) if s_ == 2), default=math.nan)
        e3 = max((e for e, s_ in zip(r.errors, st) if s_ == 3), default=math.nan)
        print(f"{lr:10.3g} {EI:9.2e} {e2 * 1e3:10.1f} mm {e3 * 1e3:11.1f} mm {r.slide * 1e3:7.1f} mm "
              f"{'kept' if r.wrong_bow < 0 else 'other':>5}", flush=True)
    return 0


def plan_bench(job_path: str, EI: float, engine: str = "rod") -> int:
    import dataclasses

    from cell.curl import expected_bow
    from planning import continuation as K
    from planning.job import load_job
    from planning.planner import Planner
    job = load_job(job_path)
    job = dataclasses.replace(job, dlo=dataclasses.replace(job.dlo, EI=EI))
    cpu = []
    for _ in range(3):
        c0 = time.process_time()
        plan = Planner(job).plan()
        cpu.append(time.process_time() - c0)
    g = plan.meta["gravity"]
    print(f"{job.name} at EI {EI:.3g} N m^2: load ratio {g['load_ratio']:.0f}, model {g['model']} (threshold "
          f"{g['gravity_free_max_load_ratio']:g}); plan CPU {min(cpu):.2f} s (best of 3; "
          f"{', '.join(f'{c:.2f}' for c in cpu)}), nodes {plan.meta['nodes_per_stage']}, laid "
          f"{plan.meta['end']['laid_length_m'] * 1e3:.0f} mm, goal {plan.meta['end']['goal_reached']}")
    if "heavy" in g:
        h = g["heavy"]
        print(f"heavy solves {h['solves']}: CPU per node p50 {h['solve_cpu_s_p50'] * 1e3:.2f} ms, p95 "
              f"{h['solve_cpu_s_p95'] * 1e3:.2f} ms; heavy stages {h['cpu_s']:.2f} s CPU")
    st = [n.stage for n in plan.nodes if n.stage >= 2]
    for name, curl in (("straight", 0.0), ("agreeing curl", 0.03), ("opposing curl", -0.03)):
        r = K.follow_case(job, plan, K.Case(name, curl * expected_bow(job.direction)), stage3=True, engine=engine)
        e = np.array(r.errors) * 1e3
        s_ = np.array(st[:len(e)])
        print(f"  {engine}, {name:14s}: stage II max {e[s_ == 2].max():.2f} mm (median {np.median(e[s_ == 2]):.2f}), "
              f"stage III max {e[s_ == 3].max():.2f} mm (median {np.median(e[s_ == 3]):.2f}), slide "
              f"{r.slide * 1e3:.2f} mm, {'kept its bow' if r.wrong_bow < 0 else f'other bow at node {r.wrong_bow}'}")
    return 0


def perception_bench(session: str, every: int) -> int:
    import dataclasses

    from cell.replay import decode_image, session_camera, session_job
    from cell.session import read_session
    from drivers.camera import Frame
    from planning.stages import PlanNode
    from vision import heavy_refine
    from vision.pipeline import Perception
    data = read_session(session)
    job = session_job(data)
    lengths = sorted((t, float(m["planned_now"])) for t, m in data.topic("/cell/events")
                     if m and m.get("kind") == "length_measured" and m.get("planned_now") is not None)
    images = {round(t, 6): m for t, m in data.topic("/camera/image") if m is not None}
    truth = {m["frame"]: np.asarray(m["shape"], float) for t, m in data.topic("/sim/truth") if m}
    from cell.config import load_config
    cfg = load_config(None)
    per = Perception(cfg.perception.models_dir, session_camera(data), threads=1, appearance=[])
    rows = {"gravity-free": [], "heavy": []}
    usable = {"gravity-free": 0, "heavy": 0}
    times = {"gravity-free": [], "heavy": []}
    n = 0
    real = heavy_refine.applies
    for i, (t, est) in enumerate(data.topic("/vision/estimate")):
        nd = (est or {}).get("planned_node")
        if not nd or nd["stage"] < 2 or est.get("frame") not in truth or i % every:
            continue
        j = job
        for tl, Lf in lengths:
            if tl < t:
                j = dataclasses.replace(job, dlo=dataclasses.replace(job.dlo, length=Lf + job.dlo.grasp_length))
        node = PlanNode.from_json(nd)
        frame = Frame(image=decode_image(images[round(t, 6)]), t=t, index=int(est["frame"]))
        tr = truth[est["frame"]]
        for name, on in (("gravity-free", False), ("heavy", True)):
            heavy_refine.applies = (lambda job_, on=on: on and real(job_))
            c0 = time.process_time()
            e = per.process(frame, node, j)
            times[name].append(time.process_time() - c0)
            if e is None or e.shape is None or not np.all(np.isfinite(e.shape)):
                continue
            sh = np.asarray(e.shape, float)
            st_ = np.linspace(0, 1, len(tr))
            se = np.linspace(0, 1, len(sh))
            x = np.interp(st_, se, sh[:, 0])
            y = np.interp(st_, se, sh[:, 1])
            d = np.hypot(x - tr[:, 0], y - tr[:, 1])
            rows[name].append((int(nd["stage"]), float(np.mean(d)), float(np.max(d)), float(e.rms)))
            usable[name] += int(e.confidence >= 0.5 and not e.reason)
        n += 1
    heavy_refine.applies = real
    print(f"{session}: {n} stage II/III frames (every {every}th), job {job.name}, EI {job.dlo.EI:.3g}, "
          f"load ratio {hv.load_ratio(job.dlo):.0f}; judge: the rod's true shape (/sim/truth)")
    for name, r in rows.items():
        if not r:
            continue
        a_ = np.array(r)
        for stg in (2, 3):
            b = a_[a_[:, 0] == stg]
            if len(b):
                print(f"  {name:12s} stage {'II' if stg == 2 else 'III'}: {len(b):3d} frames, shape vs truth mean "
                      f"{np.median(b[:, 1]) * 1e3:.2f} mm (median over frames; p95 {np.percentile(b[:, 1], 95) * 1e3:.2f}), "
                      f"max point {np.percentile(b[:, 2], 95) * 1e3:.2f} mm p95, fit rms median {np.median(b[:, 3]) * 1e3:.2f} mm")
        print(f"  {name:12s} usable {usable[name]}/{n}, CPU per frame p50 {np.percentile(times[name], 50) * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
