"""Replay of a recorded dry-run session reproduces its decisions; damaged files are handled."""
from __future__ import annotations

import math
import shutil

import pytest
from _cell_util import record_until

from cell.cli import main
from cell.replay import replay, session_camera
from cell.session import read_session
from vision.pipeline import Perception


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return record_until(tmp_path_factory.mktemp("replay"), "rec.mcap", 3.0)


def test_replay_reproduces_every_decision(session):
    path, res, run = session
    data = read_session(path)
    out = replay(data, Perception(None, session_camera(data)))
    acted = [f for f in out.frames if f.logged_verdict is not None]
    assert len(acted) >= 5
    assert [d.verdict.value for d in run.closed.decisions] == [f.logged_verdict for f in acted]
    assert out.differences == []
    for f in acted:
        if math.isfinite(f.logged_error):
            assert f.replay_error == pytest.approx(f.logged_error, rel=1e-6, abs=1e-9)


class Biased:
    def __init__(self, inner):
        self.inner = inner

    def process(self, frame, node, job):
        est = self.inner.process(frame, node, job)
        est.errors = {k: v * 3.0 + 0.01 for k, v in est.errors.items()}
        return est


def test_replay_reports_a_changed_controller(session):
    path, _, _ = session
    data = read_session(path)
    out = replay(data, Biased(Perception(None, session_camera(data))))
    assert out.differences     # the comparison can fail


class LongerCentreline:
    """Perception whose centreline reads 1 mm longer (what the hanging-length watch reads)."""

    def __init__(self, inner):
        self.inner = inner

    def process(self, frame, node, job):
        est = self.inner.process(frame, node, job)
        est.centreline_length += 0.001
        return est


def test_replay_compares_the_centreline_the_length_watch_reads(session):
    path, res, _ = session
    data = read_session(path)
    logged = [m.get("centreline_length") for _, m in data.topic("/vision/estimate")]
    assert any(v is not None and math.isfinite(v) for v in logged)
    out = replay(data, LongerCentreline(Perception(None, session_camera(data))))
    assert out.differences and all(f.logged_verdict == f.replay_verdict for f in out.differences)
    # every entry into RECOVER is listed with its cause, whichever watch made it
    assert len(out.recovery_causes()) == res.recoveries


def test_replay_cli_writes_the_report(session, tmp_path, capsys):
    path, _, _ = session
    rc = main(["replay", str(path), "--report", str(tmp_path / "rep")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "reproduces every logged decision" in out
    for name in ("summary.md", "summary.json", "errors.png", "boxplots.png"):
        assert (tmp_path / "rep" / name).stat().st_size > 0


def test_truncated_session_replays_what_it_can(session, tmp_path, capsys):
    path, _, _ = session
    cut = tmp_path / "cut.mcap"
    raw = path.read_bytes()
    cut.write_bytes(raw[: int(len(raw) * 0.7)])
    rc = main(["replay", str(cut)])
    cap = capsys.readouterr()
    assert rc == 1
    assert "incomplete" in cap.err
    assert "replayed" in cap.out


def test_unreadable_session_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "not an MCAP file" in err and "\n" not in err
    assert main(["replay", str(tmp_path / "none.mcap")]) == 2


def test_header_only_session_exits_2(session, tmp_path, capsys):
    path, _, _ = session
    head = tmp_path / "head.mcap"
    shutil.copyfile(path, head)
    head.write_bytes(path.read_bytes()[:40])
    rc = main(["replay", str(head)])
    assert rc == 2
    assert capsys.readouterr().err.strip()


def test_perception_truth_bench_scores_logged_and_rerun_estimates_alike(session):
    """bench/perception_truth.py on a dry-run session: every frame has its truth, and re-running the
    same (model-free) perception gives the logged shape errors back."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from bench.perception_truth import frames_against_truth
    path, _, _ = session
    data = read_session(path)
    rows = frames_against_truth(data, {1, 2, 3}, Perception(None, session_camera(data)))
    assert len(rows) >= 5                     # the fixture stops early: stage I frames
    for _f, _stage, logged, logged_ok, rerun, rerun_ok in rows:
        assert math.isfinite(logged) and 0.0 <= logged < 0.05
        assert rerun == pytest.approx(logged, abs=1e-9) and rerun_ok == logged_ok


def test_replay_sees_the_frames_as_the_session_did(monkeypatch):
    """perception.segment_window and segmenter_precision from the session's config; a session
    recorded before the keys existed saw the whole frame with the fp32 graph; --config's value wins."""
    import types

    import vision.pipeline as vp
    from cell.commands import replay as cmd

    made = []
    monkeypatch.setattr(vp, "Perception", lambda models, cam, threads=1, segment_window=True, segmenter_precision="int8",
                        **kw: made.append((segment_window, segmenter_precision)) or types.SimpleNamespace(regressor=None))
    monkeypatch.setattr("cell.replay.session_camera", lambda data: None)

    def data(pdoc):
        return types.SimpleNamespace(provenance={"config": {"perception": dict(pdoc, models_dir=None)}})

    no_cfg = types.SimpleNamespace(config=None, models=None, accept_models=False)
    cmd._perception(data({"segment_window": True, "segmenter_precision": "int8"}), no_cfg)
    cmd._perception(data({"segment_window": False, "segmenter_precision": "fp32"}), no_cfg)
    cmd._perception(data({}), no_cfg)
    assert made == [(True, "int8"), (False, "fp32"), (False, "fp32")]
