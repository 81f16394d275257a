"""Session recording: one MCAP file per run, written from its own thread.

Producers (the supervisor, the vision side) call the ``SessionWriter`` methods,
which only put a tuple on a queue; the writer thread encodes JSON, adds the
messages and closes a chunk about every ``flush_s`` seconds of wall time, so a
crash loses at most the open chunk and nothing is ever written from the 500 Hz
loop. Provenance goes in a metadata record at the start of the file.

A writer killed before ``close`` leaves a file without summary and footer:
``read_session`` still returns every complete chunk (the stream is scanned
record by record up to the first damaged or missing byte) and
``recover_session`` rewrites those chunks into a valid, indexed file, keeping
the original as ``NAME.unfinished``.
"""
from __future__ import annotations

import importlib.metadata
import json
import os
import queue
import shutil
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from cell import foxglove as fg

MAGIC = b"\x89MCAP0\r\n"

# topic -> schema name ("" = schemaless project JSON)
TOPICS: dict[str, str] = {
    "/camera/image": "foxglove.CompressedImage",
    "/plane/shapes": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransform",
    "/log": "foxglove.Log",
    "/robot/state": "dlo_cell.RobotState",
    "/robot/command": "dlo_cell.Command",
    "/vision/estimate": "dlo_cell.Estimate",
    "/vision/errors": "dlo_cell.Errors",
    "/cell/events": "dlo_cell.Event",
    "/cell/status": "dlo_cell.Status",
    "/cell/plan": "dlo_cell.Plan",
    "/sim/truth": "dlo_cell.SimTruth",     # dry run: the simulated strip the camera rendered
}
PROJECT_SCHEMA = {"type": "object", "additionalProperties": True}
PACKAGES = ("numpy", "scipy", "torch", "torchvision", "ultralytics", "ur-rtde", "ruckig", "pin", "mcap",
            "opencv-python", "dlo-cell")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if hasattr(o, "to_json"):
        return o.to_json()
    if hasattr(o, "value"):  # enums
        return o.value
    return str(o)


def dumps(obj) -> bytes:
    return json.dumps(obj, default=_json_default, allow_nan=True).encode()


def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def git_commit(repo: Path | None = None) -> str:
    repo = repo or Path(__file__).resolve().parent.parent
    try:
        r = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                           timeout=5)
        head = r.stdout.strip() if r.returncode == 0 else "unknown"
        d = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, timeout=5)
        return head + ("+dirty" if d.returncode == 0 and d.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class SessionWriter:
    """Thread-safe producer API over an MCAP writer that runs in its own thread."""

    def __init__(self, path: str | Path, provenance: dict, *, flush_s: float = 1.0,
                 image_format: str = "jpeg"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_s = float(flush_s)
        self.image_format = image_format
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._file = open(self.path, "wb")
        self._mcap = Writer(self._file, chunk_size=64 * 1024 * 1024, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library="dlo-cell")
        self._channels: dict[str, int] = {}
        schema_ids: dict[str, int] = {}
        for topic, schema in TOPICS.items():
            if schema not in schema_ids:
                data = fg.schema_bytes(schema) if schema in fg.SCHEMAS else json.dumps(
                    dict(PROJECT_SCHEMA, title=schema)).encode()
                schema_ids[schema] = self._mcap.register_schema(schema, "jsonschema", data)
            self._channels[topic] = self._mcap.register_channel(topic, "json", schema_ids[schema])
        # every value JSON-encoded, strings too, so reading it back is exact
        self._mcap.add_metadata("provenance", {k: json.dumps(v, default=_json_default)
                                               for k, v in provenance.items()})
        self._mcap.flush()
        self._file.flush()
        self.counts: dict[str, int] = {t: 0 for t in TOPICS}
        self.error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="session-writer", daemon=True)
        self._thread.start()

    # --- producer side: cheap, never blocks -------------------------------------------------
    def write(self, topic: str, t: float, payload) -> None:
        if topic not in self._channels:
            raise KeyError(f"unknown session topic {topic!r}")
        if not self._closed:
            self._q.put((topic, float(t), payload))

    def image(self, t: float, encoded: bytes, fmt: str, frame_index: int = 0) -> None:
        self.write("/camera/image", t, ("image", encoded, fmt, frame_index))

    def log(self, t: float, level: str, message: str) -> None:
        self.write("/log", t, fg.log(t, level, message))

    def transform(self, t: float, parent: str, child: str, T) -> None:
        self.write("/tf", t, fg.frame_transform(t, parent, child, np.array(T, dtype=float)))

    def shapes(self, t: float, planned_xy=None, observed_xy=None) -> None:
        ents = []
        if planned_xy is not None:
            ents.append(fg.line_entity(t, "planned", planned_xy, (0.1, 0.8, 0.2, 1.0)))
        if observed_xy is not None:
            ents.append(fg.line_entity(t, "observed", observed_xy, (0.9, 0.2, 0.1, 1.0)))
        self.write("/plane/shapes", t, fg.scene_update(ents))

    # --- writer thread ---------------------------------------------------------------------
    def _encode(self, topic: str, t: float, payload) -> bytes:
        if isinstance(payload, tuple) and payload and payload[0] == "image":
            _, data, fmt, _idx = payload
            return dumps(fg.compressed_image(t, data, fmt))
        return dumps(payload)

    def _drain(self, deadline: float | None) -> bool:
        """Write queued messages until the deadline; True when a close was requested."""
        while True:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                item = self._q.get(timeout=timeout) if timeout is None or timeout > 0 else self._q.get_nowait()
            except queue.Empty:
                return False
            if item is None:
                return True
            topic, t, payload = item
            ns = int(round(max(t, 0.0) * 1e9))
            self._mcap.add_message(self._channels[topic], ns, self._encode(topic, t, payload), ns)
            self.counts[topic] += 1

    def _run(self) -> None:
        try:
            done = False
            while not done:
                done = self._drain(time.monotonic() + self.flush_s)
                self._mcap.flush()   # close the open chunk: a crash loses at most ~flush_s
                self._file.flush()
            self._mcap.finish()
            self._file.close()
        except BaseException as e:  # surfaced by close(); the producers must never see it
            self.error = e

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._q.put(None)
        self._thread.join()
        if self.error is not None:
            raise RuntimeError(f"session {self.path}: writer failed: {self.error}") from self.error

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --- reading -----------------------------------------------------------------------------------
@dataclass
class SessionData:
    path: Path
    provenance: dict = field(default_factory=dict)
    messages: dict[str, list[tuple[float, dict]]] = field(default_factory=dict)
    complete: bool = True          # footer present and the summary readable
    problem: str = ""              # what was wrong with the file, if anything
    bytes_read: int = 0            # offset of the end of the last good record

    def topic(self, name: str) -> list[tuple[float, dict]]:
        return self.messages.get(name, [])

    @property
    def message_count(self) -> int:
        return sum(len(v) for v in self.messages.values())


class SessionUnreadable(Exception):
    """Not an MCAP file, or nothing at all could be read from it."""


def _decode(data: bytes):
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None


def _provenance(meta: Metadata) -> dict:
    out = {}
    for k, v in meta.metadata.items():
        try:
            out[k] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            out[k] = v
    return out


def has_footer(path: str | Path) -> bool:
    p = Path(path)
    size = p.stat().st_size
    if size < 2 * len(MAGIC):
        return False
    with open(p, "rb") as f:
        head = f.read(len(MAGIC))
        f.seek(size - len(MAGIC))
        tail = f.read(len(MAGIC))
    return head == MAGIC and tail == MAGIC


def _scan_records(path: Path):
    """Records of a possibly truncated/corrupt file, up to the first bad one; (records, problem, offset)."""
    records, problem = [], ""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise SessionUnreadable(f"{path}: not an MCAP file (bad magic)")
        f.seek(0)
        reader = StreamReader(f, emit_chunks=False, validate_crcs=True, record_size_limit=1 << 30)
        offset = len(MAGIC)
        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception as e:  # truncated chunk, CRC mismatch, garbage: keep what came before
                problem = f"unreadable after byte {offset}: {type(e).__name__}: {e}".strip()
                break
            records.append(rec)
            offset = f.tell()
    return records, problem, offset


def read_session(path: str | Path) -> SessionData:
    """Every readable message of a session; tolerant of a missing footer or a damaged tail."""
    p = Path(path)
    if not p.is_file():
        raise SessionUnreadable(f"{p}: no such file")
    data = SessionData(path=p)
    if has_footer(p):
        try:
            with open(p, "rb") as f:
                reader = make_reader(f)
                channels: dict[int, str] = {}
                for schema, channel, msg in reader.iter_messages(log_time_order=True):
                    data.messages.setdefault(channel.topic, []).append((msg.log_time / 1e9, _decode(msg.data)))
                for meta in reader.iter_metadata():
                    if meta.name == "provenance":
                        data.provenance = _provenance(meta)
                data.bytes_read = p.stat().st_size
                del channels
            return data
        except (McapError, Exception) as e:  # fall through to the record scan
            data = SessionData(path=p, problem=f"index unreadable ({type(e).__name__}: {e})")
    records, problem, offset = _scan_records(p)
    data.complete = False
    data.problem = "; ".join(x for x in (data.problem, problem or "no footer (the writer did not finish)") if x)
    data.bytes_read = offset
    channels: dict[int, str] = {}
    for rec in records:
        if isinstance(rec, Channel):
            channels[rec.id] = rec.topic
        elif isinstance(rec, Message) and rec.channel_id in channels:
            data.messages.setdefault(channels[rec.channel_id], []).append((rec.log_time / 1e9, _decode(rec.data)))
        elif isinstance(rec, Metadata) and rec.name == "provenance":
            data.provenance = _provenance(rec)
    for v in data.messages.values():
        v.sort(key=lambda m: m[0])
    if not records:
        raise SessionUnreadable(f"{p}: nothing readable ({data.problem})")
    return data


@dataclass
class Recovery:
    path: Path
    backup: Path
    messages: int
    problem: str


def recover_session(path: str | Path) -> Recovery | None:
    """Rewrite an unfinished session's complete chunks into a valid file; None if it was fine."""
    p = Path(path)
    if has_footer(p):
        try:
            with open(p, "rb") as f:
                make_reader(f).get_summary()
            return None
        except Exception:
            pass
    records, problem, _ = _scan_records(p)
    tmp = p.with_name(p.name + ".recovering")
    n = 0
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="dlo-cell (recovered)")
        schema_map: dict[int, int] = {0: 0}
        chan_map: dict[int, int] = {}
        for rec in records:
            if isinstance(rec, Schema):
                schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                chan_map[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                      schema_map.get(rec.schema_id, 0), dict(rec.metadata))
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Message) and rec.channel_id in chan_map:
                w.add_message(chan_map[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n += 1
        w.add_metadata("recovery", {"problem": problem or "no footer", "messages": str(n),
                                    "recovered_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        w.finish()
    backup = p.with_name(p.name + ".unfinished")
    shutil.copyfile(p, backup)
    os.replace(tmp, p)
    return Recovery(path=p, backup=backup, messages=n, problem=problem or "no footer (the writer did not finish)")
