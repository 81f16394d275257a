"""A simulated Robotiq 2F-85: the register model (shared with the fake URCap server) and the mock driver.

``GripperModel`` holds the URCap variables and moves the fingers when stepped:
full stroke (pos 0 -> 230) in ~0.7 s at SPE 255, ~5 s at SPE 0 (the 2F-85's
20-150 mm/s); activation takes ``activation_time``. Closing on an object of
width ``object_width`` (m) stops the fingers there with OBJ = 2. A listener
(the simulated strip) hears ``("grasp", t, width)`` when the fingers stop on the
object and ``("release", t, width)`` when they open off it.
"""
from __future__ import annotations

from collections.abc import Callable

from drivers.clock import Clock
from drivers.gripper import (
    POS_CLOSED,
    GripperError,
    GripperState,
    ObjectStatus,
    check_byte,
    pos_from_width,
    width_from_pos,
)

FULL_STROKE_TIME = 0.7     # s at SPE 255
MIN_SPEED_RATIO = 20.0 / 150.0

Listener = Callable[[str, float, float], None]


def strip_listener(strip) -> Listener:
    """A listener that lets go of the simulated strip (``SimStrip.release(t)``) when the fingers open."""
    def on_event(event: str, t: float, width: float) -> None:
        if event == "release" and getattr(strip, "held", True):
            strip.release(t)
    return on_event


class GripperModel:
    """URCap variables and finger motion; ``step(dt)`` advances it (one owner, no clock)."""

    READ_ONLY = ("STA", "PRE", "OBJ", "FLT")
    WRITABLE = ("ACT", "GTO", "ATR", "ADR", "FOR", "SPE", "POS")

    def __init__(self, object_width: float | Callable[[], float | None] | None = None,
                 activation_time: float = 1.0, listener: Listener | None = None, t0: float = 0.0):
        self.t = t0
        self.object_width = object_width
        self.activation_time = activation_time
        self.listener = listener
        self.act = self.gto = self.atr = self.adr = 0
        self.force, self.speed = 0, 0
        self.pre = 0                 # requested position
        self.pos = 0.0               # actual position (float while moving)
        self.sta = 0
        self.obj = ObjectStatus.AT_POSITION
        self.flt = 0
        self.estopped = False
        self.holding = False
        self._activating_until = None

    def _width_obj(self) -> float | None:
        w = self.object_width() if callable(self.object_width) else self.object_width
        return None if w is None else float(w)

    def _notify(self, event: str) -> None:
        if self.listener is not None:
            self.listener(event, self.t, width_from_pos(self.pos))

    # -- URCap variables -----------------------------------------------------------
    def get(self, var: str) -> int | str:
        if self.estopped:
            return "?"
        v = {"ACT": self.act, "GTO": self.gto, "ATR": self.atr, "ADR": self.adr, "FOR": self.force,
             "SPE": self.speed, "POS": round(self.pos), "STA": self.sta, "PRE": self.pre,
             "OBJ": int(self.obj), "FLT": self.flt}
        if var not in v:
            raise KeyError(var)
        return v[var]

    def set(self, values: dict[str, int]) -> None:
        """One SET line: values apply together (POS/SPE/FOR before GTO, as the URCap does)."""
        for k in values:
            if k not in self.WRITABLE:
                raise KeyError(k)
        for k in ("POS", "SPE", "FOR", "ATR", "ADR"):
            if k in values:
                v = check_byte(k, values[k])
                if k == "POS":
                    self.pre = v
                elif k == "SPE":
                    self.speed = v
                elif k == "FOR":
                    self.force = v
                elif k == "ATR":
                    self.atr = v
                else:
                    self.adr = v
        if "ACT" in values:
            act = 1 if int(values["ACT"]) else 0
            if act and not self.act:
                self.sta = 1
                self._activating_until = self.t + self.activation_time
            elif not act:
                self.sta, self.gto, self._activating_until = 0, 0, None
                self.flt = 0
            self.act = act
        if "GTO" in values:
            self.gto = 1 if int(values["GTO"]) else 0
            if self.gto:
                if self.sta != 3:
                    self.flt = 0x07 if not self.act else 0x05
                    self.gto = 0
                else:
                    self.flt = 0
                    self.obj = ObjectStatus.MOVING

    # -- motion ------------------------------------------------------------------------
    def rate(self) -> float:
        """Finger speed in pos units per second for the current SPE."""
        frac = MIN_SPEED_RATIO + (1.0 - MIN_SPEED_RATIO) * self.speed / 255.0
        return POS_CLOSED / FULL_STROKE_TIME * frac

    def step(self, dt: float) -> None:
        self.t += dt
        if self._activating_until is not None and self.t >= self._activating_until:
            self._activating_until = None
            self.sta = 3
            self.pos, self.pre = 0.0, 0
        if self.estopped or self.sta != 3 or not self.gto or self.obj != ObjectStatus.MOVING:
            return
        target = float(self.pre)
        w = self._width_obj()
        contact = None if w is None else float(pos_from_width(w))
        d = target - self.pos
        step = self.rate() * dt
        # Closing onto the object: stop at its width.
        if d > 0 and contact is not None and self.pos <= contact < target and self.pos + step >= contact:
            self.pos = contact
            self.obj = ObjectStatus.OBJECT_CLOSING
            self.holding = True
            self._notify("grasp")
            return
        if abs(d) <= step:
            self.pos = target
            self.obj = ObjectStatus.AT_POSITION
        else:
            self.pos += step if d > 0 else -step
        if self.holding and d < 0 and (contact is None or self.pos < contact - 1.0):
            self.holding = False
            self._notify("release")


class MockGripper:
    """The ``Gripper`` protocol over a ``GripperModel`` stepped on the shared clock."""

    STEP = 0.005

    def __init__(self, clock: Clock, object_width=None, listener: Listener | None = None,
                 activation_time: float = 1.0):
        self.clock = clock
        self.model = GripperModel(object_width, activation_time, listener, t0=clock.now())
        self.connected = False

    def _sync(self) -> None:
        now = self.clock.now()
        m = self.model
        while m.t + self.STEP <= now + 1e-12:
            m.step(self.STEP)
        if now > m.t:
            m.step(now - m.t)

    def _require(self, what: str) -> None:
        if not self.connected:
            raise GripperError(f"gripper {what}: not connected (fix: connect() first)")

    def connect(self) -> None:
        self.connected = True

    def disconnect(self) -> None:
        self.connected = False

    def activate(self, timeout: float = 5.0) -> None:
        self._require("activate")
        self._sync()
        if self.model.sta == 3:
            return
        self.model.set({"ACT": 0})
        self.model.set({"ACT": 1})
        t_end = self.clock.now() + timeout
        while self.model.sta != 3:
            if self.clock.now() > t_end:
                raise GripperError(f"gripper activate: not active after {timeout} s (STA {self.model.sta})")
            self.clock.sleep_until(self.clock.now() + self.STEP)
            self._sync()

    def move(self, pos: int, speed: int = 255, force: int = 100) -> None:
        self._require("move")
        self._sync()
        if self.model.estopped:
            raise GripperError("gripper move: the gripper is e-stopped ('?')")
        self.model.set({"POS": check_byte("pos", pos), "SPE": check_byte("speed", speed),
                        "FOR": check_byte("force", force), "GTO": 1})
        if self.model.flt:
            raise GripperError(f"gripper move: refused, {self.state().fault_text}")

    def open(self, speed: int = 255, force: int = 100) -> None:
        self.move(0, speed, force)

    def close(self, force: int = 100, speed: int = 255) -> None:
        self.move(255, speed, force)

    def state(self) -> GripperState:
        self._require("state")
        self._sync()
        m = self.model
        return GripperState(t=self.clock.now(), pos=round(m.pos), requested=m.pre, activated=m.sta == 3,
                            object_status=int(m.obj), fault=m.flt, estopped=m.estopped)

    def wait(self, timeout: float = 3.0) -> GripperState:
        t_end = self.clock.now() + timeout
        st = self.state()
        while st.moving and not st.estopped:
            if self.clock.now() > t_end:
                raise GripperError(f"gripper wait: still moving after {timeout} s (pos {st.pos})")
            self.clock.sleep_until(self.clock.now() + self.STEP)
            st = self.state()
        if st.fault:
            raise GripperError(f"gripper: {st.fault_text}")
        return st

    # -- faults ----------------------------------------------------------------------
    def inject(self, fault: str, code: int = 0x0E) -> None:
        """``estop`` (values read '?', no motion), ``fault`` (FLT = code, motion stops), ``clear``."""
        self._sync()
        m = self.model
        if fault == "estop":
            m.estopped = True
        elif fault == "fault":
            m.flt = int(code)
            m.gto = 0
            if m.obj == ObjectStatus.MOVING:
                m.obj = ObjectStatus.AT_POSITION
        elif fault == "clear":
            m.estopped, m.flt = False, 0
        else:
            raise ValueError(f"MockGripper.inject: unknown fault {fault!r} (use estop | fault | clear)")
