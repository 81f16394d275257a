"""pytest plugin for tests/run_suite.py (loaded with ``-p _suite_trace``): every collected, started
and finished test is appended to $DLO_TEST_TRACE, so that a hard crash of the interpreter (an
abort or segfault in native code prints no pytest summary) can be named and the tests not yet
run can be run.

Under pytest-xdist only the controller writes the trace (the workers' reports reach it). A
worker that dies inside a test is written as ``crashed NODEID`` and, since run_suite runs that
test once more in a fresh interpreter and judges it there, is reported as a rerun rather than a
failure (xdist goes on with the other tests on a new worker). Outside run_suite (no
$DLO_TEST_TRACE) a crash stays xdist's failure.
"""
from __future__ import annotations

import os

import pytest


def _worker() -> bool:
    return bool(os.environ.get("PYTEST_XDIST_WORKER"))


def _trace(kind: str, nodeid: str) -> bool:
    path = os.environ.get("DLO_TEST_TRACE")
    if not path or _worker():
        return False
    with open(path, "a") as f:
        f.write(f"{kind} {nodeid}\n")
    return True


def pytest_collection_finish(session):
    for item in session.items:
        _trace("collected", item.nodeid)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_node_collection_finished(node, ids):
    for nodeid in ids:              # every worker reports the same list; run_suite keeps one copy
        _trace("collected", nodeid)


def pytest_runtest_logstart(nodeid, location):
    _trace("start", nodeid)


def pytest_runtest_logfinish(nodeid, location):
    _trace("done", nodeid)


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):
    if not _trace("crashed", crashitem):
        return None
    report.outcome = "rerun"
    report.longrepr = f"{report.longrepr} (run_suite runs it once more in a fresh interpreter)"
    return True


def pytest_report_teststatus(report, config):
    if report.outcome == "rerun":
        return "rerun", "R", "CRASHED, RUN AGAIN"
    return None
