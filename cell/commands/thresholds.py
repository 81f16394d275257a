"""`dlo-cell thresholds SESSION.mcap ...`: thresholds.yaml from nominal placements (cell.session_thresholds)."""
from __future__ import annotations

from pathlib import Path

from planning.validate import ConfigError


def configure(parser) -> None:
    parser.add_argument("sessions", nargs="+", help="session MCAP files of placements that went as they should")
    parser.add_argument("--out", required=True, help="thresholds.yaml to write (e.g. models/thresholds.yaml)")
    parser.add_argument("--n-frames", type=int, default=3, help="N: consecutive frames above eps that ask for a recovery")
    parser.add_argument("--margin", type=float, default=1.25,
                        help="eps = this times the level none of the sessions would have recovered at")
    parser.add_argument("--elastica-min-k", type=float, default=None,
                        help="the loop's perception.elastica_min_k (default: the sessions' own)")


def run(args) -> int:
    from cell.session import SessionUnreadable, read_session
    from cell import session_thresholds as st

    runs, mink = [], set()
    for p in args.sessions:
        path = Path(p)
        if not path.is_file():
            raise ConfigError(f"sessions: no file {path} (fix: name recorded session .mcap files)")
        try:
            data = read_session(path)
        except SessionUnreadable as e:
            raise ConfigError(f"sessions: {path}: {e} (fix: name recorded session .mcap files)") from None
        s = st.session_errors(data, str(path))
        if len(s.errors) == 0:
            raise ConfigError(f"sessions: {path} holds no decided frames (fix: a session that reached stage I)")
        perc = ((data.provenance.get("config") or {}).get("perception") or {})
        mink.add(float(perc.get("elastica_min_k", 0.0)))
        runs.append(s)
    if args.elastica_min_k is None and len(mink) > 1:
        raise ConfigError(f"sessions: recorded with elastica_min_k {sorted(mink)} (fix: --elastica-min-k)")
    k_min = args.elastica_min_k if args.elastica_min_k is not None else next(iter(mink))
    thr = st.derive(runs, n_frames=args.n_frames, margin=args.margin, elastica_min_k=k_min)
    thr.stats["session_dirs"] = sorted({str(Path(p).parent) for p in args.sessions})
    out = thr.save(args.out)
    s = thr.stats
    print(f"{s['sessions']} sessions, {s['frames']} decided frames; weights "
          + ", ".join(f"{k} {v:.4g}" for k, v in thr.weights.items())
          + f"; eps {thr.eps:.3f} (= {args.margin:g} x {thr.eps / args.margin:.3f}, the level no session would have "
            f"recovered at with N = {thr.n_frames}); weighted error p95 {s['weighted_p95']:.3f}, max "
            f"{s['weighted_max']:.3f}; regressor {thr.model_sha256[:12]}... -> {out}")
    return 0
