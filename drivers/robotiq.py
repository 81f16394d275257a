"""Robotiq 2F-85 through its URCap's text server on the robot (TCP 63352).

One request per line, one reply per line: ``SET POS 200 SPE 255 FOR 100 GTO 1``
-> ``ack``; ``GET STA`` -> ``STA 3``. A value of ``?`` means the gripper is
e-stopped (the robot's e-stop cuts it). ur_rtde has no Python class for this.
Every call has a socket timeout, so a silent gripper fails with a GripperError
naming the request instead of hanging the cell.
"""
from __future__ import annotations

import socket
import threading
import time

from drivers.gripper import GripperError, GripperState, check_byte

PORT = 63352


class RobotiqURCap:
    def __init__(self, host: str, port: int = PORT, timeout: float = 2.0, poll: float = 0.02):
        self.host, self.port = host, int(port)
        self.timeout = float(timeout)
        self.poll = float(poll)
        self._sock: socket.socket | None = None
        self._buf = b""
        self._lock = threading.Lock()

    # -- transport ---------------------------------------------------------------------
    def connect(self) -> None:
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        except OSError as e:
            raise GripperError(f"gripper: cannot connect to {self.host}:{self.port} ({e}) "
                               f"(fix: is the Robotiq URCap installed and the robot on?)") from None
        self._sock.settimeout(self.timeout)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._buf = b""

    def disconnect(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def _request(self, line: str) -> str:
        with self._lock:
            if self._sock is None:
                raise GripperError(f"gripper {line!r}: not connected (fix: connect() first)")
            try:
                self._sock.sendall(line.encode("ascii") + b"\n")
                while b"\n" not in self._buf:
                    chunk = self._sock.recv(1024)
                    if not chunk:
                        self.disconnect()
                        raise GripperError(f"gripper {line!r}: the URCap closed the connection")
                    self._buf += chunk
            except TimeoutError:
                self.disconnect()
                raise GripperError(f"gripper {line!r}: no reply within {self.timeout} s") from None
            except OSError as e:
                self.disconnect()
                raise GripperError(f"gripper {line!r}: socket error ({e})") from None
            reply, _, self._buf = self._buf.partition(b"\n")
            return reply.decode("ascii", "replace").strip()

    def set(self, **values: int) -> None:
        """``SET K V K V ...`` in the given order; the URCap answers ``ack``."""
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in values.items())
        reply = self._request(line)
        if reply != "ack":
            raise GripperError(f"gripper {line!r}: refused ({reply!r})")

    def get(self, var: str) -> int | None:
        """One variable; None when the gripper answers '?' (e-stopped)."""
        line = f"GET {var}"
        reply = self._request(line)
        parts = reply.split()
        if len(parts) != 2 or parts[0] != var:
            raise GripperError(f"gripper {line!r}: unexpected reply {reply!r}")
        if parts[1] == "?":
            return None
        try:
            return int(parts[1])
        except ValueError:
            raise GripperError(f"gripper {line!r}: not a number in {reply!r}") from None

    # -- protocol ----------------------------------------------------------------------
    def activate(self, timeout: float = 5.0) -> None:
        if self.get("STA") == 3:
            return
        self.set(ACT=0)
        self.set(ATR=0)
        self.set(ACT=1)
        t_end = time.monotonic() + timeout
        while True:
            sta = self.get("STA")
            if sta is None:
                raise GripperError("gripper activate: the gripper is e-stopped ('?')")
            if sta == 3:
                return
            if time.monotonic() > t_end:
                raise GripperError(f"gripper activate: not active after {timeout} s (STA {sta})")
            time.sleep(self.poll)

    def move(self, pos: int, speed: int = 255, force: int = 100) -> None:
        self.set(POS=check_byte("pos", pos), SPE=check_byte("speed", speed), FOR=check_byte("force", force),
                 GTO=1)
        flt = self.get("FLT")
        if flt is None:
            raise GripperError("gripper move: the gripper is e-stopped ('?')")
        if flt:
            raise GripperError(f"gripper move: refused, {GripperState(0, 0, 0, False, 0, flt).fault_text}")

    def open(self, speed: int = 255, force: int = 100) -> None:
        self.move(0, speed, force)

    def close(self, force: int = 100, speed: int = 255) -> None:
        self.move(255, speed, force)

    def state(self) -> GripperState:
        vals = {v: self.get(v) for v in ("STA", "POS", "PRE", "OBJ", "FLT")}
        t = time.monotonic()
        if any(v is None for v in vals.values()):
            return GripperState(t=t, pos=0, requested=0, activated=False, object_status=0, fault=0,
                                estopped=True)
        return GripperState(t=t, pos=vals["POS"], requested=vals["PRE"], activated=vals["STA"] == 3,
                            object_status=vals["OBJ"], fault=vals["FLT"])

    def wait(self, timeout: float = 3.0) -> GripperState:
        t_end = time.monotonic() + timeout
        st = self.state()
        while st.moving and not st.estopped:
            if time.monotonic() > t_end:
                raise GripperError(f"gripper wait: still moving after {timeout} s (pos {st.pos})")
            time.sleep(self.poll)
            st = self.state()
        if st.fault:
            raise GripperError(f"gripper: {st.fault_text}")
        return st
