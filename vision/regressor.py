"""The elastica regressor: a ResNet from the skeleton image to (L_arc/L~, k, phase).

Targets (all bounded, so one loss fits them): q = L_arc / L~ (the fraction of a
period the visible arc covers; 0 is straight), k, and the phase p = s0 / L~
as (sin 2 pi p, cos 2 pi p) so that s0 = s0 + L~ is the same target.
torchvision's resnet18 / resnet50 (weights=None: nothing is downloaded) with a
1-channel stem and a 4-value head. The file is a torch checkpoint with an fp16
state dict and its metadata; a missing or corrupt file raises ModelFileError
naming the command that rebuilds it.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torchvision

from planning.validate import ConfigError

ARCHS = ("resnet18s", "resnet18", "resnet50")
N_OUT = 4
REBUILD = ("dlo-cell dataset skeleton ... && dlo-cell train regressor ... "
           "(the exact commands are in models/regressor.md)")


class ModelFileError(ConfigError):
    """The model file is missing or unreadable; the message names the rebuild command."""


@dataclass(frozen=True)
class Params:
    """Elastica parameters of an arc, relative to its base frame."""

    q: float      # L_arc / L~
    k: float
    p: float      # s0 / L~ in [0, 1)

    def Ltilde(self, arc_length: float) -> float:
        return arc_length / max(self.q, 1e-6)

    def s0(self, arc_length: float) -> float:
        return self.p * self.Ltilde(arc_length)


def encode(q, k, p) -> np.ndarray:
    """Targets (..., 4) from parameters."""
    q, k, p = (np.asarray(v, dtype=np.float64) for v in (q, k, p))
    return np.stack(np.broadcast_arrays(q, k, np.sin(2 * np.pi * p), np.cos(2 * np.pi * p)), -1)


def decode(y) -> list[Params]:
    """Network outputs (N, 4) -> parameters, clipped to the valid ranges."""
    y = np.asarray(y, dtype=np.float64).reshape(-1, N_OUT)
    out = []
    for q, k, sn, cs in y:
        p = (np.arctan2(sn, cs) / (2 * np.pi)) % 1.0
        out.append(Params(q=float(np.clip(q, 0.1, 1.2)), k=float(np.clip(k, 0.0, 0.98)), p=float(p)))
    return out


def build(arch: str = "resnet18s") -> torch.nn.Module:
    """resnet18 / resnet50 as torchvision builds them; resnet18s: resnet18 without its last stage
    (512-channel layer4, 75 % of the weights), so the fp16 file is ~5 MB and CPU inference fast."""
    if arch not in ARCHS:
        raise ConfigError(f"arch: unknown {arch!r} (fix: one of {', '.join(ARCHS)})")
    if arch == "resnet18s":
        net = torchvision.models.resnet18(weights=None, num_classes=N_OUT)
        net.layer4 = torch.nn.Identity()
        net.fc = torch.nn.Linear(256, N_OUT)
    else:
        net = getattr(torchvision.models, arch)(weights=None, num_classes=N_OUT)
    net.conv1 = torch.nn.Conv2d(1, 64, kernel_size=7, stride=2, padding=3, bias=False)
    return net


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class Regressor:
    net: torch.nn.Module
    arch: str
    img_size: int
    line_px: float = 1.5
    meta: dict = field(default_factory=dict)
    sha256: str = ""
    backend: str = "torch"      # or "onnxruntime" (use_onnxruntime): the same graph, ~2-3x faster on a CPU
    _ort: object = field(default=None, repr=False)

    def predict(self, images: np.ndarray) -> np.ndarray:
        """(N, S, S) or (S, S) float images in [0, 1] -> raw outputs (N, 4)."""
        x = np.ascontiguousarray(np.asarray(images, np.float32).reshape(-1, 1, self.img_size, self.img_size))
        if self._ort is not None:
            return self._ort.run(None, {"image": x})[0].astype(np.float64)
        with torch.inference_mode():
            return self.net(torch.from_numpy(x)).double().numpy()

    def use_onnxruntime(self, threads: int = 1) -> bool:
        """Run ``predict`` on ONNX Runtime (the network exported once into vision.ort_runtime's cache,
        named by this file's SHA-256); False, and torch kept, where ONNX Runtime is not installed.
        The torch module stays: training and ``save`` use it."""
        from vision import ort_runtime

        if not ort_runtime.available() or not self.sha256:
            return False

        def export(tmp: Path) -> Path:
            import warnings

            out = tmp / "regressor.onnx"
            x = torch.zeros(1, 1, self.img_size, self.img_size)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")     # the TorchScript exporter's deprecation notice
                torch.onnx.export(self.net.eval(), x, str(out), input_names=["image"], output_names=["y"],
                                  dynamic_axes={"image": {0: "n"}, "y": {0: "n"}}, opset_version=17,
                                  dynamo=False)
            return out

        self._ort = ort_runtime.cached_session(f"regressor-{self.sha256[:16]}.onnx", export, threads)
        self.backend = "onnxruntime"
        return True

    def save(self, path: str | Path, extra_meta: dict | None = None) -> str:
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in self.net.state_dict().items()}
        meta = dict(self.meta, **(extra_meta or {}))
        ckpt = {"format": "dlo-cell-regressor/1", "arch": self.arch, "img_size": self.img_size,
                "line_px": self.line_px, "meta": meta, "state_dict": state}
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(ckpt, tmp)
        tmp.replace(path)
        self.sha256 = file_sha256(path)
        return self.sha256


def load(path: str | Path, threads: int | None = None, backend: str = "torch") -> Regressor:
    """``backend``: ``torch``; ``auto``: ONNX Runtime where installed (Regressor.use_onnxruntime),
    else torch; ``onnxruntime``: that or a ConfigError."""
    if backend not in ("torch", "auto", "onnxruntime"):
        raise ConfigError(f"regressor backend: {backend!r} (fix: torch | auto | onnxruntime)")
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: regressor model missing (fix: rebuild it with `{REBUILD}`)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(ckpt, dict) or ckpt.get("format") != "dlo-cell-regressor/1":
            raise ValueError("not a dlo-cell regressor checkpoint")
        net = build(ckpt["arch"])
        net.load_state_dict({k: v.float() if v.is_floating_point() else v
                             for k, v in ckpt["state_dict"].items()})
    except ModelFileError:
        raise
    except Exception as e:  # noqa: BLE001 - torch raises many types for a damaged file
        raise ModelFileError(f"{path}: regressor model unreadable ({type(e).__name__}: {str(e)[:80]}) "
                             f"(fix: rebuild it with `{REBUILD}`)") from None
    if threads:
        torch.set_num_threads(int(threads))
    net.eval()
    reg = Regressor(net=net, arch=ckpt["arch"], img_size=int(ckpt["img_size"]),
                    line_px=float(ckpt.get("line_px", 1.5)), meta=dict(ckpt.get("meta", {})),
                    sha256=file_sha256(path))
    if backend != "torch" and not reg.use_onnxruntime(threads or 1) and backend == "onnxruntime":
        raise ConfigError("regressor backend onnxruntime: onnxruntime or onnx is not installed "
                          "(fix: pip install onnxruntime onnx, or use backend torch)")
    return reg
