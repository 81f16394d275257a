"""`dlo-cell run JOB.yaml [--dry-run] [--config CFG] [--log SESSION.mcap] [--realtime] [--yes] [--wire]`.

Runs one placement job: connect checks, a confirmation before the first motion
(real cell, unless --yes), the supervisor's states with a live status line,
and an end summary. Ctrl-C brings the arm to rest with ruckig, closes the
session file and exits 130; SIGTERM and SIGHUP do the same and exit 143 / 129
(128 + the signal); a second signal during that stop is ignored until the arm
is at rest. Before the cell runs (building, connecting), SIGTERM/SIGHUP end the
command like a Ctrl-C there (the parts are closed, the controller stops).
Exit status: 0 success, 1 the job failed (FAULT, ABORT, or a placement outside
tolerance), 2 bad input, 128 + the signal after a stop signal.
"""
from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

from planning.validate import ConfigError

ROOT = Path(__file__).resolve().parents[2]
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def configure(parser) -> None:
    parser.add_argument("job", help="job YAML (config/jobs/*.yaml)")
    parser.add_argument("--dry-run", action="store_true", help="run on the mock cell (config/mock.yaml by default)")
    parser.add_argument("--config", help="cell config YAML (default config/cell.yaml, or config/mock.yaml with "
                                         "--dry-run)")
    parser.add_argument("--log", help="session MCAP path (default runs/JOB-YYYYmmdd-HHMMSS.mcap)")
    parser.add_argument("--realtime", action="store_true", help="run on the wall clock: control, vision and "
                                                                "supervisor in their own threads")
    parser.add_argument("--yes", action="store_true", help="do not ask before the first motion")
    parser.add_argument("--wire", action="store_true", help="with --dry-run: start the loopback UR simulator and "
                                                            "drive it with the real ur_rtde driver")
    parser.add_argument("--seed", type=int, help="seed of the simulated strip's model error (dry run)")
    parser.add_argument("--quiet", action="store_true", help="no live status line")


def _recover_unfinished(folder: Path, skip: Path) -> None:
    """An unfinished session (a crashed or killed run) is recovered the next time the tool sees it."""
    from cell.session import has_footer, recover_session
    if not folder.is_dir():
        return
    for p in sorted(folder.glob("*.mcap")):
        if p.resolve() == skip.resolve() or has_footer(p):
            continue
        try:
            rec = recover_session(p)
        except Exception as e:
            print(f"dlo-cell run: warning: {p}: unfinished session could not be recovered ({e})", file=sys.stderr)
            continue
        if rec is not None:
            print(f"dlo-cell run: recovered unfinished session {p} ({rec.messages} messages; original kept as "
                  f"{rec.backup.name})", file=sys.stderr)


def _confirm_tty(question: str) -> bool:
    if not sys.stdin.isatty():
        raise ConfigError(f"confirmation needed ({question}) but stdin is not a terminal (fix: pass --yes)")
    ans = input(f"\n{question} -- continue? [y/N] ").strip().lower()
    return ans in ("y", "yes")


def provenance(job, cfg, args, parts) -> dict:
    from cell.session import git_commit, package_versions
    from planning.job import job_to_dict
    job_text = Path(args.job).read_text() if Path(args.job).is_file() else ""
    return {
        "job": job_to_dict(job), "job_yaml": job_text, "job_path": str(args.job),
        "config": cfg.raw, "config_path": cfg.source,
        "git_commit": git_commit(), "packages": package_versions(),
        "command": ["dlo-cell", "run", *sys.argv[2:]] if sys.argv[1:2] == ["run"] else sys.argv,
        "dry_run": bool(args.dry_run), "realtime": parts.wire is not None, "wire": bool(args.wire),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **parts.provenance,
    }


def run(args) -> int:
    from cell.build import build_parts
    from cell.config import load_config
    from cell.runtime import CellRun
    from cell.session import SessionWriter
    from cell.status import StatusPrinter, summary
    from planning.job import load_job

    if args.wire and not args.dry_run:
        raise ConfigError("--wire: only with --dry-run (fix: add --dry-run; the real cell already uses ur_rtde)")
    job = load_job(args.job)
    cfg = load_config(args.config, dry_run=args.dry_run)
    if args.seed is not None and cfg.sim is not None:
        import dataclasses
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, seed=int(args.seed)))
    sim = None
    # the lab cell's arm moves on the wall clock (its driver in the control process); the mock cell
    # runs lock-step unless --realtime / --wire ask for the wall clock
    realtime = bool(args.realtime or args.wire or cfg.robot.get("type") != "mock")
    if args.wire:
        # the real ur_rtde driver against the loopback controller simulator (wall clock only); the
        # simulator's TCP is the planner's (planning.ur5e.flange_T_tcp_for(gripper))
        import dataclasses

        from drivers.ursim.process import start_simulator
        from planning.ur5e import ROBOTIQ_2F85_TCP_Z
        depth = float(getattr(cfg.geometry.gripper, "tcp_depth", 0.0))
        sim = start_simulator(None, tcp_offset=[0.0, 0.0, ROBOTIQ_2F85_TCP_Z - depth, 0.0, 0.0, 0.0],
                              noisy=False, unlock_delay_s=0.5)
        cfg = dataclasses.replace(cfg, robot={"type": "ur_rtde", "host": sim.host})
        print(f"dlo-cell run: UR simulator on {sim.host} (log {sim.log_path})", file=sys.stderr)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    from cell.session import check_session_path, session_path
    # the job's name is sanitised into one file-name component ('../x', '/etc/x' stay in runs/)
    log = Path(args.log) if args.log else session_path(ROOT / "runs", job.name, stamp)
    if log.suffix != ".mcap":
        raise ConfigError(f"--log: {log} must end in .mcap (fix: --log runs/NAME.mcap)")
    check_session_path(log)     # one line now, not a traceback after the cell is built
    _recover_unfinished(log.parent, log)
    parts = None
    session = None
    stops = {"n": 0, "signum": 0}
    live = {"cell": None, "closing": False}

    def on_stop_signal(signum, frame):
        # SIGTERM (timeout, systemd, a container stop) and SIGHUP (the terminal closed) are a Ctrl-C:
        # the run loop brings the arm to rest and the session is closed with its footer; a second
        # signal during that stop (or while the session closes) only asks again
        stops["n"] += 1
        if not stops["signum"]:
            stops["signum"] = signum
        cell = live["cell"]
        if cell is not None:
            cell.request_stop("operator stop (Ctrl-C)" if signum == signal.SIGINT
                              else f"stopped by {signal.Signals(signum).name}")
        elif not live["closing"]:
            raise KeyboardInterrupt     # still building or connecting: unwind, the parts are closed below

    old = {sig: signal.signal(sig, on_stop_signal) for sig in STOP_SIGNALS}
    try:
        parts = build_parts(job, cfg, realtime=realtime, wire=bool(args.wire))
        if cfg.robot.get("type") == "ur_rtde":
            # ur_rtde's constructors hold the GIL: connect before any thread of ours starts (with
            # --wire this starts the control process, which builds and connects the driver)
            try:
                parts.robot.connect()
            except ConnectionError as e:
                raise ConfigError(f"robot.host: cannot connect to {cfg.robot.get('host')} ({e}) "
                                  f"(fix: check the network and that remote control is enabled)") from None
        session = SessionWriter(log, provenance(job, cfg, args, parts), flush_s=cfg.session.flush_s,
                                image_format=cfg.session.image_format)
        printer = None if args.quiet else StatusPrinter()
        confirm = None if (args.yes or args.dry_run) else _confirm_tty
        cell = CellRun(job, cfg, parts, session, realtime=realtime, confirm=confirm, on_status=printer)
        # a session that cannot be written (a full disk) stops the run at once: the arm to rest
        session.on_error = lambda e: cell.request_stop(session.failure)
        live["cell"] = cell
        if stops["n"]:                   # a signal while the cell was being built
            live["cell"].request_stop("operator stop (Ctrl-C)" if stops["signum"] == signal.SIGINT
                                      else f"stopped by {signal.Signals(stops['signum']).name}")
        try:
            res = cell.run()
        finally:
            live["cell"], live["closing"] = None, True
            if printer is not None:
                printer.finish()
    except KeyboardInterrupt:
        if not stops["signum"] or stops["signum"] == signal.SIGINT:
            raise
        print(f"dlo-cell run: stopped by {signal.Signals(stops['signum']).name} before the run started",
              file=sys.stderr)
        return 128 + int(stops["signum"])
    finally:
        live["closing"] = True
        try:
            if session is not None:
                session.close()
            if parts is not None:
                parts.close()
            if sim is not None:
                sim.stop()
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)
    print(summary(res, str(session.path if session is not None else log)))
    if stops["n"]:
        return 128 + int(stops["signum"])         # 130 Ctrl-C, 143 SIGTERM, 129 SIGHUP
    return 0 if res.success else 1
