"""pytest plugin for tests/run_suite.py (loaded with ``-p _suite_trace``): every collected, started
and finished test is appended to $DLO_TEST_TRACE, so that a hard crash of the interpreter (an
abort or segfault in native code prints no pytest summary) can be named and the tests not yet
run can be run."""
from __future__ import annotations

import os


def _trace(kind: str, nodeid: str) -> None:
    path = os.environ.get("DLO_TEST_TRACE")
    if path:
        with open(path, "a") as f:
            f.write(f"{kind} {nodeid}\n")


def pytest_collection_finish(session):
    for item in session.items:
        _trace("collected", item.nodeid)


def pytest_runtest_logstart(nodeid, location):
    _trace("start", nodeid)


def pytest_runtest_logfinish(nodeid, location):
    _trace("done", nodeid)
