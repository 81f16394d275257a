"""Session MCAP: write/read round trip, Foxglove payloads, SIGKILL recovery, damaged files."""
from __future__ import annotations

import base64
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
    SessionUnreadable,
    SessionWriter,
    has_footer,
    package_versions,
    read_session,
    recover_session,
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
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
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
