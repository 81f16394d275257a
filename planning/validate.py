"""Typed field access for YAML/JSON documents with one-line errors that name the field.

Every loader in the project (jobs, cell configs, camera.yaml, thresholds) reads
through these helpers, so a bad document always fails as
``ConfigError("job.yaml: dlo.length: must be > 0, got -1 (fix: ...)")``.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """Bad user input. The CLI prints ``str(err)`` on one line and exits 2."""


def load_yaml(path: str | Path) -> dict:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such file (fix: give the path of an existing YAML file)")
    try:
        doc = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{p}:{where}: not valid YAML ({getattr(e, 'problem', e)})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a text file (fix: give a YAML file)") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{p}: top level must be a mapping of keys, got {type(doc).__name__}")
    return doc


class Fields:
    """A mapping read with a dotted path for error messages."""

    def __init__(self, data: Any, path: str, source: str = ""):
        if not isinstance(data, dict):
            raise ConfigError(f"{source}{path}: must be a mapping, got {type(data).__name__}")
        self.data = data
        self.path = path
        self.source = source

    def _name(self, key: str) -> str:
        return f"{self.source}{self.path + '.' if self.path else ''}{key}"

    def error(self, key: str, msg: str) -> ConfigError:
        return ConfigError(f"{self._name(key)}: {msg}")

    def has(self, key: str) -> bool:
        return key in self.data and self.data[key] is not None

    def sub(self, key: str, default: dict | None = None) -> "Fields":
        if key not in self.data or self.data[key] is None:
            if default is None:
                raise self.error(key, "missing (fix: add this section)")
            return Fields(default, f"{self.path + '.' if self.path else ''}{key}", self.source)
        return Fields(self.data[key], f"{self.path + '.' if self.path else ''}{key}", self.source)

    def num(self, key: str, default: float | None = None, *, gt: float | None = None,
            ge: float | None = None, le: float | None = None, lt: float | None = None) -> float:
        if key not in self.data or self.data[key] is None:
            if default is None:
                raise self.error(key, "missing (fix: add a number)")
            v = default
        else:
            v = self.data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.error(key, f"must be a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.error(key, f"must be finite, got {v}")
        if gt is not None and not v > gt:
            raise self.error(key, f"must be > {gt}, got {v}")
        if ge is not None and not v >= ge:
            raise self.error(key, f"must be >= {ge}, got {v}")
        if lt is not None and not v < lt:
            raise self.error(key, f"must be < {lt}, got {v}")
        if le is not None and not v <= le:
            raise self.error(key, f"must be <= {le}, got {v}")
        return v

    def integer(self, key: str, default: int | None = None, *, ge: int | None = None,
                le: int | None = None) -> int:
        v = self.data.get(key, default)
        if v is None:
            raise self.error(key, "missing (fix: add an integer)")
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(key, f"must be an integer, got {v!r}")
        if ge is not None and v < ge:
            raise self.error(key, f"must be >= {ge}, got {v}")
        if le is not None and v > le:
            raise self.error(key, f"must be <= {le}, got {v}")
        return v

    def string(self, key: str, default: str | None = None, *, choices: tuple[str, ...] | None = None) -> str:
        v = self.data.get(key, default)
        if v is None:
            raise self.error(key, "missing (fix: add a string)")
        if not isinstance(v, str):
            raise self.error(key, f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.error(key, f"must be one of {'|'.join(choices)}, got {v!r}")
        return v

    def boolean(self, key: str, default: bool | None = None) -> bool:
        v = self.data.get(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"must be true or false, got {v!r}")
        return v

    def vector(self, key: str, n: int, default: list | None = None) -> list[float]:
        v = self.data.get(key, default)
        if v is None:
            raise self.error(key, f"missing (fix: add a list of {n} numbers)")
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.error(key, f"must be a list of {n} numbers, got {v!r}")
        out = []
        for i, e in enumerate(v):
            if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(float(e)):
                raise self.error(f"{key}[{i}]", f"must be a finite number, got {e!r}")
            out.append(float(e))
        return out

    def unknown(self, allowed: set[str]) -> None:
        """Reject misspelt keys: a typo must not silently fall back to a default."""
        for key in self.data:
            if key not in allowed:
                raise self.error(str(key), f"unknown key (fix: use one of {', '.join(sorted(allowed))})")
