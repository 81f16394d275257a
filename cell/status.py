"""The operator's live status line and the end-of-run summary (plain text, one line refreshed in place)."""
from __future__ import annotations

import math
import sys

STAGE_NAMES = {0: "-", 1: "I transport", 2: "II tip roll", 3: "III lay"}


def _num(v, fmt: str, none: str = "-") -> str:
    return none if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def status_line(s) -> str:
    """state, stage, progress along the plan, accuracy error vs eps, fps, loop timing, sim/wall time."""
    bar_n = 20
    filled = int(round(max(0.0, min(1.0, s.progress)) * bar_n))
    bar = "#" * filled + "." * (bar_n - filled)
    err = _num(s.error, ".2f")
    eps = _num(s.eps, ".2f")
    if getattr(s, "lockstep", False):
        loop = "lock-step 500 Hz"
    else:
        loop = f"{_num(s.loop_p99_us, '.0f')}us p99" + (f" {s.loop_missed} missed" if s.loop_missed else "")
    return (f"[{s.t:6.1f}s] {s.state:<9} {STAGE_NAMES.get(s.stage, '?'):<11} [{bar}] {100 * s.progress:3.0f}%  "
            f"e {err}/{eps}  {s.fps:4.1f} fps  loop {loop}  rec {s.recoveries}")


class StatusPrinter:
    """Rewrites one terminal line (carriage return) when the output is a TTY, else prints state changes."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_state = None
        self._width = 0

    def __call__(self, s) -> None:
        line = status_line(s)
        if self.tty:
            pad = max(0, self._width - len(line))
            self.stream.write("\r" + line + " " * pad)
            self._width = len(line)
        elif s.state != self._last_state:
            self.stream.write(line + "\n")
        self._last_state = s.state
        self.stream.flush()

    def finish(self) -> None:
        if self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()
        self._width = 0


def summary(res, session_path: str | None) -> str:
    """The end summary: success, time, recoveries, final placement error, the session file."""
    pe = res.placement_error
    lines = [
        f"result      : {'SUCCESS' if res.success else 'FAILED'} ({res.state.value}: {res.reason})",
        f"time        : {res.elapsed:.1f} s (cell clock), {res.frames} frames",
        f"recoveries  : {res.recoveries}",
        f"placement   : tip error {'-' if pe is None or not math.isfinite(pe) else f'{pe * 1000:.1f} mm'}",
    ]
    p = res.placement or {}
    if "flat" in p:
        lines[-1] += (f", flat {'yes' if p['flat'] else 'no'}, slip {p.get('slip', 0.0) * 1000:.2f} mm, "
                      f"fold {'yes' if p.get('folded') else 'no'}")
    lines.append(f"session     : {session_path or '(not recorded)'}")
    return "\n".join(lines)
