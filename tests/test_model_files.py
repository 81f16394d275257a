"""Model files only from the configured folder, each checked against its recorded SHA-256 before a
loader reads it; the loaders' own safe modes on (vision.model_files)."""
from __future__ import annotations

import hashlib
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from planning.validate import ConfigError
from vision.model_files import ABSENT, expected_hashes, file_sha256, verified

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "models"


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def test_verified_passes_the_right_file_and_refuses_any_other(tmp_path):
    p = tmp_path / "regressor.pt"
    p.write_bytes(b"weights v1")
    assert verified(p, _sha(b"weights v1")) == p
    assert verified(p, None) == p                       # nothing recorded: the caller decides
    assert file_sha256(p) == _sha(b"weights v1") and file_sha256(tmp_path / "none") == ABSENT
    with pytest.raises(ConfigError) as e:
        verified(p, _sha(b"weights v2"), "regressor", recorded_in="s.mcap provenance.hashes")
    msg = str(e.value)
    assert "\n" not in msg and str(p) in msg and _sha(b"weights v1")[:12] in msg and _sha(b"weights v2")[:12] in msg
    assert "s.mcap provenance.hashes" in msg and "fix:" in msg and "not loaded" in msg
    with pytest.raises(ConfigError, match="missing"):
        verified(tmp_path / "segmenter.pt", _sha(b"x"), "segmenter")
    with pytest.raises(ConfigError, match="not a SHA-256"):
        verified(p, "deadbeef")


def test_recorded_hashes_that_are_not_hashes_are_refused():
    assert expected_hashes({"regressor": "a" * 64, "segmenter": ABSENT}, "h") == {"regressor": "a" * 64,
                                                                                   "segmenter": ABSENT}
    assert expected_hashes(None, "h") == {"regressor": None, "segmenter": None}
    for bad in ({"regressor": "../../evil"}, {"segmenter": 7}, ["a" * 64]):
        with pytest.raises(ConfigError):
            expected_hashes(bad, "s.mcap: provenance.hashes")


def test_perception_checks_the_hash_before_the_loader_opens_the_file(tmp_path, monkeypatch):
    import vision.pipeline as vp
    import vision.segment as vs
    opened = []
    monkeypatch.setattr(vp.rg, "load", lambda path, **kw: opened.append(("regressor", path)))
    monkeypatch.setattr(vs, "YoloSegmenter", lambda path, **kw: opened.append(("segmenter", path)))
    (tmp_path / "regressor.pt").write_bytes(b"not the recorded one")
    (tmp_path / "segmenter.pt").write_bytes(b"segmenter bytes")
    with pytest.raises(ConfigError, match="regressor SHA-256"):
        vp.Perception(tmp_path, None, model_sha256={"regressor": "a" * 64})
    assert opened == []
    with pytest.raises(ConfigError, match="segmenter SHA-256"):
        vp.Perception(tmp_path, None, regressor=object(), model_sha256={"segmenter": "b" * 64})
    assert opened == []
    # the right hashes load both; "absent" (the session ran without it) loads nothing
    vp.Perception(tmp_path, None, model_sha256={"regressor": file_sha256(tmp_path / "regressor.pt"),
                                                "segmenter": file_sha256(tmp_path / "segmenter.pt")})
    assert [k for k, _ in opened] == ["regressor", "segmenter"]
    opened.clear()
    vp.Perception(tmp_path, None, model_sha256={"regressor": ABSENT, "segmenter": ABSENT})
    assert opened == []


class _Evil:
    """Unpickling this runs code: it creates ``marker`` (what a planted .pt would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _evil_checkpoint(path: Path, marker: Path) -> Path:
    import torch
    torch.save({"model": _Evil(marker), "train_args": {"task": "segment"}}, path, pickle_protocol=pickle.DEFAULT_PROTOCOL)
    return path


def test_ultralytics_loads_with_weights_only_and_refuses_a_pickled_callable(tmp_path):
    """The second layer: even a planted file whose hash was recorded (a session made with it)
    is not executed by the segmenter's loader."""
    from vision.segment import ModelFileError, load_yolo
    from vision.yolo_offline import ultralytics_offline
    ultralytics_offline()
    from ultralytics.nn import tasks
    if not tasks._SafeLoad.SUPPORTED:
        pytest.skip("this torch has no restricted loading (< 2.6): the hash check is the protection")
    assert tasks.SAFE_LOAD is True
    marker = tmp_path / "pwned"
    evil = _evil_checkpoint(tmp_path / "segmenter.pt", marker)
    with open(evil, "ab") as f:
        f.write(b"\0" * 2000)            # past load_yolo's truncation check
    with pytest.raises(ModelFileError):
        load_yolo(verified(evil, file_sha256(evil)))
    assert not marker.exists(), "the segmenter's loader ran code from the checkpoint"
    # the shipped segmenter still loads that way
    if (MODELS / "segmenter.pt").is_file():
        assert load_yolo(MODELS / "segmenter.pt").task == "segment"


def _session(tmp_path: Path, hashes: dict, models_dir=None) -> Path:
    from cell.session import SessionWriter
    from drivers.camera_model import looking_at_plane
    cam = looking_at_plane((-0.1, 0.3, 0.0, 0.2), width=320, height=240)
    from planning.job import job_to_dict, load_job
    job = job_to_dict(load_job(ROOT / "config" / "jobs" / "default.yaml"))
    prov = {"job": job, "loop_params": {"weights": {"shape": 1.0, "elastica": 1.0, "tangent": 1.0},
                                                  "eps": 1.0, "n_frames": 3},
            "camera_model": cam.to_dict(), "hashes": hashes,
            "config": {"perception": {"models_dir": None if models_dir is None else str(models_dir),
                                      "segment_window": True, "segmenter_precision": "fp32"}}}
    p = tmp_path / "s.mcap"
    SessionWriter(p, prov, notice=lambda m: None).close()
    return p


def test_replay_refuses_models_that_are_not_the_sessions(tmp_path, capsys):
    from cell.cli import main
    other = tmp_path / "models"
    other.mkdir()
    (other / "regressor.pt").write_bytes(b"another regressor")
    s = _session(tmp_path, {"regressor": "c" * 64, "segmenter": ABSENT})
    assert main(["replay", str(s), "--models", str(other)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "regressor SHA-256" in err and str(other / "regressor.pt") in err
    assert "--accept-models" in err


def test_replay_never_loads_from_the_folder_the_session_names(tmp_path, capsys):
    """A session that names a folder of planted files (and records their hashes) gets the
    configured folder's files compared with those hashes: refused, nothing of it unpickled."""
    from cell.cli import main
    evil_dir = tmp_path / "evil"
    evil_dir.mkdir()
    marker = tmp_path / "pwned"
    evil = _evil_checkpoint(evil_dir / "segmenter.pt", marker)
    (evil_dir / "regressor.pt").write_bytes(b"planted regressor")
    s = _session(tmp_path, {"regressor": file_sha256(evil_dir / "regressor.pt"), "segmenter": file_sha256(evil)},
                 models_dir=evil_dir)
    assert main(["replay", str(s)]) == 2          # the default config's models/ folder
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(MODELS) in err and str(evil_dir) not in err
    assert not marker.exists()


@pytest.mark.skipif(not (MODELS / "regressor.pt").is_file(), reason="no shipped regressor")
def test_replay_loads_the_configured_models_when_the_hashes_match(tmp_path, capsys):
    from cell.cli import main
    s = _session(tmp_path, {"regressor": file_sha256(MODELS / "regressor.pt"), "segmenter": ABSENT},
                 models_dir=tmp_path / "elsewhere")
    rc = main(["replay", str(s), "--models", str(MODELS)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "replayed 0 frames" in cap.out and "note" not in cap.err


def test_accept_models_replays_with_the_folders_files_and_says_so(tmp_path, capsys, monkeypatch):
    import vision.pipeline as vp
    from cell.cli import main
    seen = []

    class Fake:
        def __init__(self, models, cam, **kw):
            seen.append((models, kw.get("model_sha256")))
            self.regressor = type("R", (), {"sha256": "d" * 64})()
    monkeypatch.setattr(vp, "Perception", Fake)
    s = _session(tmp_path, {"regressor": "c" * 64, "segmenter": ABSENT})
    rc = main(["replay", str(s), "--models", str(tmp_path), "--accept-models"])
    cap = capsys.readouterr()
    assert rc == 0 and seen == [(tmp_path, {"segmenter": ABSENT})]
    assert "differences are expected" in cap.err
    np.testing.assert_equal(len(cap.err.splitlines()), 1)
