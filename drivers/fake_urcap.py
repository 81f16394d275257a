"""A fake Robotiq URCap text server on loopback, over the same ``GripperModel`` as the mock gripper.

Used by the tests of the real client (drivers/robotiq.py) and by the wire
simulator. The model is stepped lazily to the server's clock before each request.
Test hooks: ``silent`` (read requests, never answer), ``drop_all()`` (close every
client connection), ``model.estopped`` (values read '?').
"""
from __future__ import annotations

import socket
import threading
from typing import Self

from drivers.clock import Clock, WallClock
from drivers.mock_gripper import GripperModel


class FakeURCap:
    def __init__(self, model: GripperModel | None = None, host: str = "127.0.0.1", port: int = 0,
                 clock: Clock | None = None):
        self.clock = clock or WallClock()
        self.model = model or GripperModel(t0=self.clock.now())
        self.model.t = self.clock.now()
        self.host, self.port = host, port
        self.silent = False
        self.requests: list[str] = []
        self._srv: socket.socket | None = None
        self._conns: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()      # one request at a time touches the model

    @property
    def address(self) -> tuple[str, int]:
        return self.host, self.port

    def start(self) -> FakeURCap:
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((self.host, self.port))
        self.port = self._srv.getsockname()[1]
        self._srv.listen(4)
        self._srv.settimeout(0.1)
        th = threading.Thread(target=self._accept, name="fake-urcap", daemon=True)
        th.start()
        self._threads.append(th)
        return self

    def stop(self) -> None:
        self._stop.set()
        self.drop_all()
        if self._srv is not None:
            self._srv.close()
        for th in self._threads:
            th.join(timeout=2.0)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def drop_all(self) -> None:
        for c in list(self._conns):
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()
        self._conns.clear()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(0.2)
            self._conns.append(conn)
            th = threading.Thread(target=self._serve, args=(conn,), name="fake-urcap-conn", daemon=True)
            th.start()
            self._threads.append(th)

    def _serve(self, conn: socket.socket) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = conn.recv(1024)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, _, buf = buf.partition(b"\n")
                text = line.decode("ascii", "replace").strip()
                if not text:
                    continue
                self.requests.append(text)
                if self.silent:
                    continue
                reply = self.handle(text)
                try:
                    conn.sendall(reply.encode("ascii") + b"\n")
                except OSError:
                    return

    def handle(self, line: str) -> str:
        """One request -> one reply line, as the URCap answers it."""
        parts = line.split()
        with self._lock:
            m = self.model
            now = self.clock.now()
            if now > m.t:
                m.step(now - m.t)
            if len(parts) == 2 and parts[0] == "GET":
                try:
                    return f"{parts[1]} {m.get(parts[1])}"
                except KeyError:
                    return "?"
            if len(parts) >= 3 and parts[0] == "SET" and len(parts) % 2 == 1:
                if m.estopped:
                    return "?"
                try:
                    values = {parts[i]: int(parts[i + 1]) for i in range(1, len(parts), 2)}
                    m.set(values)
                except (KeyError, ValueError):
                    return "?"
                return "ack"
            return "?"
