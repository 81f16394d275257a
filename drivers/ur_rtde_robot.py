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
  driver raises ConnectionError then, and ``reconnect()`` re-establishes both interfaces;
- ``triggerProtectiveStop()`` returns False even when it worked (the control script halts
  before it can signal "done"), so the receive side decides whether the stop happened;
- after a state stall longer than its 2.5 s receive timeout the control interface
  reconnects from its own receive thread; ``disconnect()`` joins that thread, so this
  driver waits until the link has settled first. (Against the loopback simulator, ur_rtde
  1.6.5 segfaults in that reconnect path even when nobody calls anything: on the cell the
  driver runs in its own process, drivers/control_process.py, so a crash there stays there.)

``RobotState.t`` is the controller timestamp mapped onto the host clock at connect, so
a frozen stream shows as a timestamp that stops advancing.
"""
from __future__ import annotations

import ipaddress
import logging
import math
import re
import threading
import time

import numpy as np

from drivers.clock import Clock, WallClock
from drivers.robot import (
    RobotError,
    RobotState,
    SafetyBit,
    SafetyMode,
    as_joint_vector,
    check_servo_args,
    describe_stop,
)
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


def _disconnect_quietly(iface) -> None:
    if iface is not None:
        try:
            iface.disconnect()
        except RuntimeError:
            pass


class URRTDERobot:
    # servoStop waits for the controller's answer (seconds over a delayed link): the control
    # process sends it from a helper thread so that its loop keeps publishing the state
    blocking_stop = True

    def __init__(self, host: str, frequency: float = 500.0, flags: int = FLAGS["upload_script"],
                 ur_cap_port: int = 50002, rt_priority: int = 0, clock: Clock | None = None,
                 servo_speed: float = 0.5, servo_acc: float = 0.5, reconnect_attempts: int = 3,
                 reconnect_backoff: float = 0.5, control_module=None, receive_module=None,
                 pstop_confirm_s: float = 0.25, settle_s: float = 0.3, settle_timeout_s: float = 4.0,
                 fresh_age_s: float = 0.25, connect_tries: int = 2, connect_retry_s: float = 1.0):
        self.host = validate_host(host)
        self.connect_tries, self.connect_retry_s = max(1, int(connect_tries)), float(connect_retry_s)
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
        # How long the receive side may take to show a stop the control side asked for.
        self.pstop_confirm_s = float(pstop_confirm_s)
        # disconnect(): the link must look the same for settle_s (at most settle_timeout_s).
        self.settle_s, self.settle_timeout_s = float(settle_s), float(settle_timeout_s)
        self.fresh_age_s = float(fresh_age_s)   # a state older than this (host clock) is not fresh
        self.observe_retry_s = 0.5              # observed_state(): receive reconnect attempts at most this often
        self._next_observe_retry = 0.0
        self._conn_lock = threading.Lock()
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

    def connect(self, warn_threads: bool = True) -> None:
        others = [t.name for t in threading.enumerate() if t is not threading.current_thread() and t.is_alive()]
        if others and warn_threads:
            # The constructors hold the GIL while they wait on the socket.
            log.warning("URRTDERobot.connect with other threads running (%s): a silent controller "
                        "would freeze them; connect before starting threads", ", ".join(others[:5]))
        c_mod, r_mod = self._modules()
        for attempt in range(self.connect_tries):
            try:
                self._r = r_mod.RTDEReceiveInterface(self.host, self.frequency)
                self._c = c_mod.RTDEControlInterface(self.host, self.frequency, self.flags, self.ur_cap_port,
                                                     self.rt_priority)
                break
            except (RuntimeError, OSError) as e:
                # ur_rtde's connect times out when the controller answers late (seen against the
                # loopback controller on a starved host): try again before giving up
                for part in (self._c, self._r):
                    _disconnect_quietly(part)
                self._c = self._r = None
                if attempt + 1 == self.connect_tries:
                    raise ConnectionError(f"ur_rtde: cannot connect to {self.host} ({e}) (fix: check the network, "
                                          f"that the robot is on and in remote control)") from None
                time.sleep(self.connect_retry_s)
        self._sync_time()

    def _sync_time(self) -> None:
        self._t_offset = self.clock.now() - float(self._r.getTimestamp())

    def _link_sample(self) -> tuple[bool, bool, float]:
        """(control connected, receive connected, controller timestamp; NaN if unreadable)."""
        flags = []
        for iface in (self._c, self._r):
            try:
                flags.append(bool(iface.isConnected()))
            except RuntimeError:
                flags.append(False)
        try:
            ts = float(self._r.getTimestamp())
        except RuntimeError:
            ts = float("nan")
        return flags[0], flags[1], ts

    def wait_link_settled(self, timeout: float | None = None, poll: float = 0.01) -> bool:
        """Wait until the link is steady: both interfaces connected with the state timestamp
        advancing, or both connection flags unchanged and not both up for ``settle_s``.
        False on timeout.

        Needed before ``disconnect()`` after a frozen stream: ``disconnect`` joins the control
        interface's receive thread, which is blocked in a read until the stream resumes or its
        2.5 s timeout fires, and then reconnects on its own (its connection flag flaps). On a
        simulated clock (fakes in tests) a stream cannot freeze in wall time: fresh by age."""
        if self._c is None or self._r is None:
            return True
        timeout = self.settle_timeout_s if timeout is None else float(timeout)
        simulated = getattr(self.clock, "is_simulated", False)
        t0 = time.monotonic()
        flags, since, ts_prev = None, t0, float("nan")
        while True:
            c, r, ts = self._link_sample()
            if c and r and (ts > ts_prev or (simulated and self.clock.now() - (ts + self._t_offset)
                                             < self.fresh_age_s)):
                return True
            now = time.monotonic()
            if (c, r) != flags:
                flags, since = (c, r), now
            elif not (c and r) and now - since >= self.settle_s:
                return True
            if now - t0 >= timeout:
                return False
            if not math.isnan(ts):
                ts_prev = ts
            time.sleep(poll)

    def disconnect(self) -> None:
        """Stop the control script and close both interfaces; safe to call twice or concurrently."""
        with self._conn_lock:
            c, r = self._c, self._r
            if c is None and r is None:
                return
            if c is not None and r is not None and not self.wait_link_settled():
                log.warning("ur_rtde %s: link still flapping after %.1f s; disconnecting anyway",
                            self.host, self.settle_timeout_s)
            self._c = self._r = None            # no other call reaches the interfaces from now on
            if c is not None:
                try:
                    if c.isConnected():
                        c.stopScript()
                except RuntimeError:
                    pass
            # each interface's disconnect joins its receive thread (about 0.5 s in ur_rtde 1.6.5, with the
            # GIL released): close both at once
            helper = threading.Thread(target=_disconnect_quietly, args=(r,), name="rtde-receive-disconnect")
            helper.start()
            _disconnect_quietly(c)
            helper.join()

    @property
    def connected(self) -> bool:
        try:
            return bool(self._r is not None and self._c is not None and self._r.isConnected()
                        and self._c.isConnected())
        except RuntimeError:
            return False

    def reconnect(self) -> bool:
        """Re-establish both interfaces after a link loss (blocking; never from the 500 Hz loop).

        The dead interfaces are closed and new ones constructed, as ``connect`` does. Not
        ur_rtde's own ``reconnect()``: RTDEControlInterface.reconnect() (1.6.5) aborted the whole
        process now and then after a dropped connection (SIGABRT inside the call, seen in
        tests/test_ursim_driver.py's link-loss test); no test has seen the constructors crash."""
        for attempt in range(max(1, self.reconnect_attempts)):
            if self._r is not None or self._c is not None:
                try:
                    if self._r is not None and self._c is not None and self.connected:
                        self._sync_time()
                        return True
                except RuntimeError:
                    pass
                self.disconnect()               # close the dead interfaces (joins their threads)
            try:
                self.connect(warn_threads=False)     # the cell's threads run by now, by design
                return True
            except ConnectionError as e:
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
        return self._read_state(self._r, connected=True)

    def observed_state(self) -> RobotState:
        """The state through the receive interface alone, after the control link was lost: to
        watch the arm come to rest (the controller stops it) while nothing can be commanded.
        A receive interface that is down is reconnected, at most every ``observe_retry_s``
        (read-only: no script is uploaded). ``connected`` says whether both links are up.
        ConnectionError while nothing can be read."""
        r = self._r
        if r is None:
            raise ConnectionError("observed_state: robot not connected")
        try:
            up = bool(r.isConnected())
        except RuntimeError:
            up = False
        if not up:
            now = time.monotonic()
            if now < self._next_observe_retry:
                raise ConnectionError(f"observed_state: RTDE receive link to {self.host} down")
            self._next_observe_retry = now + self.observe_retry_s
            try:
                up = bool(r.reconnect())
            except RuntimeError:
                up = False
            if not up:
                raise ConnectionError(f"observed_state: RTDE receive link to {self.host} down")
        return self._read_state(r, connected=self.connected)

    def _read_state(self, r, connected: bool) -> RobotState:
        try:
            # Each getter reads the newest package on its own, so a package may land between two
            # of them. The runtime state goes first and the safety codes after: safety codes at
            # least as new as the runtime state, so an e-stop that stops the program in the
            # package just read is never taken for a plain program stop.
            ts = float(r.getTimestamp())
            runtime = int(r.getRuntimeState())
            q = np.asarray(r.getActualQ(), dtype=float)
            dq = np.asarray(r.getActualQd(), dtype=float)
            pose = np.asarray(r.getActualTCPPose(), dtype=float)
            speed = np.asarray(r.getActualTCPSpeed(), dtype=float)
            force = np.asarray(r.getActualTCPForce(), dtype=float)
            safety = int(r.getSafetyMode())
            bits = int(r.getSafetyStatusBits())
            mode = int(r.getRobotMode())
        except RuntimeError as e:
            raise ConnectionError(f"state: RTDE receive from {self.host} failed ({e})") from None
        reason = describe_stop(safety, bits, runtime)
        if reason.startswith("control script not running"):
            # normal safety, no program: the operator pressed stop (or a runtime error ended it)
            reason = f"program stopped on the controller: {reason}"
        return RobotState(t=ts + self._t_offset, q=q, dq=dq, tcp_pose=pose, tcp_speed=speed, tcp_force=force,
                          robot_mode=mode,
                          safety_mode=safety, safety_status_bits=bits, runtime_state=runtime,
                          connected=connected, reason=reason, extra={"controller_time": ts})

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
        """Ask the controller for a protective stop; succeed once the receive side shows it.

        ur_rtde reports False (the script halts before it signals "done"), so False or an
        error is success when, within ``pstop_confirm_s``, the state shows the stop."""
        what = "trigger_protective_stop"
        self._require(what)
        try:
            ok, err = self._c.triggerProtectiveStop(), None
        except RuntimeError as e:
            ok, err = False, e
        if ok is not False and err is None:
            return
        t_end = time.monotonic() + self.pstop_confirm_s
        while True:
            if self._shows_protective_stop():
                return
            if time.monotonic() >= t_end:
                break
            time.sleep(0.002)
        if not self.connected:
            raise ConnectionError(f"{what}: RTDE link to {self.host} lost")
        raise RobotError(f"{what}: refused by the controller and no protective stop seen within "
                         f"{self.pstop_confirm_s:.2f} s" + (f" ({err})" if err else ""))

    def _shows_protective_stop(self) -> bool:
        r = self._r
        checks = (lambda: r.isProtectiveStopped(),
                  lambda: int(r.getSafetyMode()) == SafetyMode.PROTECTIVE_STOP,
                  lambda: int(r.getSafetyStatusBits()) & SafetyBit.PROTECTIVE_STOPPED)
        for check in checks:
            try:
                if check():
                    return True
            except (RuntimeError, AttributeError):
                pass
        return False

    def set_watchdog(self, min_frequency: float) -> None:
        if not min_frequency > 0:
            raise ValueError(f"set_watchdog: min_frequency must be > 0, got {min_frequency}")
        self._call("set_watchdog", self._c.setWatchdog, float(min_frequency))

    def kick_watchdog(self) -> None:
        self._call("kick_watchdog", self._c.kickWatchdog)

    def reupload_script(self) -> None:
        """After an operator cleared a protective stop on the pendant: restart the control script."""
        self._call("reupload_script", self._c.reuploadScript)
