"""Keep ultralytics off the network: no weight, font or asset downloads, no update checks, no telemetry.

Call :func:`ultralytics_offline` and use the module it returns instead of
``import ultralytics`` anywhere in the project. What it does, and why:

- ``YOLO_OFFLINE=1``: ``is_online()`` answers False, so no GitHub/asset checks.
- ``YOLO_AUTOINSTALL=False``: never pip-installs a "missing" requirement.
- ``YOLO_CONFIG_DIR``: a private, writable config folder (settings JSON, fonts),
  set before the first import because ultralytics reads it at import time.
- a bundled font copied there as ``Arial.ttf`` / ``Arial.Unicode.ttf``: the
  dataset check and the plotting code otherwise download Arial on every run.
- ``settings.update(sync=False)``: no usage events; the training integrations (ray tune,
  wandb, mlflow, ...) off.
- ``ULTRALYTICS_SAFE_LOAD=1``: checkpoints load with ``weights_only=True`` against
  ultralytics' allow-list of its layer classes (vision.model_files.ultralytics_safe_load).

Training must also pass ``amp=False`` (the AMP check downloads a model) and
build the network from ``yolov8n-seg.yaml`` (no pretrained weights): see
:data:`OFFLINE_TRAIN_ARGS`.
"""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG_DIR = REPO / "runs" / "yolo_config"
FONT_NAMES = ("Arial.ttf", "Arial.Unicode.ttf")

# Train arguments that keep a run offline and reproducible on the CPU.
OFFLINE_TRAIN_ARGS = {"amp": False, "plots": False, "pretrained": False, "device": "cpu"}


def _font_source() -> Path:
    """A TrueType font already installed with matplotlib (a hard dependency of ultralytics)."""
    import matplotlib

    font = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    if not font.is_file():
        raise RuntimeError(f"{font}: matplotlib's DejaVuSans.ttf is missing (fix: reinstall matplotlib)")
    return font


def install_fonts(config_dir: Path) -> None:
    """Put the fonts ultralytics asks for into its config folder so check_font() finds them locally."""
    config_dir.mkdir(parents=True, exist_ok=True)
    src = _font_source()
    for name in FONT_NAMES:
        dst = config_dir / name
        if not dst.is_file() or dst.stat().st_size != src.stat().st_size:
            shutil.copyfile(src, dst)


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        return os.access(path, os.W_OK)
    except OSError:
        return False


def ultralytics_offline(config_dir: str | Path | None = None):
    """Configure the environment, import ultralytics, disable sync and return the module."""
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ["YOLO_AUTOINSTALL"] = "False"
    os.environ.setdefault("YOLO_VERBOSE", "False")
    if "ultralytics" not in sys.modules:
        base = Path(config_dir) if config_dir else Path(os.environ.get("YOLO_CONFIG_DIR", DEFAULT_CONFIG_DIR))
        if not _writable(base):
            import tempfile

            base = Path(tempfile.gettempdir()) / f"dlo-cell-yolo-{os.getuid()}"
        os.environ["YOLO_CONFIG_DIR"] = str(base)
    # restricted (weights_only) checkpoint loading: read when ultralytics is first imported
    os.environ["ULTRALYTICS_SAFE_LOAD"] = "1"
    import ultralytics
    from ultralytics import utils

    from vision.model_files import ultralytics_safe_load
    ultralytics_safe_load()

    # Wherever ultralytics settled (it may have been imported before us), put the fonts there.
    install_fonts(Path(utils.USER_CONFIG_DIR))
    if utils.SETTINGS.get("sync", True):
        utils.SETTINGS.update({"sync": False})
    # no training integration: each is imported when its package is installed and may reach a
    # service (ray, installed with the [scale] extra, opens sockets when ray.tune is imported)
    off = {k: False for k in ("clearml", "comet", "dvc", "mlflow", "raytune", "tensorboard", "wandb")
           if utils.SETTINGS.get(k) is not False}
    if off:
        utils.SETTINGS.update(off)
    return ultralytics
