"""A TCP listener whose accept loop runs in a thread and that can refuse connections for a while
(a pulled cable: connects fail until it is plugged back in)."""
from __future__ import annotations

import logging
import socket
import threading
import time

log = logging.getLogger("ursim.net")


class Listener:
    def __init__(self, host: str, port: int, name: str, backlog: int = 8):
        self.host, self.port, self.name = host, int(port), name
        self.backlog = backlog
        self.on_accept = None                # callable(socket) set by the server using it
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._refuse_until = 0.0
        self._thread = threading.Thread(target=self._loop, name=f"accept-{name}", daemon=True)

    def bind(self) -> None:
        """Bind now (raises OSError when the address is taken) so a caller knows the port is ours."""
        self._sock = self._open()

    def _open(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, self.port))
            s.listen(self.backlog)
        except OSError:
            s.close()
            raise
        s.settimeout(0.1)
        return s

    def start(self) -> None:
        self._thread.start()

    def refuse(self, seconds: float) -> None:
        """Close the listening socket for ``seconds``: new connects are refused meanwhile."""
        with self._lock:
            self._refuse_until = time.monotonic() + float(seconds)
            self._drop_socket()

    def accept_again(self) -> None:
        """End a refusal early (the listening socket reopens within one loop pass)."""
        with self._lock:
            self._refuse_until = 0.0

    def _drop_socket(self) -> None:
        # shutdown first: it wakes an accept() blocked in the loop thread and stops listening at once
        # (a bare close() would leave the blocked call accepting on the old socket).
        if self._sock is not None:
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._sock.close()
            self._sock = None

    def _loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                sock = self._sock
                if sock is None and time.monotonic() >= self._refuse_until:
                    try:
                        self._sock = sock = self._open()
                    except OSError as e:        # port briefly unavailable: try again shortly
                        log.debug("%s: rebind failed: %s", self.name, e)
            if sock is None:
                time.sleep(0.02)
                continue
            try:
                conn, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:
                continue                         # closed under us by refuse() or close()
            conn.settimeout(None)
            if self.on_accept is not None:
                try:
                    self.on_accept(conn)
                except Exception:                # a broken handler must not stop the listener
                    log.exception("%s: accept handler failed", self.name)
                    conn.close()

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._drop_socket()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=1.0)


class ConnectionServer:
    """Per-connection threads over a Listener, tracked so a fault can drop them all at once.

    Subclasses implement ``handle(sock)``; a socket error ends the connection quietly, the
    way a controller port does when its client goes away.
    """

    thread_name = "conn"
    nodelay = False

    def __init__(self, ctl, listener):
        self.ctl = ctl
        self.listener = listener
        self.conns: set[socket.socket] = set()
        self.lock = threading.Lock()
        listener.on_accept = self._accept

    def _accept(self, sock: socket.socket) -> None:
        if self.nodelay:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self.lock:
            self.conns.add(sock)
        threading.Thread(target=self._serve, args=(sock,), name=self.thread_name, daemon=True).start()

    def _serve(self, sock: socket.socket) -> None:
        try:
            self.handle(sock)
        except OSError:
            pass
        finally:
            with self.lock:
                self.conns.discard(sock)
            sock.close()

    def handle(self, sock: socket.socket) -> None:
        raise NotImplementedError

    def drop_all(self) -> int:
        with self.lock:
            conns = list(self.conns)
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        return len(conns)
