"""`dlo-cell replay SESSION.mcap [--report OUT] [--realtime] [--config CFG] [--models DIR] [--accept-models]`.

Re-runs perception and the controller's decisions on the logged frames and
reports where they differ from the logged ones. Exit 0: the replay reproduces
the session; 1: it differs (or the file was incomplete); 2: unreadable, or the
models do not match the session.

Models come only from the configured folder: ``--models DIR``, else
``--config``'s perception.models_dir, else config/cell.yaml's; never from a path
inside the session (a session is input from anywhere, and the segmenter's loader
unpickles). Each file's SHA-256 must be the one the session recorded
(provenance.hashes) before it is loaded; ``--accept-models`` replays with the
folder's files as they are (the differences then say what the new models change).
"""
from __future__ import annotations

import sys
from pathlib import Path

from planning.validate import ConfigError


def configure(parser) -> None:
    parser.add_argument("session", help="session MCAP written by 'dlo-cell run'")
    parser.add_argument("--report", metavar="OUT", help="folder for summary.md/json, errors.png, boxplots.png")
    parser.add_argument("--realtime", action="store_true", help="play the frames back at their logged timing")
    parser.add_argument("--config", help="cell config whose perception.models_dir holds the models "
                                         "(default config/cell.yaml)")
    parser.add_argument("--models", metavar="DIR", help="folder holding regressor.pt / segmenter.pt "
                                                        "(default: the config's perception.models_dir)")
    parser.add_argument("--accept-models", action="store_true",
                        help="replay with the folder's models even where their SHA-256 is not the session's")


def _models_dir(args, cfg):
    """The configured folder: --models, else the config's perception.models_dir (None: no models)."""
    if getattr(args, "models", None):
        d = Path(args.models)
        if not d.is_dir():
            raise ConfigError(f"--models: {d} is not a folder (fix: the folder holding regressor.pt and segmenter.pt)")
        return d
    return cfg.perception.models_dir


def _perception(data, args):
    from cell.config import load_config
    from cell.replay import session_camera
    from vision.model_files import ABSENT, FILES, expected_hashes, file_sha256
    from vision.pipeline import Perception
    cfg_doc = data.provenance.get("config") or {}
    pdoc = cfg_doc.get("perception") if isinstance(cfg_doc, dict) else None
    pdoc = pdoc if isinstance(pdoc, dict) else {}
    cfg = load_config(getattr(args, "config", None))
    if args.config:
        pc = cfg.perception
        window, precision = pc.segment_window, pc.segmenter_precision
    else:
        # a session recorded before perception.segment_window existed saw the whole frame
        window = bool(pdoc.get("segment_window", False))
        # and one recorded before perception.segmenter_precision ran the fp32 graph
        precision = pdoc.get("segmenter_precision", "fp32")
        precision = precision if precision in ("int8", "fp32") else "fp32"
    name = Path(getattr(data, "path", "session")).name
    recorded = expected_hashes((data.provenance.get("hashes") or {}) if isinstance(data.provenance, dict) else {},
                               f"{name}: provenance.hashes")
    accept = bool(getattr(args, "accept_models", False))
    # what the hashes say wins over the session's config; a session that records no hashes at all
    # ran without models only when its config says so
    ran_without = all(recorded[k] == ABSENT for k in FILES) or (
        all(recorded[k] is None for k in FILES) and "models_dir" in pdoc and pdoc["models_dir"] is None)
    if ran_without:
        models, expect = None, {}            # the session's perception had no learned models
    else:
        models = _models_dir(args, cfg)
        if models is None:
            raise ConfigError(f"perception.models_dir: null, but {name} was recorded with models "
                              f"(fix: --models DIR)")
        if not accept and all(recorded[k] is None for k in FILES):
            raise ConfigError(f"{name}: no model hashes recorded (provenance.hashes) to check {models} against "
                              f"(fix: --accept-models to replay with the models in {models})")
        # --accept-models: the folder's files as they are, but a model the session ran without stays out
        expect = {k: v for k, v in recorded.items() if v is not None and (not accept or v == ABSENT)}
    src = f"{name} provenance.hashes"
    try:
        # appearance=[]: only the appearance the session recorded (cell.replay installs it), never a folder's
        perception = Perception(models, session_camera(data), threads=1, segment_window=window,
                                segmenter_precision=precision, model_sha256=expect, model_sha256_source=src,
                                appearance=[])
    except ConfigError as e:
        # one line, with the way out
        raise ConfigError(f"{str(e).split(' (fix:')[0]} (fix: --models DIR holding the session's models, or "
                          f"--accept-models to replay with these)") from None
    logged = recorded["regressor"]
    now = getattr(getattr(perception, "regressor", None), "sha256", None) or (
        file_sha256(Path(models) / "regressor.pt") if models is not None else ABSENT)
    note = "" if logged in (None, now) else (f"the session was recorded with regressor {str(logged)[:12]}..., "
                                              f"replaying with {str(now)[:12]}...: differences are expected")
    return perception, note


def run(args) -> int:
    from cell.replay import replay, write_report
    from cell.session import SessionUnreadable, read_session

    p = Path(args.session)
    try:
        data = read_session(p)
    except SessionUnreadable as e:
        print(f"dlo-cell replay: error: {e} (fix: give a session .mcap written by 'dlo-cell run')", file=sys.stderr)
        return 2
    if not data.complete:
        print(f"dlo-cell replay: warning: {p} is incomplete ({data.problem}); replaying the "
              f"{data.message_count} messages that can be read", file=sys.stderr)
    if "job" not in data.provenance or "loop_params" not in data.provenance:
        print(f"dlo-cell replay: error: {p}: no provenance (job, loop parameters) in the readable part "
              f"(fix: the file's start is damaged; nothing to replay)", file=sys.stderr)
        return 2
    try:
        perception, note = _perception(data, args)
    except ConfigError:
        raise
    except (KeyError, ValueError) as e:
        raise ConfigError(f"{p}: provenance unusable ({e})") from None
    if note:
        print(f"dlo-cell replay: note: {note}", file=sys.stderr)

    def live(fr):
        if args.realtime:
            print(f"\r t {fr.t:7.2f} s  frame {fr.frame:5d}  logged {fr.logged_error:8.3f}  replay "
                  f"{fr.replay_error:8.3f}  {fr.replay_verdict or '-':8s}", end="", file=sys.stderr)

    res = replay(data, perception, realtime=args.realtime, on_frame=live)
    if args.realtime:
        print(file=sys.stderr)
    res.model_note = note
    diffs = res.differences
    acted = sum(1 for f in res.frames if f.logged_verdict is not None)
    print(f"replayed {len(res.frames)} frames ({acted} decisions) of {p}")
    causes = res.recovery_causes()
    print(f"recoveries: {len(causes)} logged; closed-loop verdicts: logged {len(res.recoveries('logged'))}, "
          f"replayed {len(res.recoveries('replay'))}")
    for t, cause in causes:
        print(f"  t {t:8.3f} s: {cause}")
    if diffs:
        print(f"{len(diffs)} frame(s) differ; first ones:")
        for f in diffs[:10]:
            print(f"  t {f.t:8.3f} s frame {f.frame}: logged {f.logged_verdict} {f.logged_error:.4g}  "
                  f"replayed {f.replay_verdict} {f.replay_error:.4g}")
    else:
        print("the replay reproduces every logged decision")
    if res.missing_images:
        print(f"{res.missing_images} estimate(s) had no logged image (skipped)")
    if args.report:
        s = write_report(res, args.report, p.name)
        print(f"report: {Path(args.report) / 'summary.md'} ({s['frames']} frames, plots errors.png, boxplots.png)")
    return 0 if not diffs and data.complete else 1
