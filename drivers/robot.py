"""The robot protocol, its state and the controller's mode codes (UR e-Series, as RTDE reports them).

Both ``MockRobot`` and ``URRTDERobot`` implement ``Robot``. Units: SI, UR poses
[x, y, z, rx, ry, rz] (rotation vector) in the robot base frame.

``RobotState.t`` is on the host clock the driver was given (the mock samples it;
the real driver maps the controller timestamp onto it once at connect), so a
frozen state stream shows as ``clock.now() - state.t`` growing.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


class SafetyMode(enum.IntEnum):
    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9


class RobotMode(enum.IntEnum):
    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class RuntimeState(enum.IntEnum):
    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class SafetyBit(enum.IntFlag):
    """RTDE ``safety_status_bits``."""

    NORMAL_MODE = 1 << 0
    REDUCED_MODE = 1 << 1
    PROTECTIVE_STOPPED = 1 << 2
    RECOVERY_MODE = 1 << 3
    SAFEGUARD_STOPPED = 1 << 4
    SYSTEM_EMERGENCY_STOPPED = 1 << 5
    ROBOT_EMERGENCY_STOPPED = 1 << 6
    EMERGENCY_STOPPED = 1 << 7
    VIOLATION = 1 << 8
    FAULT = 1 << 9
    STOPPED_DUE_TO_SAFETY = 1 << 10


class Fault(str, enum.Enum):
    """Faults a mock robot can be given (``MockRobot.inject``) and reasons a driver reports."""

    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    LINK_LOSS = "link_loss"
    LATENCY_SPIKE = "latency_spike"
    FROZEN_STATE = "frozen_state"
    WATCHDOG = "watchdog"
    IK_FAILURE = "ik_failure"


# Safety modes in which the arm may move.
MOVING_SAFETY_MODES = (SafetyMode.NORMAL, SafetyMode.REDUCED)

# Servo argument ranges the ur_rtde client accepts (it rejects values outside).
LOOKAHEAD_RANGE = (0.03, 0.2)
GAIN_RANGE = (100.0, 2000.0)


class RobotError(RuntimeError):
    """A command the controller refused or could not run (not a lost link)."""


@dataclass
class RobotState:
    t: float                                   # s, host clock (see module doc)
    q: np.ndarray                              # rad (6,)
    dq: np.ndarray                             # rad/s (6,)
    tcp_pose: np.ndarray                       # UR pose (6,)
    tcp_speed: np.ndarray                      # [v (m/s), w (rad/s)] in base axes (6,)
    tcp_force: np.ndarray                      # [F (N), M (N m)] at the TCP (6,)
    robot_mode: int = int(RobotMode.RUNNING)
    safety_mode: int = int(SafetyMode.NORMAL)
    safety_status_bits: int = int(SafetyBit.NORMAL_MODE)
    runtime_state: int = int(RuntimeState.PLAYING)
    connected: bool = True
    reason: str = ""                           # why the arm does not move ("" when it may)
    extra: dict = field(default_factory=dict)

    @property
    def protective_stopped(self) -> bool:
        return bool(self.safety_status_bits & SafetyBit.PROTECTIVE_STOPPED)

    @property
    def emergency_stopped(self) -> bool:
        return bool(self.safety_status_bits & SafetyBit.EMERGENCY_STOPPED)

    @property
    def can_move(self) -> bool:
        return (self.connected and self.safety_mode in MOVING_SAFETY_MODES
                and self.runtime_state == RuntimeState.PLAYING)


def describe_stop(safety_mode: int, bits: int, runtime_state: int, connected: bool = True) -> str:
    """A short reason the arm cannot move, from the codes the controller reports ("" when it can)."""
    if not connected:
        return "link lost"
    if bits & SafetyBit.EMERGENCY_STOPPED or safety_mode in (SafetyMode.ROBOT_EMERGENCY_STOP,
                                                             SafetyMode.SYSTEM_EMERGENCY_STOP):
        return "emergency stop"
    if bits & SafetyBit.PROTECTIVE_STOPPED or safety_mode == SafetyMode.PROTECTIVE_STOP:
        return "protective stop"
    if safety_mode not in MOVING_SAFETY_MODES:
        try:
            return f"safety mode {SafetyMode(safety_mode).name}"
        except ValueError:
            return f"safety mode {safety_mode}"
    if runtime_state != RuntimeState.PLAYING:
        try:
            return f"control script not running ({RuntimeState(runtime_state).name})"
        except ValueError:
            return f"control script not running (runtime state {runtime_state})"
    return ""


@runtime_checkable
class Robot(Protocol):
    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def reconnect(self) -> bool: ...

    def state(self) -> RobotState:
        """Latest state; raises ConnectionError when the link is lost."""
        ...

    def servo_j(self, q, dt: float, lookahead: float, gain: float) -> None: ...

    def servo_l(self, pose, dt: float, lookahead: float, gain: float) -> None: ...

    def servo_stop(self, a: float = 10.0) -> None: ...

    def stop_l(self, a: float = 10.0) -> None: ...

    def move_j(self, q, v: float = 1.05, a: float = 1.4) -> None: ...

    def trigger_protective_stop(self) -> None: ...

    def set_watchdog(self, min_frequency: float) -> None: ...

    def kick_watchdog(self) -> None: ...


def check_servo_args(dt: float, lookahead: float, gain: float) -> None:
    """Reject servo arguments the ur_rtde client would reject, in the same words for every driver."""
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError(f"servo: dt must be > 0, got {dt}")
    if not LOOKAHEAD_RANGE[0] <= lookahead <= LOOKAHEAD_RANGE[1]:
        raise ValueError(f"servo: lookahead must be in [{LOOKAHEAD_RANGE[0]}, {LOOKAHEAD_RANGE[1]}] s, "
                         f"got {lookahead}")
    if not GAIN_RANGE[0] <= gain <= GAIN_RANGE[1]:
        raise ValueError(f"servo: gain must be in [{GAIN_RANGE[0]:.0f}, {GAIN_RANGE[1]:.0f}], got {gain}")


def as_joint_vector(q, name: str = "q") -> np.ndarray:
    a = np.asarray(q, dtype=float).reshape(-1)
    if a.shape != (6,):
        raise ValueError(f"{name}: expected 6 values, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite, got {a.tolist()}")
    return a
