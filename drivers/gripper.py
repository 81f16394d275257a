"""The gripper protocol and state: a Robotiq 2F-85 as its URCap reports it.

Positions are the URCap's 0-255 (0 open, 255 closed); ``width_from_pos`` maps
them to the finger gap of the 2F-85 (85 mm stroke, linear; the fingers meet at
about 230). Object status (OBJ): 0 moving, 1 stopped on an object while
opening, 2 stopped on an object while closing, 3 at the requested position, no
object. Status (STA): 0 reset, 1 activating, 3 active. FLT: fault code, 0 none.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

STROKE = 0.085          # m, 2F-85 opening at pos 0
POS_CLOSED = 230        # the fingers touch (width 0) from about here


class ObjectStatus(enum.IntEnum):
    MOVING = 0
    OBJECT_OPENING = 1
    OBJECT_CLOSING = 2
    AT_POSITION = 3


FAULTS = {
    0x00: "no fault",
    0x05: "action delayed: activation (reactivation) must complete first",
    0x07: "the activation bit must be set before moving",
    0x08: "maximum operating temperature exceeded",
    0x09: "no communication for at least 1 s",
    0x0A: "under minimum operating voltage",
    0x0B: "automatic release in progress",
    0x0C: "internal fault",
    0x0D: "activation fault",
    0x0E: "overcurrent triggered",
    0x0F: "automatic release completed",
}


class GripperError(RuntimeError):
    """The gripper refused a command, faulted, or did not answer in time."""


def width_from_pos(pos: float) -> float:
    return STROKE * max(0.0, 1.0 - float(pos) / POS_CLOSED)


def pos_from_width(width: float) -> int:
    w = min(max(float(width), 0.0), STROKE)
    return round(POS_CLOSED * (1.0 - w / STROKE))


@dataclass
class GripperState:
    t: float                     # s, host clock of the reading
    pos: int                     # 0-255 actual position (POS)
    requested: int               # 0-255 echo of the requested position (PRE)
    activated: bool              # STA == 3
    object_status: int           # OBJ (ObjectStatus)
    fault: int = 0               # FLT, 0 none
    estopped: bool = False       # the URCap answered '?' (the robot is e-stopped)
    connected: bool = True

    @property
    def object_detected(self) -> bool:
        return self.object_status in (ObjectStatus.OBJECT_OPENING, ObjectStatus.OBJECT_CLOSING)

    @property
    def moving(self) -> bool:
        return self.object_status == ObjectStatus.MOVING

    @property
    def width(self) -> float:
        return width_from_pos(self.pos)

    @property
    def fault_text(self) -> str:
        return FAULTS.get(self.fault, f"fault 0x{self.fault:02X}")


@runtime_checkable
class Gripper(Protocol):
    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def activate(self, timeout: float = 5.0) -> None: ...

    def move(self, pos: int, speed: int = 255, force: int = 100) -> None: ...

    def open(self, speed: int = 255, force: int = 100) -> None: ...

    def close(self, force: int = 100, speed: int = 255) -> None: ...

    def state(self) -> GripperState: ...

    def wait(self, timeout: float = 3.0) -> GripperState:
        """Block until the fingers stop (OBJ != 0); raises GripperError on timeout or fault."""
        ...


def check_byte(name: str, v) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"gripper {name}: must be an integer 0-255, got {v!r}")
    iv = round(v)
    if not 0 <= iv <= 255:
        raise ValueError(f"gripper {name}: must be in 0-255, got {v!r}")
    return iv
