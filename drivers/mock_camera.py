"""A camera that renders the simulated strip through the pinhole camera model, on the shared clock.

Frames are due at ``t0 + n / fps``; ``latest()`` renders the newest frame due at
``clock.now()`` (lazily, so in a lock-step dry run it costs one render per frame
actually looked at) and counts the frames in between as dropped, as a real
camera whose reader keeps only the latest frame would. The image comes from
``drivers.sim.render.SceneRenderer`` (``SceneRender`` below; ``tray`` and ``style`` go to
it); ``render(camera_model, strip_xyphi, dlo, extras, rng) -> BGR`` can replace it (tests,
or a cheaper renderer).

Faults (``inject``): ``dropout`` (no new frames for ``duration``: latest() keeps
returning the last one, the gap counts as dropped), ``frozen`` (new indices and
timestamps but the same image, a stuck driver).
"""
from __future__ import annotations

import math

import numpy as np

from drivers.camera import Frame
from drivers.clock import Clock


class SceneRender:
    """The default renderer: ``drivers.sim.render.SceneRenderer``, its static layer (background,
    clutter, tray) drawn once on the first frame, then the strip and the gripper per frame."""

    def __init__(self, tray=None, style=None, geometry=None):
        self.tray, self.style, self.geometry = tray, style, geometry
        self._r = None

    def __call__(self, camera_model, strip, dlo, extras, rng):
        if self._r is None:
            from drivers.sim.render import SceneRenderer  # the simulation engineer's renderer
            self._r = SceneRenderer(camera_model, dlo, tray=self.tray, style=self.style, rng=rng,
                                    geometry=self.geometry)
        return self._r.render(strip, extras.get("gripper"), rng)[0]


def world_scene(world) -> tuple[np.ndarray, dict]:
    """What the renderer needs from the simulated world: the strip (N, 3) [x, y, phi] and extras."""
    if world is None:
        return np.zeros((0, 3)), {}
    strip = np.asarray(world.shape(), dtype=float)
    if strip.size == 0:
        strip = np.zeros((0, 3))
    extras = {}
    for name in ("gripper", "held", "events"):
        v = getattr(world, name, None)
        if v is not None and not callable(v):
            extras[name] = v
    return strip, extras


class MockCamera:
    def __init__(self, camera_model, world, dlo, clock: Clock, fps: float = 30.0, seed: int = 0,
                 render=None, tray=None, style=None):
        if not fps > 0:
            raise ValueError(f"MockCamera: fps must be > 0, got {fps}")
        self.camera_model = camera_model
        self.world = world
        self.dlo = dlo
        self.clock = clock
        self.fps = float(fps)
        self.rng = np.random.default_rng(seed)
        self.render = render or SceneRender(tray=tray, style=style)
        self.dropped = 0
        self.renders = 0
        self._t0: float | None = None
        self._last: Frame | None = None
        self._last_due = -1
        self._dropout_until = -math.inf
        self._frozen_until = -math.inf

    def start(self) -> None:
        if self._t0 is None:
            self._t0 = self.clock.now()

    def stop(self) -> None:
        self._t0 = None

    def inject(self, fault: str, duration: float = 1.0) -> None:
        until = self.clock.now() + float(duration)
        if fault == "dropout":
            self._dropout_until = until
        elif fault == "frozen":
            self._frozen_until = until
        else:
            raise ValueError(f"MockCamera.inject: unknown fault {fault!r} (use dropout | frozen)")

    def newest_t(self) -> float | None:
        """Capture time of the newest frame the camera has delivered or has ready now, without
        rendering it: what a staleness monitor asks while perception is busy with an older frame
        (a real camera's reader thread keeps capturing meanwhile). In a dropout no new frame comes."""
        if self._t0 is None:
            return None
        n = math.floor((self.clock.now() - self._t0) * self.fps + 1e-9)
        t = self._t0 + n / self.fps
        if t < self._dropout_until:
            return None if self._last is None else self._last.t
        return t

    def latest(self) -> Frame | None:
        if self._t0 is None:
            return None
        now = self.clock.now()
        n = math.floor((now - self._t0) * self.fps + 1e-9)
        if n <= self._last_due:
            return self._last
        t = self._t0 + n / self.fps
        skipped = n - self._last_due - 1
        if t < self._dropout_until:
            self.dropped += skipped + 1
            self._last_due = n
            return self._last
        self.dropped += skipped
        self._last_due = n
        if t < self._frozen_until and self._last is not None:
            image = self._last.image
        else:
            strip, extras = world_scene(self.world)
            extras["t"] = t
            image = self.render(self.camera_model, strip, self.dlo, extras, self.rng)
            self.renders += 1
        self._last = Frame(image=image, t=t, index=n, dropped=self.dropped)
        return self._last
