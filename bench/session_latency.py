"""Perception latency as a recorded session saw it: frame to estimate (the cell's view, which holds
the vision process's queueing and transfer) and perception's own step, per session.

    .venv/bin/python bench/session_latency.py SESSION.mcap [...]

Reads ``/vision/estimate`` (``latency``: the estimate's arrival less the frame's time;
``timings.total``: Perception.process in the vision process).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cell.session import SessionUnreadable, read_session  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+")
    a = ap.parse_args()
    for p in a.sessions:
        try:
            data = read_session(p)
        except (SessionUnreadable, OSError) as e:
            print(f"{p}: unreadable ({e})", file=sys.stderr)
            return 2
        est = [m for _, m in data.topic("/vision/estimate")]
        lat = np.array([float(m.get("latency", np.nan)) for m in est], float) * 1000
        step = np.array([float((m.get("timings") or {}).get("total", np.nan)) for m in est], float) * 1000
        if not np.isfinite(lat).any():
            print(f"{p}: no estimates with a latency")
            continue
        print(f"{p}: {len(est)} estimates; frame to estimate p50 {np.nanmedian(lat):.0f} ms, p95 "
              f"{np.nanquantile(lat, 0.95):.0f} ms, max {np.nanmax(lat):.0f} ms; perception step mean "
              f"{np.nanmean(step):.1f} ms, p95 {np.nanquantile(step, 0.95):.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
