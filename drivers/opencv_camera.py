"""A camera through OpenCV ``VideoCapture``: a device index, a video file or a URL.

A reader thread grabs frames as they come and keeps only the latest one, so a
slow consumer never works on an old image; frames overwritten before anyone
took them count as dropped. Each frame gets the host-clock time at grab (and
the video position for files). Files play at their own frame rate by default
(``pace``), as a camera would deliver them; ``loop`` restarts them at the end.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from typing import Self

import cv2

from drivers.camera import Frame
from drivers.clock import Clock, WallClock


class CameraError(RuntimeError):
    """The camera could not be opened or stopped delivering frames."""


class OpenCVCamera:
    def __init__(self, source: int | str = 0, width: int | None = None, height: int | None = None,
                 fps: float | None = None, exposure: float | None = None, clock: Clock | None = None,
                 pace: bool | None = None, loop: bool = False, backend: int | None = None,
                 max_read_failures: int = 50):
        self.source = source
        self.width, self.height, self.fps, self.exposure = width, height, fps, exposure
        self.clock = clock or WallClock()
        self.is_file = isinstance(source, str) and "://" not in source
        self.pace = self.is_file if pace is None else bool(pace)
        self.loop = loop
        self.backend = backend
        self.max_read_failures = max_read_failures
        self.dropped = 0
        self.frames_read = 0
        self.eof = False
        self.error = ""
        self.actual_fps = 0.0
        self._cap = None
        self._latest: Frame | None = None
        self._taken = True
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _open(self):
        cap = cv2.VideoCapture(self.source) if self.backend is None else cv2.VideoCapture(self.source,
                                                                                          self.backend)
        if not cap.isOpened():
            raise CameraError(f"camera {self.source!r}: cannot open (fix: check the device index, "
                              f"the file path or the URL)")
        if self.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(self.width))
        if self.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(self.height))
        if self.fps:
            cap.set(cv2.CAP_PROP_FPS, float(self.fps))
        if self.exposure is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 0.25)   # V4L2: manual exposure
            cap.set(cv2.CAP_PROP_EXPOSURE, float(self.exposure))
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)             # devices: do not queue stale frames
        return cap

    def start(self) -> None:
        if self._thread is not None:
            return
        self._cap = self._open()
        src_fps = self._cap.get(cv2.CAP_PROP_FPS)
        self.actual_fps = float(src_fps) if src_fps and src_fps > 0 else float(self.fps or 30.0)
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name=f"camera-{self.source}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _reader(self) -> None:
        cap = self._cap
        failures = 0
        index = 0
        t_start = time.monotonic()
        period = 1.0 / self.actual_fps
        while not self._stop.is_set():
            if self.pace:
                dt = t_start + index * period - time.monotonic()
                if dt > 0:
                    self._stop.wait(dt)
                    if self._stop.is_set():
                        break
            ok = cap.grab()
            t = self.clock.now()
            if ok:
                ok, img = cap.retrieve()
            if not ok:
                if self.is_file:
                    if self.loop and self.frames_read > 0:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        continue
                    self.eof = True
                    return
                failures += 1
                if failures >= self.max_read_failures:
                    self.error = f"camera {self.source!r}: {failures} reads failed in a row"
                    return
                time.sleep(0.005)
                continue
            failures = 0
            pos = cap.get(cv2.CAP_PROP_POS_MSEC) if self.is_file else -1.0
            frame = Frame(image=img, t=t, index=index, dropped=0,
                          source_t=pos / 1000.0 if pos >= 0 else None)
            with self._lock:
                if not self._taken:
                    self.dropped += 1
                self._latest = frame
                self._taken = False
            index += 1
            self.frames_read += 1

    def newest_t(self) -> float | None:
        """Capture time of the newest frame the reader thread holds (None before the first)."""
        f = self._latest
        return None if f is None else f.t

    def latest(self) -> Frame | None:
        with self._lock:
            f = self._latest
            if f is None:
                return None
            self._taken = True
            return dataclasses.replace(f, dropped=self.dropped)

    def wait_frame(self, after_index: int = -1, timeout: float = 2.0) -> Frame | None:
        """Block until a frame newer than ``after_index`` exists (tests, startup); None at timeout or EOF."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            f = self._latest
            if f is not None and f.index > after_index:
                return self.latest()
            if self.eof or self.error or not self.running:
                f = self._latest
                return self.latest() if f is not None and f.index > after_index else None
            time.sleep(0.002)
        return None
