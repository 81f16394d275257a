"""``make test``: the pytest suite, with a named report (and one second chance) for a hard crash.

    .venv/bin/python tests/run_suite.py [--workers N|auto] [pytest arguments]   (from the repository root)

A native abort or segfault inside the test interpreter (ur_rtde's, torch's or another extension's
threads) kills pytest with no summary; CI then shows only the end of a stack dump. This runs
pytest in a child with a progress trace (tests/_suite_trace.py) and, if the child dies by a signal,
says which test was running and runs that test and every test not yet run once more in a fresh
interpreter. The crash is reported either way; the exit code is the second run's (0 only if
everything it ran passed). Test failures are never re-run: pytest's own exit code is returned.

``--workers N`` (``auto``: one per CPU, at most 4) runs the suite in two phases: the tests not
marked ``serial`` on N pytest-xdist workers (one file per worker at a time, so module fixtures are
built once), then the ``serial`` ones (wall-clock bound: they get the CPU to themselves,
tests/conftest.py says which) in one interpreter. A worker that dies in a test is named and that
test runs once more in a fresh interpreter. Without pytest-xdist, or with one CPU, it is the
single run above.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path


def _read(trace: Path) -> tuple[list[str], list[str], set[str], list[str]]:
    collected, started, done, crashed = {}, [], set(), {}
    if trace.exists():
        for line in trace.read_text().splitlines():
            kind, _, nodeid = line.partition(" ")
            if kind == "collected":
                collected[nodeid] = None        # xdist: each worker reports the whole list
            elif kind == "start":
                started.append(nodeid)
            elif kind == "done":
                done.add(nodeid)
            elif kind == "crashed":
                crashed[nodeid] = None
    return list(collected), started, done, list(crashed)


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


def _once_more(nodeids: list[str], trace: Path, tmp: str) -> int | None:
    """``nodeids`` in a fresh interpreter: its exit code, or None when it died again."""
    args_file = Path(tmp) / "rest.args"
    args_file.write_text("\n".join(nodeids) + "\n")
    rc = _pytest([f"@{args_file}"], trace)
    sig = _signal_name(rc)
    if sig is not None:
        _, started, _, _ = _read(trace)
        print(f"run_suite: died again by {sig} while running "
              f"{started[-1] if started else '(before the first test)'}", flush=True)
        return None
    return rc


def _second_chance(nodeids: list[str], trace: Path, tmp: str, what: str) -> int:
    """``nodeids`` once more in a fresh interpreter: its exit code (1 when it died again)."""
    rc = _once_more(nodeids, trace, tmp)
    if rc is None:
        return 1
    print(f"run_suite: the second run exited {rc}; {what} is a crash to investigate (not a test "
          f"failure)", flush=True)
    return rc


def _run(argv: list[str], tmp: str, label: str) -> int:
    trace = Path(tmp) / f"trace-{label}"
    rc = _pytest(argv, trace)
    collected, started, done, crashed = _read(trace)
    sig = _signal_name(rc)
    if sig is not None:
        running = started[-1] if started else "(before the first test)"
        print(f"\nrun_suite: the test interpreter died by {sig} while running {running} "
              f"({len(done)} of {len(collected)} tests had finished)", flush=True)
        rest = [n for n in collected if n not in done]
        if not rest:
            return 1
        print(f"run_suite: running that test and the {len(rest) - 1} not yet run once more, "
              f"in a fresh interpreter", flush=True)
        return _second_chance(rest, trace, tmp, f"the first run's {sig} in {running}")
    if crashed:
        print(f"\nrun_suite: a test worker died in {', '.join(crashed)}; running "
              f"{'it' if len(crashed) == 1 else 'them'} once more, in a fresh interpreter", flush=True)
        return _combine(rc, _second_chance(crashed, trace, tmp, "the worker's death"))
    return rc


def _combine(*rcs: int) -> int:
    """One exit code for several pytest runs: the first failure's, else 0 (5, nothing collected,
    only when every run collected nothing)."""
    bad = [rc for rc in rcs if rc not in (0, 5)]
    if bad:
        return bad[0]
    return 5 if all(rc == 5 for rc in rcs) else 0


def _workers(argv: list[str]) -> tuple[int, list[str]]:
    if "--workers" not in argv:
        return 1, argv
    i = argv.index("--workers")
    if i + 1 >= len(argv):
        print("run_suite: --workers needs a value: a number or auto", file=sys.stderr)
        raise SystemExit(2)
    value, rest = argv[i + 1], argv[:i] + argv[i + 2:]
    if value == "auto":
        return max(1, min(4, os.cpu_count() or 1)), rest
    if not value.isdigit() or int(value) < 1:
        print(f"run_suite: --workers {value!r}: give a number of workers >= 1 or auto", file=sys.stderr)
        raise SystemExit(2)
    return int(value), rest


def _have_xdist() -> bool:
    try:
        import xdist  # noqa: F401
    except ImportError:
        return False
    return True


def main(argv: list[str]) -> int:
    workers, argv = _workers(argv)
    with tempfile.TemporaryDirectory(prefix="dlo-cell-tests-") as tmp:
        if workers <= 1 or not _have_xdist():
            return _run(argv, tmp, "all")
        print(f"run_suite: {workers} workers for the tests not marked serial, then the serial ones "
              f"alone", flush=True)
        a = _run(["-n", str(workers), "--dist", "loadfile", "-m", "not serial", *argv], tmp, "parallel")
        print("run_suite: the serial tests (wall-clock bound), alone", flush=True)
        b = _run(["-m", "serial", *argv], tmp, "serial")
        return _combine(a, b)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
