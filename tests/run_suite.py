"""``make test``: the pytest suite, with a named report (and one second chance) for a hard crash.

    .venv/bin/python tests/run_suite.py [pytest arguments]      (from the repository root)

A native abort or segfault inside the test interpreter (ur_rtde's, torch's or another extension's
threads) kills pytest with no summary; CI then shows only the end of a stack dump. This runs
pytest in a child with a progress trace (tests/_suite_trace.py) and, if the child dies by a signal,
says which test was running and runs that test and every test not yet run once more in a fresh
interpreter. The crash is reported either way; the exit code is the second run's (0 only if
everything it ran passed). Test failures are never re-run: pytest's own exit code is returned.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

def _read(trace: Path) -> tuple[list[str], list[str], set[str]]:
    collected, started, done = [], [], set()
    if trace.exists():
        for line in trace.read_text().splitlines():
            kind, _, nodeid = line.partition(" ")
            if kind == "collected":
                collected.append(nodeid)
            elif kind == "start":
                started.append(nodeid)
            elif kind == "done":
                done.add(nodeid)
    return collected, started, done


def _signal_name(rc: int) -> str | None:
    """The signal that ended the child (subprocess gives -N; a shell wrapper 128+N)."""
    n = -rc if rc < 0 else rc - 128 if rc > 128 else 0
    if n <= 0:
        return None
    try:
        return signal.Signals(n).name
    except ValueError:
        return f"signal {n}"


def _pytest(args: list[str], trace: Path) -> int:
    here = str(Path(__file__).resolve().parent)        # where the trace plugin lives
    path = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH", "")) if p)
    env = dict(os.environ, DLO_TEST_TRACE=str(trace), PYTHONPATH=path)
    trace.write_text("")
    return subprocess.call([sys.executable, "-m", "pytest", "-p", "_suite_trace", *args], env=env)


def main(argv: list[str]) -> int:
    with tempfile.TemporaryDirectory(prefix="dlo-cell-tests-") as tmp:
        trace = Path(tmp) / "trace"
        rc = _pytest(argv, trace)
        sig = _signal_name(rc)
        if sig is None:
            return rc
        collected, started, done = _read(trace)
        running = started[-1] if started else "(before the first test)"
        print(f"\nrun_suite: the test interpreter died by {sig} while running {running} "
              f"({len(done)} of {len(collected)} tests had finished)", flush=True)
        rest = [n for n in collected if n not in done]
        if not rest:
            return 1
        args_file = Path(tmp) / "rest.args"
        args_file.write_text("\n".join(rest) + "\n")
        print(f"run_suite: running that test and the {len(rest) - 1} not yet run once more, "
              f"in a fresh interpreter", flush=True)
        rc2 = _pytest([f"@{args_file}"], trace)
        sig2 = _signal_name(rc2)
        if sig2 is not None:
            _, started2, _ = _read(trace)
            print(f"run_suite: died again by {sig2} while running "
                  f"{started2[-1] if started2 else '(before the first test)'}", flush=True)
            return 1
        print(f"run_suite: the second run exited {rc2}; the first run's {sig} in {running} is "
              f"a crash to investigate (not a test failure)", flush=True)
        return rc2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
