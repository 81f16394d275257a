"""thresholds.yaml: the accuracy-error weights, eps and N, stamped with the model hash.

weights are 1/sigma of each error over the evaluation set (so each term of the
accuracy error is in units of its own spread), eps is a quantile of the
weighted error on frames that follow the plan, N the number of consecutive
frames above eps that asks for a recovery. The cell refuses thresholds made for
another regressor (``check_model``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from planning.validate import ConfigError, Fields, load_yaml

NAMES = ("shape", "elastica", "tangent")


@dataclass(frozen=True)
class Thresholds:
    weights: dict                 # {"shape": 1/sigma_shape, "elastica": ..., "tangent": ...}
    eps: float
    n_frames: int
    model_sha256: str
    stats: dict = field(default_factory=dict)   # provenance: sigmas, quantile, frame count, dataset

    def accuracy(self, errors: dict) -> float:
        return float(sum(self.weights[n] * float(errors[n]) for n in NAMES))

    def check_model(self, sha256: str, source: str = "thresholds.yaml") -> None:
        if sha256 != self.model_sha256:
            raise ConfigError(f"{source}: model_sha256: made for regressor {self.model_sha256[:12]}..., the loaded "
                              f"model is {sha256[:12]}... (fix: run `dlo-cell eval-vision DATASET` with this model)")

    def to_dict(self) -> dict:
        return {"weights": {n: float(self.weights[n]) for n in NAMES}, "eps": float(self.eps),
                "n_frames": int(self.n_frames), "model_sha256": self.model_sha256,
                "stats": _plain(self.stats)}

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        by = ("dlo-cell thresholds, from sessions of nominal placements" if self.stats.get("method") == "sessions"
              else "dlo-cell eval-vision")
        p.write_text(f"# written by {by}; weights = 1/sigma of each error\n"
                     + yaml.safe_dump(self.to_dict(), sort_keys=False))
        return p


def _plain(v):
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def from_dict(doc: dict, source: str = "") -> Thresholds:
    src = f"{source}: " if source else ""
    f = Fields(doc, "", src)
    f.unknown({"weights", "eps", "n_frames", "model_sha256", "stats"})
    w = f.sub("weights")
    w.unknown(set(NAMES))
    weights = {n: w.num(n, ge=0.0) for n in NAMES}
    sha = f.string("model_sha256")
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        raise f.error("model_sha256", "must be a 64-digit lowercase hex SHA-256 (fix: re-run eval-vision)")
    return Thresholds(weights=weights, eps=f.num("eps", gt=0.0), n_frames=f.integer("n_frames", ge=1),
                      model_sha256=sha, stats=dict(doc.get("stats") or {}))


def load(path: str | Path) -> Thresholds:
    return from_dict(load_yaml(path), str(path))


def derive(errors: dict, model_sha256: str, quantile: float = 0.95, n_frames: int = 3,
           stats: dict | None = None) -> Thresholds:
    """Weights 1/sigma and eps = the ``quantile`` of the weighted error over the evaluation frames."""
    arr = {n: np.asarray(errors[n], float) for n in NAMES}
    ok = np.all([np.isfinite(arr[n]) for n in NAMES], axis=0)
    if ok.sum() < 2:
        raise ConfigError("evaluation: fewer than 2 usable frames (fix: evaluate a bigger dataset)")
    sig = {n: float(max(np.std(arr[n][ok]), 1e-9)) for n in NAMES}
    w = {n: 1.0 / sig[n] for n in NAMES}
    acc = sum(w[n] * arr[n][ok] for n in NAMES)
    eps = float(np.quantile(acc, quantile))
    st = {"sigma": sig, "quantile": quantile, "frames": int(ok.sum())}
    st.update(stats or {})
    return Thresholds(weights=w, eps=eps, n_frames=int(n_frames), model_sha256=model_sha256, stats=st)
