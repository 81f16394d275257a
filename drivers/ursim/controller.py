"""The simulated UR e-Series controller: arm, RTDE registers, runtime state, safety and faults,
stepped on a 500 Hz clock.

Every cycle (2 ms): apply the client inputs that are due, run one step of the
program (the emulated control script: its main loop and threads each advance one
``sync()``), step the arm, then publish an immutable ``Snapshot`` that the RTDE
senders encode. One lock guards all controller state; the servers take it only
for short register reads/writes, so the cycle is never blocked on a socket.
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from drivers.robot import RobotMode, RuntimeState, SafetyBit, SafetyMode
from drivers.ursim.arm_adapter import ArmAdapter

log = logging.getLogger("ursim.controller")

N_REG = 48
OUT_INT_NAMES = [f"output_int_register_{i}" for i in range(N_REG)]
OUT_DOUBLE_NAMES = [f"output_double_register_{i}" for i in range(N_REG)]
IN_INT_NAMES = [f"input_int_register_{i}" for i in range(N_REG)]
IN_DOUBLE_NAMES = [f"input_double_register_{i}" for i in range(N_REG)]

SAFETY_NAMES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
ROBOT_MODE_NAMES = {m.value: m.name for m in RobotMode}
RUNTIME_NAMES = {m.value: m.name for m in RuntimeState}
JOINT_MODE = {int(RobotMode.RUNNING): 253, int(RobotMode.IDLE): 255, int(RobotMode.POWER_OFF): 239}


@dataclass
class SimConfig:
    """Everything a simulator instance is configured with (picklable, JSON-friendly)."""

    host: str = "127.0.0.2"
    q0: list | None = None                   # initial joints (default: UR5e.HOME_Q)
    tcp_offset: list | None = None           # flange -> TCP as a UR pose (default: the Robotiq TCP)
    polyscope_version: tuple = (5, 15, 0, 116000)
    serial_number: str = "20235500001"
    robot_model: str = "UR5"
    remote_control: bool = True              # what "is in remote control" answers
    unlock_delay_s: float = 5.0              # PolyScope refuses an unlock this soon after a protective stop
    script_start_delay_s: float = 0.03       # compile time before an uploaded script is PLAYING
    frequency: float = 500.0                 # controller cycle (e-Series)
    noisy: bool = True                       # encoder and F/T noise of the arm model
    seed: int = 0
    workspace: list | None = None            # [xmin, xmax, ymin, ymax, zmin, zmax] TCP box (safety limits)
    rtde_port: int = 30004
    dashboard_port: int = 29999
    script_port: int = 30003
    max_lifetime_s: float | None = None      # the simulator stops itself after this long (tests)
    force_limit: float = 150.0               # N, the controller's own TCP force limit (PolyScope's default):
                                             # above it the controller protective-stops by itself


@dataclass
class LinkFaults:
    delay: float = 0.0
    frozen: bool = False


class Snapshot:
    """One published controller cycle: every RTDE output value by name."""

    __slots__ = ("t", "tick", "values")

    def __init__(self, tick: int, t: float, values: dict):
        self.tick, self.t, self.values = tick, t, values

    def get(self, name: str):
        return self.values[name]


@dataclass
class Event:
    t: float
    text: str


@dataclass
class _Pending:
    program: object
    start_at: float
    source: str = ""


@dataclass
class Inputs:
    """Client-written registers (the controller side of the RTDE input recipes)."""

    ints: list = field(default_factory=lambda: [0] * N_REG)
    doubles: list = field(default_factory=lambda: [0.0] * N_REG)
    misc: dict = field(default_factory=dict)


class Controller:
    def __init__(self, cfg: SimConfig | None = None):
        self.cfg = cfg or SimConfig()
        self.dt = 1.0 / float(self.cfg.frequency)
        self.lock = threading.RLock()
        self.arm = ArmAdapter(self.cfg.q0, self.cfg.tcp_offset, seed=self.cfg.seed, noisy=self.cfg.noisy)
        self.inputs = Inputs()
        self.out_int = [0] * N_REG
        self.out_double = [0.0] * N_REG
        self.claims: dict[str, int] = {}        # input name -> RTDE connection id holding it
        self.program = None                     # the running program (script_port.Program)
        self.pending: _Pending | None = None
        self.program_name = ""
        self.loaded_program: str | None = None  # dashboard "load"
        self.tick = 0
        self.t = 0.0
        self.events: collections.deque[Event] = collections.deque(maxlen=500)
        self.q_hist: collections.deque = collections.deque(maxlen=1000)
        self.payload_mass = 0.0
        self.payload_cog = [0.0, 0.0, 0.0]
        self.ft_offset = np.zeros(6)
        self.speed_fraction = 1.0
        self.pstop_at: float | None = None      # wall time of the last protective stop
        self.popup = ""
        self.watchdog_register = IN_INT_NAMES[0]
        self._contact = np.zeros(6)             # injected external wrench at the TCP (a collision)
        self._contact_until = 0.0
        self._delay = 0.0
        self._delay_until = 0.0
        self._freeze_until = 0.0
        self._pending_inputs: collections.deque = collections.deque()
        self._prev_dq = np.zeros(6)
        self._prev_safety = self.arm.safety_mode
        self._exec_ms = 0.0
        self._snap: Snapshot | None = None
        self._snap_cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.publish()

    # -- events --------------------------------------------------------------------
    def log_event(self, text: str) -> None:
        self.events.append(Event(self.t, text))
        log.info("t=%.3f %s", self.t, text)

    # -- clock ---------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="ursim-controller", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        """Keep controller time on wall time: run every cycle that is due, then publish once."""
        dt = self.dt
        t0 = time.monotonic()
        done = 0
        while not self._stop.is_set():
            now = time.monotonic()
            due = int((now - t0) / dt) + 1 - done
            if due <= 0:
                time.sleep(max(0.0, t0 + done * dt - now))
                continue
            if due > 50:                 # stalled (machine overloaded): drop the lost time
                t0 = now - done * dt
                due = 1
            start = time.perf_counter()
            for _ in range(due):
                self.step()
                done += 1
            self._exec_ms = (time.perf_counter() - start) * 1e3 / due
            self.publish()

    def step(self) -> None:
        """One controller cycle."""
        with self.lock:
            now = time.monotonic()
            while self._pending_inputs and self._pending_inputs[0][0] <= now:
                self._apply_inputs(self._pending_inputs.popleft()[1])
            if self.pending is not None and now >= self.pending.start_at:
                self._launch(self.pending)
                self.pending = None
            if self.program is not None:
                try:
                    alive = self.program.step()
                except Exception as e:                    # an emulation bug must not kill the clock
                    log.exception("program step failed")
                    self.runtime_error(f"simulator error: {e}")
                    alive = False
                if not alive and self.arm.playing:
                    self.arm.end_program(f"program {self.program_name!r} finished")
            self.arm.step(self.dt)
            if self.program is not None and not self.arm.playing:
                self.program.kill()
                self.program = None
                self.log_event(f"program stopped: {self.arm.reason}")
            sm = self.arm.safety_mode
            if sm != self._prev_safety:
                self.log_event(f"safety mode {SAFETY_NAMES.get(self._prev_safety)} -> {SAFETY_NAMES.get(sm)}")
                if sm == SafetyMode.PROTECTIVE_STOP:
                    self.pstop_at = now
                self._prev_safety = sm
            self.q_hist.append(self.arm.q.copy())
            self.tick += 1
            self.t += self.dt

    # -- publishing ------------------------------------------------------------------
    def publish(self) -> None:
        with self.lock:
            snap = self._build_snapshot()
        with self._snap_cond:
            self._snap = snap
            self._snap_cond.notify_all()

    def latest(self) -> Snapshot:
        return self._snap

    def wait_snapshot(self, after_tick: int, timeout: float) -> Snapshot | None:
        with self._snap_cond:
            if self._snap is None or self._snap.tick <= after_tick:
                self._snap_cond.wait(timeout)
            snap = self._snap
        return snap if snap is not None and snap.tick > after_tick else None

    def _build_snapshot(self) -> Snapshot:
        arm = self.arm
        st = arm.sense()
        z6 = [0.0] * 6
        q, dq = st.q, st.dq
        qdd = (dq - self._prev_dq) / self.dt
        self._prev_dq = dq.copy()
        powered = arm.robot_mode in (RobotMode.IDLE, RobotMode.RUNNING, RobotMode.POWER_ON)
        playing = arm.playing
        contact = self._contact if time.monotonic() < self._contact_until else None
        raw = st.tcp_force if contact is None else st.tcp_force + contact
        force = raw - self.ft_offset
        target_q = arm.target_q
        elbow = arm.kin.data.oMi[3].translation.tolist()          # set by sense()'s kinematics
        target_pose = arm.kin.fk_pose(target_q)
        moving_ok = arm.safety_mode in (SafetyMode.NORMAL, SafetyMode.REDUCED)
        vals = {
            "timestamp": self.t, "target_q": target_q.tolist(), "target_qd": arm.target_qd.tolist(),
            "target_qdd": z6, "target_current": z6, "target_moment": z6, "actual_q": q.tolist(),
            "actual_qd": dq.tolist(), "actual_qdd": qdd.tolist(), "actual_current": z6,
            "actual_current_as_torque": z6, "actual_moment": z6, "joint_control_output": z6,
            "actual_TCP_pose": st.tcp_pose.tolist(), "actual_TCP_speed": st.tcp_speed.tolist(),
            "actual_TCP_force": force.tolist(), "target_TCP_pose": list(target_pose),
            "target_TCP_speed": st.tcp_speed.tolist(), "actual_digital_input_bits": 0,
            "joint_temperatures": [32.0] * 6, "actual_execution_time": self._exec_ms,
            "robot_mode": arm.robot_mode, "joint_mode": [JOINT_MODE.get(arm.robot_mode, 239)] * 6,
            "safety_mode": arm.safety_mode, "safety_status": arm.safety_mode,
            "actual_tool_accelerometer": [0.0, 0.0, 9.81],
            "speed_scaling": 1.0 if moving_ok else 0.0, "target_speed_fraction": self.speed_fraction,
            "actual_momentum": 0.0, "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0 if powered else 0.0, "actual_robot_current": 0.8 if powered else 0.0,
            "actual_joint_voltage": [48.0 if powered else 0.0] * 6, "actual_digital_output_bits": 0,
            "runtime_state": arm.runtime_state, "elbow_position": elbow, "elbow_velocity": [0.0] * 3,
            "robot_status_bits": (1 if powered else 0) | (2 if playing else 0),
            "safety_status_bits": arm.safety_bits, "analog_io_types": 0,
            "standard_analog_input0": 0.0, "standard_analog_input1": 0.0, "standard_analog_output0": 0.0,
            "standard_analog_output1": 0.0, "io_current": 0.0, "euromap67_input_bits": 0,
            "euromap67_output_bits": 0, "euromap67_24V_voltage": 0.0, "euromap67_24V_current": 0.0,
            "tool_mode": 0, "tool_analog_input_types": 0, "tool_analog_input0": 0.0, "tool_analog_input1": 0.0,
            "tool_output_voltage": 24, "tool_output_current": 0.0, "tool_temperature": 32.0,
            "tcp_force_scalar": float(np.linalg.norm(force[:3])), "output_bit_registers0_to_31": 0,
            "output_bit_registers32_to_63": 0, "ft_raw_wrench": raw.tolist(),
            "payload": self.payload_mass, "payload_cog": list(self.payload_cog), "payload_inertia": z6,
            "script_control_line": 0,
        }
        vals.update(zip(OUT_INT_NAMES, self.out_int))
        vals.update(zip(OUT_DOUBLE_NAMES, self.out_double))
        vals.update(zip(IN_INT_NAMES, self.inputs.ints))
        vals.update(zip(IN_DOUBLE_NAMES, self.inputs.doubles))
        return Snapshot(self.tick, self.t, vals)

    # -- RTDE inputs -----------------------------------------------------------------
    def claim_inputs(self, cid: int, names: list[str]) -> set[str]:
        """Reserve input names for an RTDE connection; returns those another connection holds."""
        with self.lock:
            held = {n for n in names if self.claims.get(n, cid) != cid}
            if not held:
                for n in names:
                    self.claims[n] = cid
            return held

    def release_inputs(self, cid: int) -> None:
        with self.lock:
            for n in [n for n, c in self.claims.items() if c == cid]:
                del self.claims[n]

    def write_inputs(self, values: dict) -> None:
        """A client's input package: applied at the start of the next controller cycle, in order,
        as the controller does. The RTDE reader only queues it (a deque append is atomic): taking
        the controller's lock here starved the reader behind a catch-up burst of cycles on a loaded
        host (a lock is not fair), so 100 ms of controller time passed with kicks waiting in the
        queue and the watchdog stopped a program that was kicked every 50 ms."""
        now = time.monotonic()
        self._pending_inputs.append((now + self.link_faults(now).delay, values))

    def _apply_inputs(self, values: dict) -> None:
        inp = self.inputs
        for name, val in values.items():
            if name.startswith("input_int_register_"):
                inp.ints[int(name[19:])] = int(val)
            elif name.startswith("input_double_register_"):
                inp.doubles[int(name[22:])] = float(val)
            else:
                inp.misc[name] = val
        if self.watchdog_register in values:
            self.arm.kick_watchdog()
        if "speed_slider_fraction" in values and int(inp.misc.get("speed_slider_mask", 0)) & 1:
            self.speed_fraction = float(np.clip(values["speed_slider_fraction"], 0.0, 1.0))

    # -- link faults (the servers read them) --------------------------------------------
    def link_faults(self, now: float) -> LinkFaults:
        return LinkFaults(delay=self._delay if now < self._delay_until else 0.0,
                          frozen=now < self._freeze_until)

    def set_delay(self, seconds: float, duration: float) -> None:
        self._delay = float(seconds)
        self._delay_until = time.monotonic() + float(duration)
        self.log_event(f"link delay {seconds * 1e3:.0f} ms for {duration:.2f} s")

    def set_freeze(self, seconds: float) -> None:
        self._freeze_until = time.monotonic() + float(seconds)
        self.log_event(f"state stream frozen for {seconds:.2f} s")

    def set_contact(self, wrench, duration: float) -> None:
        """An external wrench at the TCP for ``duration`` s (a collision the F/T sensor measures); over
        ``force_limit`` the controller protective-stops, as PolyScope's force limit does."""
        w = np.asarray(wrench, dtype=float).reshape(6)
        with self.lock:
            self._contact = w
            self._contact_until = time.monotonic() + float(duration)
            mag = float(np.linalg.norm(w[:3]))
            self.log_event(f"external force {mag:.1f} N at the TCP for {duration:.2f} s")
            if mag > self.cfg.force_limit:
                self.protective_stop(f"TCP force limit: {mag:.0f} N over {self.cfg.force_limit:.0f} N")

    def clear_link_faults(self) -> None:
        self._delay_until = 0.0
        self._freeze_until = 0.0

    # -- programs ----------------------------------------------------------------------
    def submit_program(self, program, source: str = "script port") -> None:
        """A program arrived (30003 upload or dashboard play): it replaces the running one."""
        with self.lock:
            if self.program is not None and self.arm.playing:
                self.arm.end_program("replaced by a new program")
                self.program.kill()
                self.program = None
            self.pending = _Pending(program, time.monotonic() + self.cfg.script_start_delay_s, source)

    def _launch(self, pending: _Pending) -> None:
        prog = pending.program
        if not self.arm.safe_to_run():
            why = (f"safety mode {SAFETY_NAMES.get(self.arm.safety_mode)}"
                   if self.arm.safety_mode not in (SafetyMode.NORMAL, SafetyMode.REDUCED)
                   else f"robot mode {ROBOT_MODE_NAMES.get(self.arm.robot_mode)}")
            self.log_event(f"program {prog.name!r} not started: {why}")
            return
        if not self.arm.start_program():
            self.log_event(f"program {prog.name!r} not started: {self.arm.reason}")
            return
        self.program = prog
        self.program_name = prog.name
        prog.start(self)
        self.log_event(f"program {prog.name!r} started ({pending.source})")

    def stop_program(self, reason: str) -> bool:
        with self.lock:
            self.pending = None
            if self.program is None or not self.arm.playing:
                return False
            self.arm.end_program(reason)
            self.program.kill()
            self.program = None
            self.log_event(f"program stopped: {reason}")
            return True

    def runtime_error(self, message: str) -> None:
        """A URScript runtime error: the controller halts the program."""
        with self.lock:
            self.log_event(f"runtime error: {message}")
            if self.arm.playing:
                self.arm.end_program(message)

    # -- safety --------------------------------------------------------------------------
    def protective_stop(self, reason: str) -> None:
        with self.lock:
            self.arm.protective_stop(reason)
            self.pstop_at = time.monotonic()

    def emergency_stop(self, reason: str) -> None:
        with self.lock:
            self.arm.emergency_stop(reason)

    def safeguard_stop(self, reason: str) -> None:
        with self.lock:
            self.arm.safeguard_stop(reason)

    def release_safeguard_stop(self) -> None:
        with self.lock:
            self.arm.release_safeguard_stop()

    def release_emergency_stop(self) -> None:
        with self.lock:
            self.arm.release_emergency_stop()
            self.log_event("emergency stop released (power on and brake release to continue)")

    def unlock_protective_stop(self) -> tuple[bool, str]:
        with self.lock:
            if self.arm.safety_mode != SafetyMode.PROTECTIVE_STOP:
                return True, "Protective stop releasing"
            if self.pstop_at is not None and time.monotonic() - self.pstop_at < self.cfg.unlock_delay_s:
                return False, ("Cannot unlock protective stop until 5s after occurrence. "
                               "Always inspect cause of protective stop before unlocking")
            self.arm.unlock_protective_stop()
            self.log_event("protective stop unlocked")
            return True, "Protective stop releasing"

    def reset(self, q=None) -> None:
        """A freshly booted controller (tests sharing one simulator): every stop released, arm
        powered with brakes off, no program, no link fault; the arm at rest at ``q`` if given
        (else where it is). Not a UR function: the simulator's own test hook."""
        with self.lock:
            self.clear_link_faults()
            self._contact_until = 0.0
            self._pending_inputs.clear()
            self.pending = None
            if self.program is not None:
                self.program.kill()
                self.program = None
            sim = self.arm.sim
            sim.release_emergency_stop()
            if sim.safety_mode == SafetyMode.PROTECTIVE_STOP:
                sim.unlock_protective_stop()
            sim.safety_mode, sim.bits = SafetyMode.NORMAL, SafetyBit.NORMAL_MODE
            if q is not None:
                q = np.asarray(q, dtype=float)
                if q.shape != (6,) or not np.all(np.isfinite(q)):
                    raise ValueError(f"reset: q must be 6 finite joint angles, got {np.shape(q)}")
                sim.q = q.copy()
            sim.dq = np.zeros(6)
            sim.target, sim.q_filt, sim.dq_filt = sim.q.copy(), sim.q.copy(), np.zeros(6)
            sim.mode = "idle"
            sim.watchdog_period = None
            sim.robot_mode = RobotMode.RUNNING
            sim.runtime_state = RuntimeState.STOPPED
            sim.reason = "no program running"
            self.speed_fraction = 1.0
            self.pstop_at = None
            self.popup = ""
            self._prev_dq = np.zeros(6)
            self.log_event("controller reset (test hook)" + ("" if q is None else " with the arm moved"))

    # -- power ---------------------------------------------------------------------------
    def power_on(self) -> None:
        with self.lock:
            if self.arm.robot_mode == RobotMode.POWER_OFF and self.arm.safety_mode == SafetyMode.NORMAL:
                self.arm.robot_mode = RobotMode.IDLE

    def power_off(self) -> None:
        with self.lock:
            self.stop_program("power off")
            self.arm.stop(25.0)
            self.arm.robot_mode = RobotMode.POWER_OFF

    def brake_release(self) -> None:
        with self.lock:
            if self.arm.robot_mode == RobotMode.POWER_OFF:
                self.power_on()
            if self.arm.robot_mode == RobotMode.IDLE:
                self.arm.robot_mode = RobotMode.RUNNING

    # -- odds the script uses ----------------------------------------------------------
    def zero_ft(self) -> None:
        self.ft_offset = np.asarray(self.arm.sense(noisy=False).tcp_force, dtype=float)

    def within_safety_limits_q(self, q) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(q.shape == (6,) and self.arm.kin.within_limits(q) and self._in_workspace(
            self.arm.kin.fk_pose(q)))

    def within_safety_limits_pose(self, pose) -> bool:
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (6,) or not np.all(np.isfinite(pose)) or not self._in_workspace(pose):
            return False
        return self.arm.kin.ik_pose(pose, self.arm.q) is not None

    def _in_workspace(self, pose) -> bool:
        w = self.cfg.workspace
        if w is None:
            return True
        x, y, z = pose[:3]
        return bool(w[0] <= x <= w[1] and w[2] <= y <= w[3] and w[4] <= z <= w[5])

    # -- status --------------------------------------------------------------------------
    def status(self) -> dict:
        with self.lock:
            arm = self.arm
            return {
                "t": self.t, "tick": self.tick, "q": arm.q.tolist(), "dq": arm.dq.tolist(),
                "tcp_pose": arm.kin.fk_pose(arm.q).tolist(),
                "runtime_state": RUNTIME_NAMES.get(arm.runtime_state, str(arm.runtime_state)),
                "safety_mode": SAFETY_NAMES.get(arm.safety_mode, str(arm.safety_mode)),
                "robot_mode": ROBOT_MODE_NAMES.get(arm.robot_mode, str(arm.robot_mode)),
                "program": self.program_name if self.program is not None else None,
                "reason": arm.reason, "arm_mode": arm.sim.mode,
                "out_int": self.out_int[:3], "in_int": self.inputs.ints[:3],
                "events": [f"{e.t:.3f} {e.text}" for e in list(self.events)[-30:]],
            }
