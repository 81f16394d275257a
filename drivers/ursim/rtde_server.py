"""RTDE protocol v2 server (TCP 30004) in front of the simulated controller.

Messages (header: uint16 size incl. header, uint8 type, big-endian):
``V`` protocol version (reply uint8 accepted), ``v`` controller version (4 x uint32),
``O`` output setup (double frequency + names; reply uint8 recipe id + types),
``I`` input setup (names; reply recipe id + types, ``IN_USE`` for a register another
connection holds), ``S``/``P`` start/pause (reply uint8 1), ``U`` data packages both
ways, ``M`` text messages. Outputs go out at the frequency each recipe asked for
(500 Hz controller cycle divided down); inputs are written into the controller's
registers the moment they arrive, as the real controller does.

Never send anything unsolicited before ``S``: ur_rtde reads exactly one reply per
setup request, so an early text message would shift every reply after it.
"""
from __future__ import annotations

import collections
import itertools
import logging
import socket
import struct
import threading
import time
from dataclasses import dataclass

log = logging.getLogger("ursim.rtde")

PORT = 30004
HEADER = struct.Struct(">HB")

V, v_, M, U, O, I, S, P = (ord(c) for c in "VvMUOISP")

# RTDE type name -> (struct format, element count)
TYPES = {
    "DOUBLE": ("d", 1), "INT32": ("i", 1), "UINT32": ("I", 1), "UINT64": ("Q", 1),
    "UINT8": ("B", 1), "BOOL": ("?", 1), "VECTOR3D": ("3d", 3), "VECTOR6D": ("6d", 6),
    "VECTOR6INT32": ("6i", 6), "VECTOR6UINT32": ("6I", 6),
}

_V6 = "VECTOR6D"
# Controller outputs (UR RTDE guide, e-Series 5.x) the simulator publishes.
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE", "target_q": _V6, "target_qd": _V6, "target_qdd": _V6, "target_current": _V6,
    "target_moment": _V6, "actual_q": _V6, "actual_qd": _V6, "actual_qdd": _V6, "actual_current": _V6,
    "actual_current_as_torque": _V6, "actual_moment": _V6, "joint_control_output": _V6,
    "actual_TCP_pose": _V6, "actual_TCP_speed": _V6, "actual_TCP_force": _V6, "target_TCP_pose": _V6,
    "target_TCP_speed": _V6, "actual_digital_input_bits": "UINT64", "joint_temperatures": _V6,
    "actual_execution_time": "DOUBLE", "robot_mode": "INT32", "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32", "safety_status": "INT32", "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": _V6, "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D", "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32", "analog_io_types": "UINT32", "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE", "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32", "euromap67_24V_voltage": "DOUBLE", "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32", "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE", "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32", "ft_raw_wrench": _V6, "payload": "DOUBLE",
    "payload_cog": "VECTOR3D", "payload_inertia": _V6, "script_control_line": "UINT32",
}
for _i in range(48):
    OUTPUT_TYPES[f"output_int_register_{_i}"] = "INT32"
    OUTPUT_TYPES[f"output_double_register_{_i}"] = "DOUBLE"
    OUTPUT_TYPES[f"input_int_register_{_i}"] = "INT32"          # inputs can be read back
    OUTPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"

INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": _V6,
}
for _i in range(48):
    INPUT_TYPES[f"input_int_register_{_i}"] = "INT32"
    INPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    INPUT_TYPES[f"input_bit_register_{_i}"] = "BOOL"


def pack(msg_type: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), msg_type) + payload


def text_message(text: str, source: str = "ursim", level: int = 0) -> bytes:
    """An ``M`` package (v2: length-prefixed message and source, warning level)."""
    m, s = text.encode()[:255], source.encode()[:255]
    return pack(M, bytes([len(m)]) + m + bytes([len(s)]) + s + bytes([level]))


@dataclass
class Recipe:
    """A negotiated output or input recipe: names, their RTDE types, the packed layout."""

    rid: int
    names: list[str]
    types: list[str]
    divisor: int = 1            # outputs: send every ``divisor``-th controller cycle

    def __post_init__(self):
        self.struct = struct.Struct(">B" + "".join(TYPES[t][0] for t in self.types))
        self.counts = [TYPES[t][1] for t in self.types]

    def encode(self, values: list) -> bytes:
        flat: list = [self.rid]
        for val, n in zip(values, self.counts):
            if n == 1:
                flat.append(val)
            else:
                flat.extend(val)
        return pack(U, self.struct.pack(*flat))

    def decode(self, payload: bytes) -> dict:
        """Field values by name; a short package yields the fields it holds in full."""
        out = {}
        offset = 1
        for name, t in zip(self.names, self.types):
            fmt, n = TYPES[t]
            size = struct.calcsize(">" + fmt)
            if offset + size > len(payload):
                break
            vals = struct.unpack_from(">" + fmt, payload, offset)
            out[name] = vals[0] if n == 1 else list(vals)
            offset += size
        return out


def parse_names(payload: bytes) -> list[str]:
    return [n.strip() for n in payload.decode("ascii", "replace").split(",") if n.strip()]


class RTDEConnection:
    """One client: a reader thread for its requests and a sender thread for its outputs."""

    _ids = itertools.count(1)

    def __init__(self, sock: socket.socket, server: RTDEServer):
        self.sock = sock
        self.server = server
        self.ctl = server.ctl
        self.cid = next(self._ids)
        self.outputs: list[Recipe] = []
        self.inputs: dict[int, Recipe] = {}
        # Output and input recipes are numbered separately from 1 (ur_rtde hard-codes input ids 1..23).
        self.next_out_id = 1
        self.next_in_id = 1
        self.started = False
        self.closed = threading.Event()
        self.send_lock = threading.Lock()
        self.reader = threading.Thread(target=self._read_loop, name=f"rtde-read-{self.cid}", daemon=True)
        self.sender = threading.Thread(target=self._send_loop, name=f"rtde-send-{self.cid}", daemon=True)

    def start(self) -> None:
        self.reader.start()
        self.sender.start()

    # -- I/O helpers ---------------------------------------------------------------
    def _recv_exact(self, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("client closed the connection")
            buf += chunk
        return bytes(buf)

    def _send(self, data: bytes) -> None:
        with self.send_lock:
            self.sock.sendall(data)

    def close(self) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        self.ctl.release_inputs(self.cid)
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        self.server.forget(self)

    # -- requests ------------------------------------------------------------------
    def _read_loop(self) -> None:
        try:
            while not self.closed.is_set():
                size, mtype = HEADER.unpack(self._recv_exact(HEADER.size))
                payload = self._recv_exact(size - HEADER.size) if size > HEADER.size else b""
                self._handle(mtype, payload)
        except (OSError, ConnectionError, struct.error) as e:
            if not self.closed.is_set():
                log.debug("rtde %d: %s", self.cid, e)
        finally:
            self.close()

    def _handle(self, mtype: int, payload: bytes) -> None:
        ctl = self.ctl
        if mtype == V:
            version = struct.unpack(">H", payload[:2])[0] if len(payload) >= 2 else 0
            self._send(pack(V, bytes([1 if version in (1, 2) else 0])))
        elif mtype == v_:
            self._send(pack(v_, struct.pack(">IIII", *ctl.cfg.polyscope_version)))
        elif mtype == O:
            freq = struct.unpack(">d", payload[:8])[0] if len(payload) >= 8 else ctl.cfg.frequency
            names = parse_names(payload[8:])
            types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            rid = self.next_out_id if "NOT_FOUND" not in types else 0
            if rid:
                self.next_out_id += 1
                divisor = max(1, round(ctl.cfg.frequency / min(max(freq, 1.0), ctl.cfg.frequency)))
                self.outputs.append(Recipe(rid, names, types, divisor))
            self._send(pack(O, bytes([rid]) + ",".join(types).encode()))
        elif mtype == I:
            names = parse_names(payload)
            types = [INPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            held = ctl.claim_inputs(self.cid, [n for n, t in zip(names, types) if t != "NOT_FOUND"])
            types = ["IN_USE" if n in held else t for n, t in zip(names, types)]
            ok = all(t not in ("NOT_FOUND", "IN_USE") for t in types)
            rid = self.next_in_id if ok else 0
            if ok:
                self.next_in_id += 1
                self.inputs[rid] = Recipe(rid, names, types)
            self._send(pack(I, bytes([rid]) + ",".join(types).encode()))
        elif mtype == S:
            ok = bool(self.outputs) or bool(self.inputs)
            self.started = ok
            self._send(pack(S, bytes([1 if ok else 0])))
        elif mtype == P:
            self.started = False
            self._send(pack(P, bytes([1])))
        elif mtype == U:
            if not payload:
                return
            recipe = self.inputs.get(payload[0])
            if recipe is None:
                if self.started:
                    self._send(text_message(f"unknown input recipe {payload[0]}", level=1))
                return
            ctl.write_inputs(recipe.decode(payload))
        elif mtype == M:
            ctl.log_event(f"client message: {payload[1:1 + payload[0]].decode(errors='replace')}"
                          if payload else "client message")
        else:
            log.debug("rtde %d: unknown message type %d", self.cid, mtype)

    # -- outputs -------------------------------------------------------------------
    def _send_loop(self) -> None:
        """Encode each controller cycle's state for every recipe due; hold packages back while a
        delay fault is active, drop them while the stream is frozen."""
        last_tick = -1
        last_bucket: dict[int, int] = {}                  # recipe id -> last cycle bucket sent
        queue: collections.deque = collections.deque()     # (due time, bytes)
        try:
            while not self.closed.is_set():
                snap = self.ctl.wait_snapshot(last_tick, timeout=0.1)
                if snap is None:
                    continue
                last_tick = snap.tick
                if not self.started:
                    queue.clear()
                    continue
                now = time.monotonic()
                faults = self.ctl.link_faults(now)
                if faults.frozen:
                    continue
                for r in list(self.outputs):
                    # Cycles may be published in batches when the simulator catches up: send a
                    # recipe whenever its divided-down clock moved on, with the newest state.
                    bucket = snap.tick // r.divisor
                    if last_bucket.get(r.rid) != bucket:
                        last_bucket[r.rid] = bucket
                        queue.append((now + faults.delay, r.encode([snap.get(n) for n in r.names])))
                out = bytearray()
                while queue and queue[0][0] <= now:
                    out += queue.popleft()[1]
                if out:
                    self._send(bytes(out))
        except OSError as e:
            if not self.closed.is_set():
                log.debug("rtde %d send: %s", self.cid, e)
        finally:
            self.close()


class RTDEServer:
    """Accepts RTDE clients on ``host:30004``; any number may connect at once."""

    def __init__(self, ctl, listener):
        self.ctl = ctl
        self.listener = listener
        self.conns: set[RTDEConnection] = set()
        self.lock = threading.Lock()
        listener.on_accept = self._accept

    def _accept(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn = RTDEConnection(sock, self)
        with self.lock:
            self.conns.add(conn)
        conn.start()

    def forget(self, conn: RTDEConnection) -> None:
        with self.lock:
            self.conns.discard(conn)

    def drop_all(self) -> int:
        with self.lock:
            conns = list(self.conns)
        for c in conns:
            c.close()
        return len(conns)

    def count(self) -> int:
        with self.lock:
            return len(self.conns)
