"""Session MCAP: write/read round trip, Foxglove payloads, SIGKILL recovery, damaged files."""
from __future__ import annotations

import base64
import errno
import os
import threading
import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from cell.session import (
    SessionFileError,
    SessionInUse,
    SessionUnreadable,
    SessionWriter,
    has_footer,
    package_versions,
    read_session,
    recover_session,
    safe_name,
    session_in_use,
    session_path,
)

ROOT = Path(__file__).resolve().parent.parent


def _write(path, n=200, flush_s=0.05):
    prov = {"job": {"name": "default", "dlo": {"length": 0.2}}, "git_commit": "abc123", "note": "42"}
    with SessionWriter(path, prov, flush_s=flush_s) as w:
        for i in range(n):
            w.write("/robot/state", i * 0.002, {"q": np.arange(6) * 0.1 + i, "i": i})
        w.log(0.1, "warning", "recovery 1: e=3.2 > 2.0")
        w.image(0.2, b"\xff\xd8jpegbytes", "jpeg")
        w.shapes(0.2, np.zeros((101, 3)), np.ones((101, 3)))
        w.transform(0.2, "base", "tcp", np.eye(4))
    return prov


def test_round_trip_and_foxglove_payloads(tmp_path):
    p = tmp_path / "s.mcap"
    prov = _write(p)
    assert has_footer(p)
    d = read_session(p)
    assert d.complete and d.problem == ""
    assert d.provenance == prov          # values come back with their types ("42" stays a string)
    st = d.topic("/robot/state")
    assert [m["i"] for _, m in st] == list(range(200))
    assert st[10][0] == pytest.approx(0.02)
    assert st[3][1]["q"] == pytest.approx(list(np.arange(6) * 0.1 + 3))
    (t, img), = d.topic("/camera/image")
    assert base64.b64decode(img["data"]) == b"\xff\xd8jpegbytes" and img["format"] == "jpeg"
    assert img["timestamp"] == {"sec": 0, "nsec": 200_000_000}
    (_, log), = d.topic("/log")
    assert log["level"] == 3 and "recovery" in log["message"]
    (_, scene), = d.topic("/plane/shapes")
    assert [e["id"] for e in scene["entities"]] == ["planned", "observed"]
    assert len(scene["entities"][0]["lines"][0]["points"]) == 101
    (_, tf), = d.topic("/tf")
    assert tf["rotation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    # the standard reader sees Foxglove schemas in JSON encoding
    with open(p, "rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        names = {s.name for s in summ.schemas.values()}
        assert {"foxglove.CompressedImage", "foxglove.SceneUpdate", "foxglove.FrameTransform",
                "foxglove.Log"} <= names
        assert all(c.message_encoding == "json" for c in summ.channels.values())
        assert summ.statistics.chunk_count >= 1


def test_unknown_topic_is_refused(tmp_path):
    with SessionWriter(tmp_path / "s.mcap", {}) as w, pytest.raises(KeyError):
        w.write("/nope", 0.0, {})


def test_provenance_defaults():
    v = package_versions()
    assert v["mcap"] != "absent" and v["numpy"] != "absent"


_KILLED = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    from cell.session import SessionWriter
    w = SessionWriter({path!r}, {{"job": "killed"}}, flush_s=0.05)
    i = 0
    while True:
        w.write("/robot/state", i * 0.002, {{"i": i}})
        i += 1
        if i % 50 == 0:
            time.sleep(0.01)
""")


def test_sigkill_leaves_a_file_that_is_read_and_recovered(tmp_path):
    p = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED.format(root=str(ROOT), path=str(p))])
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not p.exists() or p.stat().st_size < 20_000):
            time.sleep(0.05)
        # the live writer holds the file: a recovery now (another run starting) leaves it alone
        assert session_in_use(p)
        before = p.stat().st_size
        with pytest.raises(SessionInUse):
            recover_session(p)
        assert proc.poll() is None and not (tmp_path / "killed.mcap.unfinished").exists()
        assert p.stat().st_size >= before
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not session_in_use(p)     # the kernel dropped the dead writer's lock
    assert not has_footer(p)
    with open(p, "rb") as f:  # the standard seeking reader gives up on it
        with pytest.raises(Exception):
            list(make_reader(f).iter_messages())
    d = read_session(p)
    assert not d.complete and "footer" in d.problem or "unreadable" in d.problem
    idx = [m["i"] for _, m in d.topic("/robot/state")]
    assert len(idx) > 100 and idx == list(range(len(idx)))   # whole chunks, in order, no gaps
    assert d.provenance == {"job": "killed"}
    rec = recover_session(p)
    assert rec is not None and rec.messages == len(idx) and rec.backup.exists()
    assert has_footer(p)
    with open(p, "rb") as f:
        r = make_reader(f)
        assert r.get_summary().statistics.message_count == len(idx)
    d2 = read_session(p)
    assert d2.complete and [m["i"] for _, m in d2.topic("/robot/state")] == idx
    assert recover_session(p) is None     # a valid file is left alone


def test_corrupt_middle_keeps_the_readable_prefix(tmp_path):
    p = tmp_path / "c.mcap"
    with SessionWriter(p, {"job": "x"}, flush_s=0.01) as w:
        for i in range(400):
            w.write("/robot/state", i * 0.01, {"i": i})
            if i % 100 == 99:
                time.sleep(0.05)   # several chunks
    with open(p, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 3
    bad = chunks[len(chunks) // 2]
    raw = bytearray(p.read_bytes())
    cut = bad.chunk_start_offset + bad.chunk_length // 2   # inside a chunk's compressed data
    raw[cut:cut + 16] = bytes(16)
    p.write_bytes(bytes(raw[: len(raw) - 40]))  # and no footer
    d = read_session(p)
    assert not d.complete and d.problem
    idx = [m["i"] for _, m in d.topic("/robot/state")]
    assert 0 < len(idx) < 400 and idx == list(range(len(idx)))


def test_not_an_mcap_is_unreadable(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_text("hello")
    with pytest.raises(SessionUnreadable):
        read_session(p)
    with pytest.raises(SessionUnreadable):
        read_session(tmp_path / "missing.mcap")


def test_json_payload_is_plain_json(tmp_path):
    p = tmp_path / "s.mcap"
    with SessionWriter(p, {}) as w:
        w.write("/vision/errors", 1.0, {"accuracy": float("nan"), "eps": 2.0})
    (_, m), = read_session(p).topic("/vision/errors")
    assert np.isnan(m["accuracy"]) and m["eps"] == 2.0
    json.dumps({"ok": 1})


# --- files that cannot be lost ----------------------------------------------------------------
def test_an_existing_file_is_never_overwritten(tmp_path):
    p = tmp_path / "s.mcap"
    p.write_bytes(b"an earlier session")
    notes = []
    with SessionWriter(p, {"job": "new"}, notice=notes.append) as w:
        w.write("/robot/state", 0.0, {"i": 1})
    assert p.read_bytes() == b"an earlier session"
    assert w.path == tmp_path / "s-1.mcap" and has_footer(w.path)
    assert len(notes) == 1 and str(p) in notes[0] and str(w.path) in notes[0]


def test_two_writers_on_one_name_get_two_files(tmp_path):
    p = tmp_path / "same-second.mcap"
    with SessionWriter(p, {"job": "a"}, notice=lambda m: None) as a, \
            SessionWriter(p, {"job": "b"}, notice=lambda m: None) as b:
        a.write("/robot/state", 0.0, {"who": "a"})
        b.write("/robot/state", 0.0, {"who": "b"})
    assert a.path != b.path
    assert [m["who"] for _, m in read_session(a.path).topic("/robot/state")] == ["a"]
    assert [m["who"] for _, m in read_session(b.path).topic("/robot/state")] == ["b"]


def test_a_live_writer_in_this_process_is_not_recovered(tmp_path):
    p = tmp_path / "live.mcap"
    w = SessionWriter(p, {"job": "live"}, flush_s=0.02)
    try:
        for i in range(50):
            w.write("/robot/state", i * 0.01, {"i": i})
        time.sleep(0.1)
        assert not has_footer(p) and session_in_use(p)
        with pytest.raises(SessionInUse):
            recover_session(p)
    finally:
        w.close()
    assert not session_in_use(p) and recover_session(p) is None
    assert [m["i"] for _, m in read_session(p).topic("/robot/state")] == list(range(50))


@pytest.mark.parametrize("name", ["../../etc/passwd", "/etc/cron.d/x", "..", "", "a b\x00c\n", "job/../../x",
                                  "\u00e9t\u00e9 strip", "-rf", "." * 10, "x" * 500])
def test_job_names_become_one_file_name_in_the_folder(tmp_path, name):
    p = session_path(tmp_path / "runs", name, "20260101-000000")
    assert p.parent == tmp_path / "runs"
    assert "/" not in p.name and "\x00" not in p.name and not p.name.startswith((".", "-"))
    assert p.name.endswith("-20260101-000000.mcap") and len(p.name) <= 64 + 21
    assert set(p.stem) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")


def test_safe_name_keeps_ordinary_names():
    assert safe_name("default") == "default" and safe_name("strip_2.long-1") == "strip_2.long-1"
    assert safe_name("../../etc/passwd") == "etc_passwd"


class FullDisk:
    """A file on a disk with ``free`` bytes left: writes land until then, then the rest of that
    write is lost and ENOSPC is raised, as write(2) does on a full file system."""

    def __init__(self, inner, free: int):
        self.inner, self.free = inner, int(free)

    def write(self, b):
        b = bytes(b)
        if len(b) > self.free:
            self.inner.write(b[:self.free])
            self.inner.flush()
            self.free = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.free -= len(b)
        return self.inner.write(b)

    def flush(self):
        self.inner.flush()

    def tell(self):
        return self.inner.tell()

    def close(self):
        self.inner.close()


def test_a_full_disk_stops_recording_at_once_and_keeps_what_was_written(tmp_path):
    p = tmp_path / "full.mcap"
    errors = []
    w = SessionWriter(p, {"job": "full"}, flush_s=0.02, notice=errors.append,
                      wrap_file=lambda f: FullDisk(f, free=40_000))
    w.on_error = errors.append
    i = 0
    deadline = time.monotonic() + 20
    while w.error is None and time.monotonic() < deadline:
        w.write("/robot/state", i * 0.002, {"i": i, "q": [0.1 * i] * 6})
        i += 1
        if i % 100 == 0:
            time.sleep(0.01)     # chunks close while the disk fills
    assert isinstance(w.error, OSError) and w.error.errno == errno.ENOSPC, "the writer never saw the full disk"
    assert errors and errors[0] is w.error     # on_error: once, with the error
    assert "No space left on device" in w.failure and str(p) in w.failure
    for _ in range(10 * MAX_Q):    # the producers go on: nothing raises, nothing piles up
        w.write("/robot/state", 1.0, {"i": -1})
    assert w._q.qsize() <= MAX_Q and w.dropped_total >= 10 * MAX_Q
    w.close()                      # never raises past the caller's own clean-up
    assert errors.count(w.error) == 1 and any("recording stopped" in e for e in errors if isinstance(e, str))
    d = read_session(p)            # what was flushed before is kept and readable
    idx = [m["i"] for _, m in d.topic("/robot/state")]
    assert not d.complete and d.provenance == {"job": "full"}
    assert len(idx) > 100 and idx == list(range(len(idx)))


MAX_Q = 64


def test_a_full_disk_at_the_start_is_one_line_and_no_file(tmp_path):
    p = tmp_path / "s.mcap"
    with pytest.raises(SessionFileError, match="No space left on device"):
        SessionWriter(p, {"job": "x" * 10_000}, wrap_file=lambda f: FullDisk(f, free=100))
    assert not p.exists()


class Stalled:
    """A file whose writes hang until ``go`` is set (an NFS server gone away, a disk at 100 %)."""

    def __init__(self, inner, go: threading.Event):
        self.inner, self.go = inner, go

    def write(self, b):
        self.go.wait()
        return self.inner.write(bytes(b))

    def flush(self):
        self.inner.flush()

    def tell(self):
        return self.inner.tell()

    def close(self):
        self.inner.close()


def test_a_stalled_writer_never_blocks_the_producer_nor_grows_the_queue(tmp_path):
    p = tmp_path / "stall.mcap"
    go = threading.Event()
    go.set()                  # the start (provenance) goes through
    w = SessionWriter(p, {"job": "stall"}, flush_s=0.01, max_queue=MAX_Q, wrap_file=lambda f: Stalled(f, go),
                      notice=lambda m: None)
    go.clear()                # from here the disk hangs
    t0 = time.perf_counter()
    for i in range(5000):
        w.write("/robot/state", i * 0.002, {"i": i})
    dt = time.perf_counter() - t0
    assert dt < 2.0, f"5000 writes took {dt:.2f} s: the producer blocked"
    assert w._q.qsize() <= MAX_Q
    # the writer thread takes messages until its first write to the hung disk (how many depends on
    # the host's speed within one flush period); from then on everything past the queue is dropped
    assert w.dropped_total > 0
    go.set()
    w.close()
    assert w.error is None
    d = read_session(p)
    assert d.complete
    idx = [m["i"] for _, m in d.topic("/robot/state")]
    assert len(idx) + w.dropped_total == 5000 and idx == sorted(idx)
    warn = [m["message"] for _, m in d.topic("/log") if "dropped" in m["message"]]
    assert warn and str(w.dropped_total) in warn[-1]


def test_run_with_an_unwritable_log_is_one_line_and_exit_2(capsys):
    from cell.cli import main
    rc = main(["run", str(ROOT / "config" / "jobs" / "default.yaml"), "--dry-run", "--log", "/proc/x.mcap"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "/proc/x.mcap" in err and "fix:" in err


def test_a_full_disk_mid_run_stops_the_arm_at_rest_and_keeps_the_session(tmp_path):
    """The dry run on the mock cell: its disk fills during placing; ``dlo-cell run``'s hook (the
    same line: on_error -> request_stop) brings the arm to rest and the run ends ABORT."""
    from _cell_util import JOBS, make_run, write_config

    from cell.supervisor import State
    p = tmp_path / "full-run.mcap"
    run, parts, plain = make_run(JOBS / "default.yaml", write_config(tmp_path))
    from planning.job import job_to_dict
    prov = {"job": job_to_dict(run.job), **parts.provenance}
    start = len(json.dumps(prov, default=str))
    notes = []
    session = SessionWriter(p, prov, flush_s=0.2, notice=notes.append,
                            wrap_file=lambda f: FullDisk(f, free=start + 150_000))
    run.session = session
    session.on_error = lambda e: run.request_stop(session.failure)
    try:
        res = run.run()
        dq = np.asarray(parts.robot.state().dq)
    finally:
        session.close()
        parts.close()
    assert isinstance(session.error, OSError) and session.error.errno == errno.ENOSPC
    assert res.state == State.ABORT and not res.success
    assert "No space left on device" in res.reason and "arm at rest" in res.reason, res.reason
    assert np.max(np.abs(dq)) < 1e-3, f"arm not at rest: {dq}"
    d = read_session(p)
    assert d.provenance["job"]["name"] == run.job.name and d.topic("/robot/state")
    assert any("recording stopped" in n for n in notes)
