"""`dlo-cell measure JOB.yaml [--dry-run] [--config CFG] [--log SESSION.mcap] [--yes]`.

Measures the held strip's bending stiffness on the cell (cell/measure_stiffness.py): connect,
home and load as `dlo-cell run` does, hold the strip as a cantilever one way and the other in
front of the camera, fit EI and the natural curl to the sag. Prints EI +- 1 sigma (the scatter
between frames, a block jackknife, and the clamp pose's doubt), the curl and the load ratio; the session records ``stiffness_measured``. The arm ends at the load pose with
the strip held. Exit status: 0 measured, 1 not measured (the reason is printed), 2 bad input.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from planning.validate import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def configure(parser) -> None:
    parser.add_argument("job", help="job YAML (config/jobs/*.yaml): the strip's profile (w from its density "
                                    "and cross-section), the start pose LOAD uses")
    parser.add_argument("--dry-run", action="store_true", help="measure on the mock cell (config/mock.yaml)")
    parser.add_argument("--config", help="cell config YAML (default config/cell.yaml, or config/mock.yaml with "
                                         "--dry-run)")
    parser.add_argument("--log", help="session MCAP path (default runs/JOB-measure-YYYYmmdd-HHMMSS.mcap)")
    parser.add_argument("--yes", action="store_true", help="do not ask before the first motion")
    parser.add_argument("--hold", type=float, default=1.0, help="seconds of frames per cantilever pose (default 1)")
    parser.add_argument("--seed", type=int, help="seed of the simulated strip's model error (dry run)")
    parser.add_argument("--json", action="store_true", help="print the measurement as one JSON line")


def run(args) -> int:
    import dataclasses
    import json

    from cell.build import build_parts
    from cell.commands.run import _confirm_tty, _recover_unfinished, provenance
    from cell.config import load_config
    from cell.measure_stiffness import run_measurement
    from cell.runtime import CellRun
    from cell.session import SessionWriter, check_session_path, session_path
    from planning.job import load_job

    if not (0.2 <= float(args.hold) <= 10.0):
        raise ConfigError(f"--hold: {args.hold:g} s (fix: 0.2 to 10 s of frames per pose)")
    job = load_job(args.job)
    cfg = load_config(args.config, dry_run=args.dry_run)
    if args.seed is not None and cfg.sim is not None:
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, seed=int(args.seed)))
    realtime = cfg.robot.get("type") != "mock"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    log = Path(args.log) if args.log else session_path(ROOT / "runs", f"{job.name}-measure", stamp)
    if log.suffix != ".mcap":
        raise ConfigError(f"--log: {log} must end in .mcap (fix: --log runs/NAME.mcap)")
    check_session_path(log)
    _recover_unfinished(log.parent, log)
    parts = session = None
    try:
        parts = build_parts(job, cfg, realtime=realtime)
        if cfg.robot.get("type") == "ur_rtde":
            try:
                parts.robot.connect()
            except ConnectionError as e:
                raise ConfigError(f"robot.host: cannot connect to {cfg.robot.get('host')} ({e}) "
                                  f"(fix: check the network and that remote control is enabled)") from None
        args.wire = False
        args.realtime = realtime
        prov = provenance(job, cfg, args, parts)
        prov["command"] = ["dlo-cell", "measure", *sys.argv[2:]] if sys.argv[1:2] == ["measure"] else sys.argv
        session = SessionWriter(log, prov, flush_s=cfg.session.flush_s, image_format=cfg.session.image_format)
        confirm = None if (args.yes or args.dry_run) else _confirm_tty
        cell = CellRun(job, cfg, parts, session, realtime=realtime, confirm=confirm)
        session.on_error = lambda e: cell.request_stop(session.failure)
        if not hasattr(parts.perception, "segmenter_for"):
            # the live perception runs in a child process (the wall-clock cell): the same verified
            # models in this process for the measurement's own segmentation
            from cell.build import model_expectations
            from vision.pipeline import Perception
            exp, src = model_expectations(cfg)
            cell.measure_segmenter = Perception(
                cfg.perception.models_dir, parts.camera_model, threads=1, model_sha256=exp, model_sha256_source=src,
                segmenter_precision=cfg.perception.segmenter_precision).segmenter_for(job)
        res = run_measurement(cell, L_f=None, hold_s=float(args.hold))
    finally:
        try:
            if session is not None:
                session.close()
        finally:
            if parts is not None:
                parts.close()
    m = res.measurement
    where = str(session.path if session is not None else log)
    if m is None:
        print(f"dlo-cell measure: NOT MEASURED ({res.state}): {res.reason}\nsession: {where}")
        return 1
    f = m.fit
    if args.json:
        print(json.dumps(m.to_dict(), default=float))
    curl = (f"curl {f.curl:+.3f} +- {f.curl_sigma:.3f} rad" if f.curl_resolved
            else f"curl unresolved (load ratio {f.load_ratio:.0f} >= {f.CURL_RESOLVED_BELOW:.0f}: the strip hangs "
                 f"too soft to show it)")
    print(f"EI {f.EI:.4g} N m^2 +- {100 * f.EI_rel_sigma:.1f} % (1 sigma: frames {100 * f.EI_sigma_frames:.1f} %, "
          f"clamp {100 * f.EI_sigma_clamp:.1f} %; profile {m.EI_profile:.4g}); {curl}; "
          f"load ratio w L_f^3/EI {f.load_ratio:.3g} (w {m.w:.3g} N/m, L_f {m.L_f * 1e3:.1f} mm); "
          f"fit rms {f.rms * 1e3:.2f} mm over {f.n_points} points from {len(m.frames)} frames "
          f"({len(m.rejected)} unusable)\nsession: {where}")
    return 0
