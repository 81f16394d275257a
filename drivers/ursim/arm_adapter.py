"""The arm behind the wire simulator: the drivers' ``SimArm`` seen through the few calls the
controller emulation needs.

One arm model serves the in-process ``MockRobot`` and this simulator, so servo lag,
limits, safety stops and the watchdog behave the same on both paths. What SimArm
lacks for URScript's trajectory commands (movel, speedj, ...) is a stiff position
reference: ``track`` feeds one through servoJ with the shortest filter and the
highest gain the controller accepts, so a generated trajectory is followed with
sub-millimetre lag while still passing the arm's speed/acceleration limits.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np
import pinocchio as pin

from drivers.mock_robot import STEP, ArmParams, SimArm
from drivers.robot import RobotMode, RobotState, RuntimeState, SafetyBit, SafetyMode
from planning.ur5e import UR5e

TRACK_GAIN = 2000.0     # the top of the servo gain range


class Arm(Protocol):
    """What the controller emulation calls (``ArmAdapter`` implements it over ``SimArm``)."""

    kin: UR5e

    def step(self, dt: float) -> None: ...
    def sense(self, noisy: bool) -> RobotState: ...
    def servo(self, q, t: float, lookahead: float, gain: float) -> bool: ...
    def track(self, q_ref) -> bool: ...
    def move_j(self, q, v: float, a: float) -> bool: ...
    def stop(self, a_joint: float) -> None: ...


class ArmAdapter:
    """``SimArm`` plus a stiff tracking mode, TCP changes and the runtime-state conventions of a
    controller whose control script starts only when a client uploads it."""

    def __init__(self, q0=None, tcp_offset=None, params: ArmParams | None = None, seed: int = 0,
                 noisy: bool = True):
        self.kin = UR5e(None if tcp_offset is None else np.asarray(tcp_offset, dtype=float))
        self.sim = SimArm(self.kin, params, q0, seed)
        # A real controller boots with no program running; the client's script starts it.
        self.sim.runtime_state = RuntimeState.STOPPED
        self.sim.reason = "no program running"
        self.noisy = bool(noisy)

    # -- passthrough state -------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        return self.sim.q

    @property
    def dq(self) -> np.ndarray:
        return self.sim.dq

    @property
    def target_q(self) -> np.ndarray:
        return self.sim.target if self.sim.mode in ("servo", "move") else self.sim.q

    @property
    def target_qd(self) -> np.ndarray:
        return self.sim.dq_filt if self.sim.mode == "servo" else self.sim.dq

    @property
    def safety_mode(self) -> int:
        return int(self.sim.safety_mode)

    @property
    def safety_bits(self) -> int:
        return int(self.sim.bits)

    @property
    def runtime_state(self) -> int:
        return int(self.sim.runtime_state)

    @property
    def robot_mode(self) -> int:
        return int(self.sim.robot_mode)

    @robot_mode.setter
    def robot_mode(self, mode: int) -> None:
        self.sim.robot_mode = RobotMode(mode)

    @property
    def reason(self) -> str:
        return self.sim.reason

    @property
    def playing(self) -> bool:
        return self.sim.runtime_state == RuntimeState.PLAYING

    def safe_to_run(self) -> bool:
        return (self.sim.safety_mode in (SafetyMode.NORMAL, SafetyMode.REDUCED)
                and self.sim.robot_mode == RobotMode.RUNNING)

    def sense(self, noisy: bool | None = None) -> RobotState:
        return self.sim.sense(self.noisy if noisy is None else noisy)

    def step(self, dt: float = STEP) -> None:
        self.sim.step(dt)

    # -- motion ------------------------------------------------------------------
    def servo(self, q, t: float = STEP, lookahead: float = 0.1, gain: float = 300.0) -> bool:
        return self.sim.command_servo_j(np.asarray(q, dtype=float), t, lookahead, gain)

    def track(self, q_ref) -> bool:
        """Follow a controller-generated reference: no lookahead smoothing, top gain."""
        return self.sim.command_servo_j(np.asarray(q_ref, dtype=float), STEP, STEP, TRACK_GAIN)

    def move_j(self, q, v: float, a: float) -> bool:
        return self.sim.command_move_j(np.asarray(q, dtype=float), v, a)

    def move_done(self) -> bool:
        return self.sim.move_done()

    def at_rest(self, tol: float = 1e-6) -> bool:
        return self.sim.at_rest(tol)

    def idle(self) -> None:
        """End a finished motion so the arm holds still."""
        if self.sim.mode == "move":
            self.sim.mode = "idle"

    def stop(self, a_joint: float) -> None:
        self.sim.command_stop(a_joint)

    # -- programs, safety, watchdog ----------------------------------------------
    def start_program(self) -> bool:
        return self.sim.restart_program()

    def end_program(self, reason: str) -> None:
        self.sim.program_fault(reason)

    def protective_stop(self, reason: str) -> None:
        self.sim.protective_stop(reason)

    def emergency_stop(self, reason: str) -> None:
        self.sim.emergency_stop(reason)
        self.sim.robot_mode = RobotMode.POWER_OFF     # an e-stop cuts arm power

    def safeguard_stop(self, reason: str) -> None:
        """A safeguard input opened (light curtain, door): category 2 stop; the program halts here."""
        self.sim.safety_mode = SafetyMode.SAFEGUARD_STOP
        self.sim.bits = SafetyBit.SAFEGUARD_STOPPED | SafetyBit.STOPPED_DUE_TO_SAFETY
        self.sim.program_fault(reason)

    def release_safeguard_stop(self) -> None:
        if self.sim.safety_mode == SafetyMode.SAFEGUARD_STOP:
            self.sim.safety_mode, self.sim.bits = SafetyMode.NORMAL, SafetyBit.NORMAL_MODE

    def unlock_protective_stop(self) -> None:
        self.sim.unlock_protective_stop()

    def release_emergency_stop(self) -> None:
        """Twist the button free: safety is normal again, the arm stays unpowered until power on."""
        was_estopped = self.sim.safety_mode in (SafetyMode.ROBOT_EMERGENCY_STOP,
                                                SafetyMode.SYSTEM_EMERGENCY_STOP)
        self.sim.release_emergency_stop()
        if was_estopped:
            self.sim.robot_mode = RobotMode.POWER_OFF

    def set_watchdog(self, min_frequency: float) -> None:
        self.sim.set_watchdog(min_frequency)

    def kick_watchdog(self) -> None:
        self.sim.kick_watchdog()

    def set_tcp(self, tcp_pose) -> None:
        """URScript set_tcp: a new flange -> TCP transform for every pose the controller reports."""
        self.kin = UR5e(np.asarray(tcp_pose, dtype=float))
        self.sim.kin = self.kin

    def tcp_offset(self) -> np.ndarray:
        T = self.kin.flange_T_tcp
        return np.concatenate([T[:3, 3], pin.log3(T[:3, :3])])
