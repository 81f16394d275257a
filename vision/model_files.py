"""Model files: checked against the SHA-256 they are expected to have before any loader reads them.

The loaders unpickle: ultralytics' YOLO loader (the segmenter) reads a whole pickled model, and
unpickling runs whatever the file names. So the cell takes model files only from the folder
its own config names (``perception.models_dir``, or ``--models`` where a command offers it, never
a path found inside a session or another input file), and compares each file's SHA-256 with
the one it expects (the session's ``provenance.hashes`` for a replay, the config's
``perception.model_sha256`` pins and thresholds.yaml's ``model_sha256`` for a run) before the
loader opens it. A file that differs is refused with one line.

Two layers below the hash check:
- the regressor is a plain state dict read with ``torch.load(weights_only=True)``
  (vision.regressor.load), which refuses any pickled callable;
- the segmenter goes through ultralytics' restricted loader (``ULTRALYTICS_SAFE_LOAD``: a
  ``weights_only=True`` load against an allow-list of its own layer classes), switched on by
  ``ultralytics_safe_load`` wherever the project imports ultralytics. Where the installed
  ultralytics lacks it (older than 8.4, or torch < 2.6) the hash check before the unpickle
  is the protection.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

from planning.validate import ConfigError

FILES = {"regressor": "regressor.pt", "segmenter": "segmenter.pt"}
ABSENT = "absent"          # the hash recorded for a file that was not there (cell.build.file_sha256)


def file_sha256(path) -> str:
    """Hex SHA-256 of a file's bytes; ``ABSENT`` when there is no such file."""
    p = Path(path)
    if not p.is_file():
        return ABSENT
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def is_sha256(s) -> bool:
    return isinstance(s, str) and len(s) == 64 and all(c in "0123456789abcdef" for c in s)


def verified(path, expected_sha256: str | None, what: str = "model", *, recorded_in: str = "",
             fix: str = "") -> Path:
    """``path`` when its SHA-256 is ``expected_sha256``; else a ConfigError of one line. ``None``:
    nothing is recorded to compare with, and the path is returned as it is (the caller decides
    whether that is allowed). ``recorded_in`` names where the expected hash comes from."""
    p = Path(path)
    if expected_sha256 is None:
        return p
    where = f" recorded in {recorded_in}" if recorded_in else ""
    fix = fix or f"put the {what} file{where} in {p.parent}"
    if not is_sha256(expected_sha256):
        raise ConfigError(f"{p}: the {what} SHA-256{where} is {str(expected_sha256)[:20]!r}, not a SHA-256 "
                          f"(fix: {fix})")
    got = file_sha256(p)
    if got == ABSENT:
        raise ConfigError(f"{p}: {what} missing; expected SHA-256 {expected_sha256[:12]}...{where} (fix: {fix})")
    if got != expected_sha256:
        raise ConfigError(f"{p}: {what} SHA-256 {got[:12]}... is not the {expected_sha256[:12]}...{where}; "
                          f"not loaded (fix: {fix})")
    return p


def expected_hashes(doc, source: str) -> dict[str, str | None]:
    """``{"regressor": sha | ABSENT | None, "segmenter": ...}`` from a hashes mapping (a session's
    ``provenance.hashes``, the config's ``perception.model_sha256``); a value that is neither a
    SHA-256 nor ``absent`` is refused."""
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: must be a mapping of model name to SHA-256, got {type(doc).__name__}")
    out: dict[str, str | None] = {}
    for name in FILES:
        v = doc.get(name)
        if v is not None and v != ABSENT and not is_sha256(v):
            raise ConfigError(f"{source}.{name}: {str(v)[:20]!r} is not a SHA-256 "
                              f"(fix: the file's 'sha256sum' as 64 lowercase hex digits)")
        out[name] = v
    return out


def ultralytics_safe_load() -> bool:
    """Switch ultralytics' restricted (``weights_only=True``, allow-listed) checkpoint loading on
    for this process; True where the installed ultralytics and torch support it."""
    os.environ["ULTRALYTICS_SAFE_LOAD"] = "1"     # read when ultralytics is first imported
    try:
        from ultralytics.nn import tasks
    except ImportError:
        return False
    if not hasattr(tasks, "_SafeLoad") or not getattr(tasks._SafeLoad, "SUPPORTED", False):
        return False
    tasks.SAFE_LOAD = True                        # and where it was imported before the variable was set
    return True
