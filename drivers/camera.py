"""The camera protocol and its frames.

``latest()`` returns the newest frame (or None before the first): perception
works on the latest image, never on a queue that grows behind it. ``dropped``
counts frames the camera produced that nobody took (overwritten by a newer one,
or lost in a dropout), cumulative since ``start()``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class Frame:
    image: np.ndarray            # BGR uint8 (H, W, 3)
    t: float                     # s, capture time on the host clock the camera was given
    index: int                   # frame number since start (gaps = dropped frames)
    dropped: int = 0             # cumulative dropped frames at this frame
    source_t: float | None = None   # s, the source's own timestamp (video position), when it has one


@runtime_checkable
class Camera(Protocol):
    def start(self) -> None: ...

    def stop(self) -> None: ...

    def latest(self) -> Frame | None: ...
