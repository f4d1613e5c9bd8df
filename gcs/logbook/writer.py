"""The crash-safe MCAP writer of a run: `Logbook`.

Times: every message's MCAP *log time* is the sim time in ns (t_k = k·Δt since the run's start),
its *publish time* the wall time in ns since the Unix epoch when it was logged. Channels and
schemas are registered lazily, once, on first use.

Crash safety: data goes into small chunks (16 KiB by default) and the open chunk is closed and
handed to the OS at least every `flush_interval_s` of wall time, from the writing call itself
and, when the caller goes quiet, from a background thread. A process killed with SIGKILL keeps
what the OS has (the page cache survives the process), so it loses at most the last interval;
`fsync=True` also survives a power cut, at the price of a disk sync per flush. A 1 MiB chunk,
mcap's default, kept nothing at all of 8200 messages in the same test (DESIGN.md).
"""

from __future__ import annotations

import itertools
import json
import operator
import os
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer

from gcs import __version__
from gcs.errors import LogError
from gcs.logbook import topics
from gcs.logbook.encoding import (
    LIST_MAX_ELEMENTS,
    JsonPayloads,
    flat_arrays_json,
    schema_bytes,
)
from gcs.logbook.runinfo import RUN_METADATA_NAME, SCENARIO_ATTACHMENT, RunInfo
from gcs.logbook.topics import Direction

LIBRARY_PREFIX = "mqs/"
"""Every log this package writes names itself in the MCAP header's `library` with this prefix."""
IDENTITY_METADATA = "mqs.log"
END_METADATA = "mqs.end"
DEFAULT_CHUNK_SIZE = 16 * 1024

try:
    from importlib.metadata import version as _version

    _MCAP_VERSION = _version("mcap")
except Exception:  # pragma: no cover - mcap is a dependency
    _MCAP_VERSION = "unknown"


def library_string() -> str:
    """The MCAP header `library` of a log written by this version."""
    return f"{LIBRARY_PREFIX}{__version__} mcap-python/{_MCAP_VERSION}"


def ensure_log_folder(out_dir: str | Path) -> Path:
    """The log folder `out_dir`, created if need be; a one-line `LogError` if it cannot be
    (called before a run's planning too, so that a bad `--out` fails at once)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise LogError(f"log folder {out}: is a file, not a folder (give --out a folder)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"log folder {out}: cannot create it: {exc.strerror}") from None
    return out


def default_log_path(out_dir: str | Path, scenario_name: str, now: datetime | None = None) -> Path:
    """A new path `out_dir/<scenario>-<UTC timestamp>[-n].mcap` (creating `out_dir`), reserved
    by creating it empty: runs started in the same second each get their own name even before
    their writers open them (`Logbook` takes an empty file)."""
    stamp = (now or datetime.now(UTC)).astimezone(UTC).strftime("%Y%m%dT%H%M%SZ")
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", scenario_name).strip("._") or "run"
    out = ensure_log_folder(out_dir)
    for n in itertools.count():
        path = out / (f"{safe}-{stamp}.mcap" if n == 0 else f"{safe}-{stamp}-{n}.mcap")
        try:
            with open(path, "xb"):
                return path
        except FileExistsError:
            continue
        except OSError as exc:
            raise LogError(f"log folder {out}: cannot create {path.name}: {exc.strerror}") from None
    raise AssertionError("unreachable")  # pragma: no cover


def release_unused_log_path(path: Path | None) -> None:
    """Remove a path `default_log_path` reserved if the run wrote nothing there (it failed
    before its writer opened the file), so no empty .mcap is left behind."""
    if path is None:
        return
    try:
        if path.stat().st_size == 0:
            path.unlink()
    except FileNotFoundError:
        pass


def _open_new(path: Path) -> BinaryIO:
    """Open `path` for a new log: a file that does not exist yet, or an empty one (reserved by
    `default_log_path`); anything with content raises FileExistsError."""
    try:
        return open(path, "xb")
    except FileExistsError:
        if not path.is_file() or path.stat().st_size != 0:
            raise
        return open(path, "r+b")


def _ns(value: Any, name: str) -> int:
    try:
        t = operator.index(value)
    except TypeError:
        raise LogError(f"{name} {value!r} is not an integer number of nanoseconds") from None
    if t < 0:
        raise LogError(f"{name} {t} is negative; times are nanoseconds >= 0")
    return t


class TypedRecords:
    """The typed records of a run log, built on `json`, `metadata` and `attachment`: written
    once here for both writers (`Logbook` in-process, `LogbookProcess` in a child)."""

    def estimate(
        self, step: int, t_sim_ns: int, x: np.ndarray, p_diag: np.ndarray, **extra: Any
    ) -> None:
        """The filter's estimate `x` (3, 4, N) (conventions.md) and covariance diagonal."""
        obj = {"step": int(step), "t_s": t_sim_ns * 1e-9, "x": x, "p_diag": p_diag, **extra}
        self.json(topics.ESTIMATE, "mqs.Estimate", obj, t_sim_ns)

    def truth(self, agent_id: int, t_sim_ns: int, state: Mapping[str, Any]) -> None:
        """One vehicle's ground truth (e.g. pos_m, vel_m_s, rotor speeds) under `/truth/`."""
        self.json(topics.truth_topic(agent_id), "mqs.Truth", dict(state), t_sim_ns)

    def run_info(self, info: RunInfo) -> None:
        """The run's metadata record and its scenario text as an attachment."""
        self.metadata(RUN_METADATA_NAME, info.as_metadata())
        self.attachment(SCENARIO_ATTACHMENT, "application/toml", info.scenario_text.encode())


class Logbook(TypedRecords):
    """Writes one run's MCAP log. Use as a context manager; it always closes the file validly.

    `path` must not exist (a log is never overwritten); its folder must. `wall_clock` returns
    seconds (injected for tests). `compression` is mcap's `CompressionType`.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = 1.0,
        wall_clock: Callable[[], float] = time.time,
        compression: CompressionType = CompressionType.ZSTD,
        background_flush: bool = True,
        fsync: bool = False,
        array_list_max: int = LIST_MAX_ELEMENTS,
    ) -> None:
        if not isinstance(chunk_size, int) or chunk_size < 1024:
            raise LogError(f"chunk_size {chunk_size!r} must be an integer >= 1024 bytes")
        if not flush_interval_s > 0:
            raise LogError(f"flush_interval_s {flush_interval_s!r} must be > 0 seconds")
        self.path = Path(path)
        if self.path.is_dir():
            raise LogError(f"log path {self.path} is a directory; give a file name")
        try:
            self._file: BinaryIO = _open_new(self.path)  # closed in close()
        except FileExistsError:
            raise LogError(
                f"log {self.path} already exists; a log is never overwritten (choose another "
                "path or --out folder)"
            ) from None
        except (FileNotFoundError, NotADirectoryError):
            raise LogError(f"log folder {self.path.parent} does not exist") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile="", library=library_string())
        self._clock = wall_clock
        self._interval_s = float(flush_interval_s)
        self._fsync = fsync
        self._json = JsonPayloads(array_list_max)
        self._list_max = array_list_max
        self._lock = threading.RLock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._frame_channels: dict[tuple[Direction, int, str], tuple[int, int]] = {}
        self._datagram_channels: dict[tuple[Direction, int], int] = {}
        # a datagram channel's decoded channels by message name (keyed by the channel id: an
        # enum in a key costs a Python-level hash, ~70 a step)
        self._decoded_channels: dict[int, dict[str, int]] = {}
        self.engine_framer: Any = None  # the in-process engine's `StepFramer` (RunLog's records)
        self.foxglove_log: Any = None  # `logbook.foxglove.FoxgloveLog` once RunLog sent a scene
        # RunLog's decoded topics: (Δt ns, every how many steps), None for every frame
        self.decode_cadence: tuple[int, int] | None = None
        self._seq: dict[int, int] = {}
        self._topic_of: dict[int, str] = {}
        self._closed = False
        self._last_flush_s = self._clock()
        self._writer.add_metadata(
            IDENTITY_METADATA,
            {
                "format": str(topics.FORMAT_VERSION),
                "log_time": "sim time, ns since the run's start",
                "publish_time": "wall time, ns since the Unix epoch",
                "frames": "raw MAVLink 2 frames on /mavlink/<in|out>/<sysid>/<MSG>",
            },
        )
        self._file.flush()
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        if background_flush:
            self._flusher = threading.Thread(
                target=self._flush_loop, name=f"logbook-flush:{self.path.name}", daemon=True
            )
            self._flusher.start()

    # -- lifecycle ----------------------------------------------------------------------

    def __enter__(self) -> Logbook:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is None:
            self.close()
        else:
            self.close(status="aborted", error=f"{exc_type.__name__}: {exc}")

    def close(self, status: str = "complete", error: str = "") -> None:
        """Write the summary (statistics, indexes) and close the file; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        if self._flusher is not None:
            self._flusher.join(timeout=5.0)
        try:
            end = {"status": status, "messages": str(sum(self._seq.values()))}
            if error:
                end["error"] = error
            self._writer.add_metadata(END_METADATA, end)
            self._writer.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        finally:
            self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        with self._lock:
            return {self._topic_of[c]: n for c, n in self._seq.items()}

    # -- writing --------------------------------------------------------------------------

    def frame(
        self,
        direction: Direction,
        sysid: int,
        msg_name: str,
        raw: bytes,
        fields: Mapping[str, Any] | None,
        t_sim_ns: int,
        t_wall_ns: int | None = None,
    ) -> None:
        """Log one MAVLink frame: `raw` bit-exact, and `fields` (its decoded values) as JSON.

        `sysid` is the vehicle's system id at the other end of the link. `fields=None` logs
        the raw frame only (a frame that did not decode).
        """
        key = (direction, sysid, msg_name)
        if not isinstance(raw, bytes):
            if not isinstance(raw, bytearray | memoryview):
                raise LogError(f"frame raw for {msg_name!r} must be bytes, got {type(raw)}")
            raw = bytes(raw)
        t_sim = _ns(t_sim_ns, "t_sim_ns")
        with self._lock:
            self._check_open()
            chans = self._frame_channels.get(key)
            if chans is None or (chans[1] == 0 and fields is not None):
                chans = self._register_frame(direction, sysid, msg_name, fields)
            t_wall = self._wall_ns(t_wall_ns)
            self._add(chans[0], raw, t_sim, t_wall)
            if fields is not None:
                self._add(chans[1], self._json.dumps(fields, chans[1]), t_sim, t_wall)
            self._maybe_flush()

    def json(
        self,
        topic: str,
        schema_name: str,
        obj: Any,
        t_sim_ns: int,
        t_wall_ns: int | None = None,
        schema: bytes | None = None,
    ) -> None:
        """Log `obj` as JSON on `topic`; its schema is `schema` or inferred from the first `obj`.

        numpy arrays inside `obj` are written exactly (see `encoding`).
        """
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise LogError(f"topic {topic!r} must be a string starting with '/'")
        t_sim = _ns(t_sim_ns, "t_sim_ns")
        data = flat_arrays_json(obj, self._list_max) if type(obj) is dict else None
        if data is None:  # not a flat record of numbers and float64 arrays
            data = self._json.dumps(obj)
        with self._lock:
            self._check_open()
            chan = self._channels.get(topic)
            if chan is None:
                if schema is None:
                    schema = schema_bytes(schema_name, self._json.plain(obj))
                chan = self._channel(topic, topics.JSON_ENCODING, schema_name, schema)
            self._add(chan, data, t_sim, self._wall_ns(t_wall_ns))
            self._maybe_flush()

    def message(self, topic: str, msg: Any, t_sim_ns: int, t_wall_ns: int | None = None) -> None:
        """Log a Foxglove SDK message (`foxglove.messages`, e.g. `SceneUpdate`) on `topic`: its
        bytes are the SDK's `encode()`, its channel's schema the SDK's own `get_schema()`
        (protobuf), so Foxglove and any protobuf reader decode it as the SDK defines it."""
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise LogError(f"topic {topic!r} must be a string starting with '/'")
        t_sim = _ns(t_sim_ns, "t_sim_ns")
        data = msg.encode()
        with self._lock:
            self._check_open()
            chan = self._channels.get(topic)
            if chan is None:
                schema = msg.get_schema()
                chan = self._channel(topic, topics.PROTOBUF_ENCODING, schema.name, schema.data,
                                     schema_encoding=schema.encoding)  # fmt: skip
            self._add(chan, data, t_sim, self._wall_ns(t_wall_ns))
            self._maybe_flush()

    def raw(
        self,
        topic: str,
        encoding: str,
        data: bytes,
        t_sim_ns: int,
        t_wall_ns: int | None = None,
        channel_metadata: Mapping[str, str] | None = None,
    ) -> None:
        """Log `data` as is on `topic` (schemaless, message encoding `encoding`, e.g. a whole
        MAVLink datagram as `mavlink2`); `channel_metadata` is used when the channel is new."""
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise LogError(f"topic {topic!r} must be a string starting with '/'")
        if not isinstance(data, bytes):
            raise LogError(f"raw data for {topic!r} must be bytes, got {type(data).__name__}")
        t_sim = _ns(t_sim_ns, "t_sim_ns")
        with self._lock:
            self._check_open()
            chan = self._channels.get(topic)
            if chan is None:
                chan = self._channel(topic, encoding, "", None, channel_metadata)
            self._add(chan, data, t_sim, self._wall_ns(t_wall_ns))
            self._maybe_flush()

    def datagram(
        self,
        direction: Direction,
        sysid: int,
        data: bytes,
        t_sim_ns: int,
        t_wall_ns: int,
        decoded: Sequence[tuple[str, bytes]] = (),
        schema: Callable[[str, bytes], bytes] | None = None,
    ) -> None:
        """One whole datagram on `/mavlink/<dir>/<sysid>` and its frames' decoded JSON
        (`mavjson.FrameJson`'s (message name, JSON bytes)) on `/decoded/<dir>/<sysid>/<MSG>`;
        `schema(name, json)` gives a new decoded channel's JSON schema (else inferred).

        The fast path of `RunLog`'s records (~one mcap `add_message` a message): the caller has
        checked the key and the times (`RunLog.datagram`)."""
        with self._lock:
            self._check_open()
            chan = self._datagram_channels.get((direction, sysid))
            if chan is None:
                chan = self._datagram_channel(direction, sysid)
            seq, of_link, add = self._seq, self._decoded_channels[chan], self._writer.add_message
            n = seq[chan]
            seq[chan] = n + 1
            add(chan, t_sim_ns, data, t_wall_ns, n)
            for name, text in decoded:
                dec = of_link.get(name)
                if dec is None:
                    dec = self._decoded_channel(direction, sysid, name, text, schema)
                n = seq[dec]
                seq[dec] = n + 1
                add(dec, t_sim_ns, text, t_wall_ns, n)
            self._maybe_flush()

    def metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """An MCAP Metadata record; values that are not strings are written as JSON."""
        if not isinstance(name, str) or not name:
            raise LogError(f"metadata name {name!r} must be a non-empty string")
        flat = {}
        for k, v in data.items():
            if not isinstance(k, str):
                raise LogError(f"metadata {name!r} key {k!r} must be a string")
            flat[k] = v if isinstance(v, str) else self._json.dumps(v).decode()
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, flat)

    def attachment(self, name: str, media_type: str, data: bytes, t_sim_ns: int = 0) -> None:
        """An MCAP Attachment (e.g. the scenario file); create time = wall time."""
        if not isinstance(data, bytes | bytearray):
            raise LogError(f"attachment {name!r} data must be bytes, got {type(data).__name__}")
        t_sim = _ns(t_sim_ns, "t_sim_ns")
        with self._lock:
            self._check_open()
            self._writer.add_attachment(self._wall_ns(None), t_sim, name, media_type, bytes(data))

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS now."""
        with self._lock:
            if self._closed:
                return
            self._flush_locked()

    # -- internals ------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise LogError(f"logbook {self.path} is closed; nothing more can be written")

    def _wall_ns(self, t_wall_ns: int | None) -> int:
        if t_wall_ns is None:
            return int(self._clock() * 1e9)
        return _ns(t_wall_ns, "t_wall_ns")

    def _add(self, chan: int, data: bytes, t_sim: int, t_wall: int) -> None:
        seq = self._seq[chan]
        self._seq[chan] = seq + 1
        self._writer.add_message(chan, t_sim, data, t_wall, seq)

    def _schema(self, name: str, data: bytes, encoding: str = topics.JSONSCHEMA_ENCODING) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name, encoding, data)
            self._schemas[name] = sid
        return sid

    def _channel(
        self,
        topic: str,
        encoding: str,
        schema_name: str,
        schema: bytes | None,
        metadata: Mapping[str, str] | None = None,
        schema_encoding: str = topics.JSONSCHEMA_ENCODING,
    ) -> int:
        sid = self._schema(schema_name, schema, schema_encoding) if schema is not None else 0
        chan = self._writer.register_channel(topic, encoding, sid, dict(metadata or {}))
        self._channels[topic] = chan
        self._seq[chan] = 0
        self._topic_of[chan] = topic
        return chan

    def _register_frame(
        self, direction: Direction, sysid: int, msg_name: str, fields: Mapping[str, Any] | None
    ) -> tuple[int, int]:
        key = (direction, sysid, msg_name)
        raw_c, dec_c = self._frame_channels.get(key, (0, 0))
        if raw_c == 0:
            raw_c = self._channel(
                topics.raw_topic(direction, sysid, msg_name), topics.RAW_ENCODING, "", None
            )
        if dec_c == 0 and fields is not None:
            name = f"mavlink.{msg_name}"
            schema = schema_bytes(name, self._json.plain(dict(fields)))
            dec_t = topics.decoded_topic(direction, sysid, msg_name)
            dec_c = self._channel(dec_t, topics.JSON_ENCODING, name, schema)
        self._frame_channels[key] = (raw_c, dec_c)
        return raw_c, dec_c

    def _datagram_channel(self, direction: Direction, sysid: int) -> int:
        topic = topics.datagram_topic(direction, sysid)
        chan = self._channels.get(topic)
        if chan is None:
            meta = {"direction": direction.value, "sysid": str(sysid),
                    "content": "one datagram per message"}  # fmt: skip
            chan = self._channel(topic, topics.RAW_ENCODING, "", None, meta)
        self._datagram_channels[(direction, sysid)] = chan
        self._decoded_channels.setdefault(chan, {})
        return chan

    def _decoded_channel(
        self, direction: Direction, sysid: int, name: str, text: bytes, schema_of=None
    ) -> int:
        topic = topics.decoded_topic(direction, sysid, name)
        chan = self._channels.get(topic)
        if chan is None:
            if schema_of is not None:
                schema = schema_of(name, text)
            else:
                schema = schema_bytes(f"mavlink.{name}", json.loads(text))
            chan = self._channel(topic, topics.JSON_ENCODING, f"mavlink.{name}", schema)
        self._decoded_channels[self._datagram_channels[(direction, sysid)]][name] = chan
        return chan

    def _maybe_flush(self) -> None:
        if self._clock() - self._last_flush_s >= self._interval_s:
            self._flush_locked()

    def _flush_locked(self) -> None:
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._last_flush_s = self._clock()

    def _flush_loop(self) -> None:
        # Covers a caller that stops writing: its open chunk still reaches the OS in time.
        while not self._stop.wait(self._interval_s / 4):
            with self._lock:
                if self._closed:
                    return
                if self._clock() - self._last_flush_s >= self._interval_s:
                    self._flush_locked()
