"""Stiffness measured on the mock cell over the oracle range (issue 17: within 15 % for EI 1e-4 to
1e-1 N m^2): `dlo-cell measure`'s procedure (cell/measure_stiffness.run_measurement: CONNECT, HOME,
LOAD, the two cantilever views through the safety gate, the mock camera's frames with their
clutter, the cell's perception, the heavy-rod fit) on the default job with the strip's true EI set.

    .venv/bin/python bench/stiffness.py [--points 7] [--lo 1e-4] [--hi 1e-1] [--curl 0.1]
                                        [--scale 1.6] [--no-models] [--hold 1.0]

The judge is the simulated discrete rod of the mock cell (drivers/sim/strip.py, 40 segments, an
energy minimiser that shares no code with the fit): its EI is the job's profile EI (set to
EI_true / scale) times ``sim.model_error.stiffness_scale`` = scale, so the profile is wrong by
that factor and only the measurement can find the truth. Prints one row per EI: the measured EI,
its error, the stated 1 sigma (frames' scatter and the clamp's doubt) and the error in sigmas;
nothing is asserted.
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def measure_one(tmp: Path, EI_true: float, *, scale: float, curl: float, models: bool, hold: float,
                fps: float = 10.0, job: Path = ROOT / "config" / "jobs" / "default.yaml"):
    """One `dlo-cell measure --dry-run` on the mock cell; returns (measurement or None, reason, seconds)."""
    from cell.build import build_parts
    from cell.config import load_config
    from cell.measure_stiffness import run_measurement
    from cell.runtime import CellRun
    from planning.job import load_job
    doc = yaml.safe_load(job.read_text())
    doc["name"] = "bench-stiffness"
    doc["dlo"] = {**({"profile": doc["dlo"]["profile"]} if isinstance(doc.get("dlo"), dict) else {"profile": "steak"}),
                  "EI": float(EI_true / scale)}
    jp = tmp / f"job-{EI_true:.3g}.yaml"
    jp.write_text(yaml.safe_dump(doc))
    cfg = {"base": str(ROOT / "config" / "mock.yaml"), "camera": {"fps": float(fps)},
           "sim": {"model_error": {"stiffness_scale": float(scale), "rest_curvature": float(curl)}}}
    if not models:
        thr = tmp / "thresholds.yaml"
        thr.write_text(yaml.safe_dump({"weights": {"shape": 500.0, "elastica": 1 / 0.6, "tangent": 5.0}, "eps": 8.0,
                                       "n_frames": 3, "model_sha256": "0" * 64}))
        cfg["perception"] = {"models_dir": None, "thresholds": str(thr)}
    cp = tmp / f"cfg-{EI_true:.3g}.yaml"
    cp.write_text(yaml.safe_dump(cfg))
    jobd = load_job(jp)
    parts = build_parts(jobd, load_config(cp, dry_run=True))
    t0 = time.perf_counter()
    try:
        res = run_measurement(CellRun(jobd, load_config(cp, dry_run=True), parts, None), hold_s=hold)
    finally:
        parts.close()
    return res.measurement, res.reason, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=7, help="EI values, log-spaced (default 7)")
    ap.add_argument("--lo", type=float, default=1e-4)
    ap.add_argument("--hi", type=float, default=1e-1)
    ap.add_argument("--curl", type=float, default=0.1, help="the true strip's natural curl, rad (default 0.1)")
    ap.add_argument("--scale", type=float, default=1.6, help="true EI / profile EI (default 1.6, mock.yaml's)")
    ap.add_argument("--no-models", action="store_true", help="the colour segmenter, not the shipped models")
    ap.add_argument("--hold", type=float, default=1.0, help="seconds of frames per view (default 1)")
    a = ap.parse_args(argv)
    if a.points < 1 or not (0 < a.lo <= a.hi):
        print("bench/stiffness.py: --points >= 1 and 0 < --lo <= --hi (fix the arguments)", file=sys.stderr)
        return 2
    grid = np.geomspace(a.lo, a.hi, a.points)
    print(f"mock cell, default job, true curl {a.curl:+.2f} rad, profile EI = true / {a.scale:g}, "
          f"perception: {'colour segmenter' if a.no_models else 'shipped models'}; judge: the mock's discrete rod")
    print(f"{'EI_true':>9} {'EI_meas':>10} {'error':>8} {'sigma':>7} {'(frames':>7} {'clamp)':>7} {'|err|/sig':>9} "
          f"{'curl':>7} {'load':>7} {'rms_mm':>6} {'frames':>6} {'s':>5}")
    errs = []
    with tempfile.TemporaryDirectory() as d:
        for EI in grid:
            m, why, dt = measure_one(Path(d), float(EI), scale=a.scale, curl=a.curl, models=not a.no_models,
                                     hold=a.hold)
            if m is None:
                print(f"{EI:9.3g} NOT MEASURED: {why} ({dt:.0f} s)")
                errs.append(math.inf)
                continue
            f = m.fit
            e = f.EI / EI - 1.0
            errs.append(abs(e))
            print(f"{EI:9.3g} {f.EI:10.4g} {e:+8.1%} {f.EI_rel_sigma:7.1%} {f.EI_sigma_frames:7.1%} "
                  f"{f.EI_sigma_clamp:7.1%} {abs(e) / max(f.EI_rel_sigma, 1e-12):9.2f} {f.curl:+7.3f} "
                  f"{f.load_ratio:7.3g} {f.rms * 1e3:6.2f} {len(m.frames):6d} {dt:5.0f}", flush=True)
    worst = max(errs)
    print(f"worst |error| {worst:.1%} over EI {a.lo:g} to {a.hi:g} N m^2 (oracle: 15 %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
