"""On-disk cache of the planner's precomputed tables (per-k elastica shapes, c_PC).

Building them takes about a second of elliptic-function evaluations, which a fresh
``dlo-cell plan`` process would pay on every run. The tables are a pure function of
the grid constants and of the code that computes them, so the cache key is a hash of
both (the source of the modules that build them, and the builder's arguments): an
edit to elastica.py, stability.py or fasteval.py, or another grid, builds them anew.

The cache lives in ``$DLO_CELL_CACHE`` (or ``$XDG_CACHE_HOME/dlo-cell``, or
``~/.cache/dlo-cell``); ``DLO_CELL_CACHE=off`` disables it. A cache that cannot be
read or written is ignored (the tables are then built in the process, as before).
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

_SOURCES = ("elastica.py", "stability.py", "fasteval.py")


def cache_dir() -> Path | None:
    env = os.environ.get("DLO_CELL_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dlo-cell"


def key(name: str, *params) -> str:
    """Hash of the table's name, its parameters and the source of the code that builds it."""
    h = hashlib.sha256(repr((name, params)).encode())
    here = Path(__file__).resolve().parent
    for src in _SOURCES:
        try:
            h.update((here / src).read_bytes())
        except OSError:
            h.update(src.encode())
    return f"{name}-{h.hexdigest()[:20]}"


def load_or_build(name: str, params: tuple, build) -> dict:
    """The arrays ``build()`` returns (a dict of numpy arrays), from the cache when it holds them."""
    d = cache_dir()
    path = d / (key(name, *params) + ".npz") if d is not None else None
    if path is not None:
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError):
            pass
    arrays = build()
    if path is not None:
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as f:
                    np.savez(f, **arrays)
                os.replace(tmp, path)   # atomic: a concurrent reader sees the old file or the whole new one
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        except OSError:
            pass
    return arrays
