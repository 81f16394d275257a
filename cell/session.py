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

A session file is never overwritten: it is created exclusively (a name that
exists gets ``-1``, ``-2``... and the writer says so), and the writer holds an
exclusive ``flock`` on it for its whole life, so a recovery (which takes the
same lock, without waiting) never touches a file a live run is writing; the
kernel drops the lock when the writer's process dies, however it dies.

The queue between the producers and the writer thread is bounded: a full queue
(the disk slower than the cell for ~15 s) drops the new message and counts it
(the count goes into the session as a warning and a ``session_stats`` record),
because a producer must never block the supervisor's loop and a log message is
worth less than the arm's next stop check. A writer that fails (a full disk,
an I/O error) stops recording at once and calls ``on_error`` (``dlo-cell run``
brings the arm to rest); what was flushed before stays readable.
"""
from __future__ import annotations

import fcntl
import importlib.metadata
import json
import os
import queue
import re
import shutil
import subprocess
import sys
import tempfile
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
from planning.validate import ConfigError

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


class SessionFileError(ConfigError):
    """The session file cannot be created or written (bad path, no permission, no space)."""


# the bound of the producer queue: ~15 s of every topic at the lab cell's rates (~270 messages/s,
# ~30 MB of 640x480 JPEG frames), far more than a healthy disk ever lags behind
MAX_QUEUE = 4096


def safe_name(name, default: str = "session") -> str:
    """A job name as one file-name component: letters, digits and ``._-`` kept, every other run
    of characters (``/``, spaces, control characters) one ``_``; no leading dots (``..``, hidden
    files); at most 64 characters."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", str(name))
    s = s.strip("._-")[:64].rstrip("._-")
    return s or default


def session_path(folder, name, stamp: str) -> Path:
    """Where a run of the job ``name`` records by default: FOLDER/NAME-STAMP.mcap, NAME sanitised."""
    return Path(folder) / f"{safe_name(name)}-{safe_name(stamp, 'run')}.mcap"


def _oserror_line(path: Path, e: OSError) -> str:
    return f"{path}: {e.strerror or type(e).__name__}"


def check_session_path(path) -> Path:
    """Fail early, with one line, when no session file can be created beside ``path`` (a folder
    that is not writable, /proc, a file where a folder should be): before the cell is built."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".dlo-cell-probe-", dir=p.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise SessionFileError(f"session file {_oserror_line(p, e)} (fix: --log a path in a writable folder)") from None
    return p


def open_exclusive(path) -> tuple[object, Path, str]:
    """(file, path, note): ``path`` created exclusively (never truncating what is there) and
    locked; a name that exists becomes NAME-1, NAME-2... and ``note`` says so ("" otherwise)."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SessionFileError(f"session file {_oserror_line(p, e)} (fix: --log a path in a writable folder)") from None
    for i in range(1000):
        cand = p if i == 0 else p.with_name(f"{p.stem}-{i}{p.suffix}")
        try:
            fd = os.open(cand, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
        except FileExistsError:
            continue
        except OSError as e:
            raise SessionFileError(f"session file {_oserror_line(cand, e)} "
                                   f"(fix: --log a path in a writable folder)") from None
        # blocking: a recovery that locked this empty file in the instant after its creation finds
        # no MCAP magic and lets go at once
        fcntl.flock(fd, fcntl.LOCK_EX)
        note = "" if cand == p else f"session file {p} exists; recording to {cand} instead"
        return os.fdopen(fd, "wb"), cand, note
    raise SessionFileError(f"session file {p}: 1000 files of that name exist (fix: --log another name)")


def session_in_use(path) -> bool:
    """True while a live writer holds the session's lock."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def _stderr(msg: str) -> None:
    print(f"dlo-cell: {msg}", file=sys.stderr)


class SessionWriter:
    """Thread-safe producer API over an MCAP writer that runs in its own thread.

    ``path`` is never overwritten (see ``open_exclusive``; ``self.path`` is where it records).
    ``notice(msg)`` gets the one-line notes (a renamed file, a failed or lossy writer; default:
    stderr); ``on_error(exc)`` is called once, from the writer thread, when writing fails (also
    when it is assigned after the failure). ``wrap_file``: a function of the open file returning
    the object the MCAP writer writes to (fault injection in the tests)."""

    def __init__(self, path: str | Path, provenance: dict, *, flush_s: float = 1.0,
                 image_format: str = "jpeg", max_queue: int = MAX_QUEUE, notice=_stderr, on_error=None,
                 wrap_file=None):
        self.flush_s = float(flush_s)
        self.image_format = image_format
        self.notice = notice or (lambda msg: None)
        self._on_error = on_error
        self._error_reported = False
        self._q: queue.Queue = queue.Queue(maxsize=max(1, int(max_queue)))
        self._raw, self.path, self.renamed = open_exclusive(path)
        if self.renamed:
            self.notice(self.renamed)
        self._file = wrap_file(self._raw) if wrap_file is not None else self._raw
        self.counts: dict[str, int] = {t: 0 for t in TOPICS}
        self.dropped: dict[str, int] = {}
        self._dropped_logged = 0
        self._drop_lock = threading.Lock()
        self.error: BaseException | None = None
        self._closed = False
        try:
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
        except OSError as e:
            # nothing worth keeping yet: the file goes, and the run never starts
            self._close_file()
            self.path.unlink(missing_ok=True)
            raise SessionFileError(f"session file {_oserror_line(self.path, e)} "
                                   f"(fix: free space or --log a path on another disk)") from None
        self._thread = threading.Thread(target=self._run, name="session-writer", daemon=True)
        self._thread.start()

    @property
    def on_error(self):
        return self._on_error

    @on_error.setter
    def on_error(self, fn) -> None:
        self._on_error = fn
        if self.error is not None:
            self._report_error()

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    @property
    def failure(self) -> str:
        """One line on why the writer stopped ("" while it is healthy)."""
        if self.error is None:
            return ""
        e = self.error
        why = e.strerror if isinstance(e, OSError) and e.strerror else f"{type(e).__name__}: {e}"
        return (f"session file {self.path}: {why}; recording stopped after "
                f"{sum(self.counts.values())} messages (what was written before is kept)")

    # --- producer side: cheap, never blocks -------------------------------------------------
    def write(self, topic: str, t: float, payload) -> None:
        if topic not in self._channels:
            raise KeyError(f"unknown session topic {topic!r}")
        if self._closed:
            return
        try:
            if self.error is not None:
                raise queue.Full
            self._q.put_nowait((topic, float(t), payload))
        except queue.Full:
            with self._drop_lock:
                self.dropped[topic] = self.dropped.get(topic, 0) + 1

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

    def _add(self, topic: str, t: float, data: bytes) -> None:
        ns = int(round(max(t, 0.0) * 1e9))
        self._mcap.add_message(self._channels[topic], ns, data, ns)
        self.counts[topic] += 1

    def _log_drops(self, t: float) -> None:
        """The messages dropped since the last note, as a warning in the session itself."""
        n = self.dropped_total
        if n > self._dropped_logged:
            msg = f"session: {n - self._dropped_logged} message(s) dropped (writer queue full; {n} in all)"
            self._dropped_logged = n
            self._add("/log", t, dumps(fg.log(t, "warning", msg)))

    def _drain(self, deadline: float | None) -> bool:
        """Write queued messages until the deadline; True when a close was requested."""
        last_t = 0.0
        while True:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                item = self._q.get(timeout=timeout) if timeout is None or timeout > 0 else self._q.get_nowait()
            except queue.Empty:
                self._log_drops(last_t)
                return False
            if item is None:
                self._log_drops(last_t)
                return True
            topic, t, payload = item
            last_t = t
            self._add(topic, t, self._encode(topic, t, payload))

    def _run(self) -> None:
        try:
            done = False
            while not done:
                done = self._drain(time.monotonic() + self.flush_s)
                self._mcap.flush()   # close the open chunk: a crash loses at most ~flush_s
                self._file.flush()
            self._mcap.add_metadata("session_stats", {"messages": str(sum(self.counts.values())),
                                                      "dropped": json.dumps(self.dropped)})
            self._mcap.finish()
            self._file.flush()
        except BaseException as e:  # surfaced through on_error / failure; the producers never see it
            self.error = e
            self._report_error()
        finally:
            self._close_file()

    def _report_error(self) -> None:
        if self._error_reported or self._on_error is None:
            return
        self._error_reported = True
        try:
            self._on_error(self.error)
        except Exception:  # noqa: BLE001 - the owner's hook must not kill the writer's clean-up
            pass

    def _close_file(self) -> None:
        for f in (self._file, self._raw):
            try:
                f.close()      # also drops the lock
            except Exception:  # noqa: BLE001 - a full disk fails the close's flush too
                pass

    def close(self) -> None:
        """Finish the file (footer, index). Never raises: a writer that failed is reported through
        ``notice`` and ``failure``/``error``, so the caller's own clean-up (the arm, the drivers)
        still runs."""
        if self._closed:
            return
        self._closed = True
        while self._thread.is_alive():
            try:
                self._q.put(None, timeout=0.1)
                break
            except queue.Full:
                continue
        self._thread.join()
        if self.error is not None:
            self.notice(self.failure)
        elif self.dropped_total:
            self.notice(f"session file {self.path}: {self.dropped_total} message(s) dropped "
                        f"(the disk was slower than the cell)")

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


class SessionInUse(Exception):
    """A live writer holds the session (its run is still recording): it is left alone."""


def recover_session(path: str | Path) -> Recovery | None:
    """Rewrite an unfinished session's complete chunks into a valid file; None if it was fine.
    Raises ``SessionInUse`` while a writer holds the file's lock; holds that lock itself while it
    rewrites, so two recoveries never race."""
    p = Path(path)
    fd = os.open(p, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SessionInUse(f"{p}: in use by a running writer (left alone)") from None
        return _recover_locked(p)
    finally:
        os.close(fd)


def _recover_locked(p: Path) -> Recovery | None:
    if has_footer(p):
        try:
            with open(p, "rb") as f:
                make_reader(f).get_summary()
            return None
        except Exception:
            pass
    records, problem, _ = _scan_records(p)
    tmp = p.with_name(p.name + ".recovering")
    try:
        n = _rewrite(records, problem, tmp)
        backup = p.with_name(p.name + ".unfinished")
        i = 0
        while backup.exists():      # an earlier recovery's original is kept too
            i += 1
            backup = p.with_name(f"{p.name}.unfinished-{i}")
        shutil.copyfile(p, backup)
    except BaseException:
        tmp.unlink(missing_ok=True)   # a disk that fills up mid-recovery leaves the original as it was
        raise
    os.replace(tmp, p)
    return Recovery(path=p, backup=backup, messages=n, problem=problem or "no footer (the writer did not finish)")


def _rewrite(records: list, problem: str, tmp: Path) -> int:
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
    return n
