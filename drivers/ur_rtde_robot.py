"""The real UR5e through ur_rtde 1.6.5 (``rtde_control`` + ``rtde_receive``).

Facts this follows (../shared/notes/ur-rtde.md, DESIGN §7):
- the interface constructors hold the GIL while they connect: build them (``connect()``)
  before any other thread starts, or a silent socket freezes every Python thread;
- ``servoJ``/``servoL`` take positional arguments only; the client rejects lookahead
  outside 0.03-0.2 s and gain outside 100-2000, so they are checked here first;
- ``waitPeriod`` drifts (it is relative to ``initPeriod``): the control loop keeps its
  own deadline clock and this driver never calls it;
- ur_rtde skips its remote-control check only for localhost/127.0.0.1/192.168.56.101:
  any other host must be in remote control on the pendant;
- a lost link shows as ``isConnected() == False`` (and RuntimeErrors from calls): this
  driver raises ConnectionError then, and ``reconnect()`` re-establishes both interfaces.

``RobotState.t`` is the controller timestamp mapped onto the host clock at connect, so
a frozen stream shows as a timestamp that stops advancing.
"""
from __future__ import annotations

import ipaddress
import logging
import re
import threading
import time

import numpy as np

from drivers.clock import Clock, WallClock
from drivers.robot import RobotError, RobotState, as_joint_vector, check_servo_args, describe_stop
from planning.validate import ConfigError

log = logging.getLogger(__name__)

# RTDEControlInterface flags (ur_rtde 1.6.5).
FLAGS = {
    "upload_script": 1,
    "use_ext_ur_cap": 2,
    "verbose": 4,
    "upper_range_registers": 8,
    "no_wait": 16,
    "custom_script": 32,
    "no_ext_ft": 64,
    "disable_remote_control_check": 128,
}
LOCAL_HOSTS = ("localhost", "127.0.0.1", "192.168.56.101")   # no remote-control check for these
_HOSTNAME = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}"
                       r"[A-Za-z0-9])?)*$")


def validate_host(host, field: str = "robot.host") -> str:
    """An IPv4/IPv6 address or a hostname; anything else is a ConfigError naming the field."""
    if not isinstance(host, str) or not host.strip():
        raise ConfigError(f"{field}: must be the robot's IP address or hostname, got {host!r}")
    h = host.strip()
    try:
        ipaddress.ip_address(h)
        return h
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", h) or not _HOSTNAME.match(h):
        raise ConfigError(f"{field}: {host!r} is not an IP address or hostname "
                          f"(fix: e.g. 192.168.1.10, without a port or scheme)")
    return h


def flags_from_names(names, field: str = "robot.flags") -> int:
    if names is None:
        return FLAGS["upload_script"]
    if not isinstance(names, (list, tuple)):
        raise ConfigError(f"{field}: must be a list of flag names, got {names!r}")
    value = 0
    for i, n in enumerate(names):
        if n not in FLAGS:
            raise ConfigError(f"{field}[{i}]: unknown flag {n!r} (fix: one of {', '.join(FLAGS)})")
        value |= FLAGS[n]
    return value


class URRTDERobot:
    def __init__(self, host: str, frequency: float = 500.0, flags: int = FLAGS["upload_script"],
                 ur_cap_port: int = 50002, rt_priority: int = 0, clock: Clock | None = None,
                 servo_speed: float = 0.5, servo_acc: float = 0.5, reconnect_attempts: int = 3,
                 reconnect_backoff: float = 0.5, control_module=None, receive_module=None):
        self.host = validate_host(host)
        self.frequency = float(frequency)
        self.flags = int(flags)
        self.ur_cap_port = int(ur_cap_port)
        self.rt_priority = int(rt_priority)
        self.clock = clock or WallClock()
        # servoJ's speed and acceleration arguments are unused by the controller in servo mode.
        self.servo_speed, self.servo_acc = float(servo_speed), float(servo_acc)
        self.reconnect_attempts = int(reconnect_attempts)
        self.reconnect_backoff = float(reconnect_backoff)
        self._mods = (control_module, receive_module)
        self._c = None
        self._r = None
        self._t_offset = 0.0
        if self.host not in LOCAL_HOSTS and not self.flags & FLAGS["disable_remote_control_check"]:
            log.info("ur_rtde will ask the dashboard 'is in remote control' for %s: put the pendant "
                     "in remote control", self.host)

    # -- connection ------------------------------------------------------------------
    def _modules(self):
        c, r = self._mods
        if c is None:
            import rtde_control as c
        if r is None:
            import rtde_receive as r
        return c, r

    def connect(self) -> None:
        others = [t.name for t in threading.enumerate() if t is not threading.current_thread() and t.is_alive()]
        if others:
            # The constructors hold the GIL while they wait on the socket.
            log.warning("URRTDERobot.connect with other threads running (%s): a silent controller "
                        "would freeze them; connect before starting threads", ", ".join(others[:5]))
        c_mod, r_mod = self._modules()
        try:
            self._r = r_mod.RTDEReceiveInterface(self.host, self.frequency)
            self._c = c_mod.RTDEControlInterface(self.host, self.frequency, self.flags, self.ur_cap_port,
                                                 self.rt_priority)
        except (RuntimeError, OSError) as e:
            self._c = self._r = None
            raise ConnectionError(f"ur_rtde: cannot connect to {self.host} ({e}) (fix: check the network, "
                                  f"that the robot is on and in remote control)") from None
        self._sync_time()

    def _sync_time(self) -> None:
        self._t_offset = self.clock.now() - float(self._r.getTimestamp())

    def disconnect(self) -> None:
        for iface in (self._c, self._r):
            if iface is not None:
                try:
                    if iface is self._c:
                        iface.stopScript()
                    iface.disconnect()
                except RuntimeError:
                    pass
        self._c = self._r = None

    @property
    def connected(self) -> bool:
        try:
            return bool(self._r is not None and self._c is not None and self._r.isConnected()
                        and self._c.isConnected())
        except RuntimeError:
            return False

    def reconnect(self) -> bool:
        """Re-establish both interfaces after a link loss (blocking; never from the 500 Hz loop)."""
        if self._r is None or self._c is None:
            try:
                self.connect()
                return True
            except ConnectionError:
                return False
        for attempt in range(self.reconnect_attempts):
            try:
                ok_r = self._r.isConnected() or self._r.reconnect()
                ok_c = self._c.isConnected() or self._c.reconnect()
                if ok_r and ok_c:
                    self._sync_time()
                    return True
            except RuntimeError as e:
                log.warning("ur_rtde reconnect attempt %d failed: %s", attempt + 1, e)
            time.sleep(self.reconnect_backoff * (attempt + 1))
        return False

    def _require(self, what: str):
        if self._c is None or self._r is None:
            raise ConnectionError(f"{what}: robot not connected (fix: connect() first)")
        if not self.connected:
            raise ConnectionError(f"{what}: RTDE link to {self.host} lost")

    def _call(self, what: str, fn, *args):
        """Run a control-interface call; a RuntimeError is a lost link or a refused command."""
        self._require(what)
        try:
            ok = fn(*args)
        except RuntimeError as e:
            if not self.connected:
                raise ConnectionError(f"{what}: RTDE link to {self.host} lost ({e})") from None
            raise RobotError(f"{what}: {e}") from None
        if ok is False:
            if not self.connected:
                raise ConnectionError(f"{what}: RTDE link to {self.host} lost")
            raise RobotError(f"{what}: refused by the controller (is the control script running?)")
        return ok

    # -- state -----------------------------------------------------------------------------
    def state(self) -> RobotState:
        self._require("state")
        r = self._r
        try:
            ts = float(r.getTimestamp())
            q = np.asarray(r.getActualQ(), dtype=float)
            dq = np.asarray(r.getActualQd(), dtype=float)
            pose = np.asarray(r.getActualTCPPose(), dtype=float)
            speed = np.asarray(r.getActualTCPSpeed(), dtype=float)
            force = np.asarray(r.getActualTCPForce(), dtype=float)
            safety = int(r.getSafetyMode())
            bits = int(r.getSafetyStatusBits())
            runtime = int(r.getRuntimeState())
            mode = int(r.getRobotMode())
        except RuntimeError as e:
            raise ConnectionError(f"state: RTDE receive from {self.host} failed ({e})") from None
        reason = describe_stop(safety, bits, runtime)
        return RobotState(t=ts + self._t_offset, q=q, dq=dq, tcp_pose=pose, tcp_speed=speed, tcp_force=force,
                          robot_mode=mode,
                          safety_mode=safety, safety_status_bits=bits, runtime_state=runtime,
                          connected=True, reason=reason, extra={"controller_time": ts})

    # -- motion ----------------------------------------------------------------------------
    def servo_j(self, q, dt: float = 0.002, lookahead: float = 0.1, gain: float = 300.0) -> None:
        check_servo_args(dt, lookahead, gain)
        q = as_joint_vector(q)
        # Positional arguments only: servoJ(q, speed, acceleration, time, lookahead_time, gain).
        self._call("servo_j", self._c.servoJ, q.tolist(), self.servo_speed, self.servo_acc, float(dt),
                   float(lookahead), float(gain))

    def servo_l(self, pose, dt: float = 0.002, lookahead: float = 0.1, gain: float = 300.0) -> None:
        check_servo_args(dt, lookahead, gain)
        p = as_joint_vector(pose, "pose")
        self._call("servo_l", self._c.servoL, p.tolist(), self.servo_speed, self.servo_acc, float(dt),
                   float(lookahead), float(gain))

    def servo_stop(self, a: float = 10.0) -> None:
        self._call("servo_stop", self._c.servoStop, float(a))

    def stop_l(self, a: float = 10.0) -> None:
        self._call("stop_l", self._c.stopL, float(a), False)

    def move_j(self, q, v: float = 1.05, a: float = 1.4) -> None:
        q = as_joint_vector(q)
        self._call("move_j", self._c.moveJ, q.tolist(), float(v), float(a), False)

    def trigger_protective_stop(self) -> None:
        self._call("trigger_protective_stop", self._c.triggerProtectiveStop)

    def set_watchdog(self, min_frequency: float) -> None:
        if not min_frequency > 0:
            raise ValueError(f"set_watchdog: min_frequency must be > 0, got {min_frequency}")
        self._call("set_watchdog", self._c.setWatchdog, float(min_frequency))

    def kick_watchdog(self) -> None:
        self._call("kick_watchdog", self._c.kickWatchdog)

    def reupload_script(self) -> None:
        """After an operator cleared a protective stop on the pendant: restart the control script."""
        self._call("reupload_script", self._c.reuploadScript)
