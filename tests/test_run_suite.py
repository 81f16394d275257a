"""tests/run_suite.py: a hard crash of the test interpreter is named and the rest still runs."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

RUNNER = Path(__file__).resolve().parent / "run_suite.py"

CASES = '''
import os, pathlib
MARK = pathlib.Path(__file__).with_name("crashed-once")

def test_before():
    pass

def test_aborts_once():
    if os.environ.get("CRASH") == "always" or not MARK.exists():
        MARK.write_text("x")
        os.abort()              # a native abort: no pytest summary

def test_after():
    pass
'''


def _run(tmp_path, crash: str, body: str = CASES):
    (tmp_path / "test_cases.py").write_text(body)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")     # not the project's settings
    return subprocess.run([sys.executable, str(RUNNER), "test_cases.py", "-q", "-p", "no:cacheprovider"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**_env(), "CRASH": crash})


def _env():
    import os
    # not this run's trace, nor its xdist worker's identity (the plugin would take the child for a worker)
    return {k: v for k, v in os.environ.items() if k != "DLO_TEST_TRACE" and not k.startswith("PYTEST_XDIST")}


def test_a_crash_is_named_and_the_rest_runs_once_more(tmp_path):
    r = _run(tmp_path, "once")
    out = r.stdout + r.stderr
    assert "died by SIGABRT while running" in out and "test_aborts_once" in out, out
    assert "1 of 3 tests had finished" in out, out
    assert "2 passed" in out and r.returncode == 0, out


def test_a_crash_that_repeats_fails_the_suite(tmp_path):
    r = _run(tmp_path, "always")
    out = r.stdout + r.stderr
    assert "died again by SIGABRT" in out and r.returncode == 1, out


def test_a_plain_failure_is_not_run_again(tmp_path):
    r = _run(tmp_path, "once", "def test_fails():\n    assert False\n")
    out = r.stdout + r.stderr
    assert r.returncode == 1 and "run_suite" not in out and "1 failed" in out, out


PARALLEL = '''
import os, pathlib, pytest
HERE = pathlib.Path(__file__).parent

def test_fine_a():
    pass

def test_worker_dies_once():
    mark = HERE / "died-once"
    if os.environ.get("CRASH") == "always" or not mark.exists():
        mark.write_text("x")
        os.abort()

@pytest.mark.serial
def test_serial_runs_alone():
    (HERE / "serial-worker").write_text(os.environ.get("PYTEST_XDIST_WORKER", "none"))
'''


def _run_parallel(tmp_path, crash: str, *extra):
    (tmp_path / "test_cases.py").write_text(PARALLEL)
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    serial: alone\n")
    return subprocess.run([sys.executable, str(RUNNER), "--workers", "2", *extra, "test_cases.py", "-q",
                           "-p", "no:cacheprovider"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=180, env={**_env(), "CRASH": crash})


def test_workers_run_the_serial_tests_alone_and_a_dead_worker_s_test_once_more(tmp_path):
    r = _run_parallel(tmp_path, "once")
    out = r.stdout + r.stderr
    assert "a test worker died in test_cases.py::test_worker_dies_once" in out, out
    assert r.returncode == 0, out
    # the serial test ran in the second phase, in the runner's own interpreter (not a worker)
    assert (tmp_path / "serial-worker").read_text() == "none", out


def test_a_worker_crash_that_repeats_fails_the_suite(tmp_path):
    r = _run_parallel(tmp_path, "always")
    out = r.stdout + r.stderr
    assert "died again by SIGABRT" in out and r.returncode == 1, out


def test_a_bad_worker_count_is_one_line_and_exit_2(tmp_path):
    r = subprocess.run([sys.executable, str(RUNNER), "--workers", "two"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60, env=_env())
    assert r.returncode == 2 and "--workers 'two'" in r.stderr and "Traceback" not in r.stderr, r.stderr
