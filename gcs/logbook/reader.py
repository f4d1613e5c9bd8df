"""Reading an mqs log: typed one-line errors, frames and JSON topics in log-time order, metadata.

Built on the official `mcap` reader (`mcap.reader.make_reader`); this module adds the checks
that turn a bad file into a `LogError` naming the file and what is wrong with it.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE, McapReader, make_reader
from mcap.stream_reader import MAGIC_SIZE

from gcs.errors import LogError
from gcs.logbook import topics
from gcs.logbook.topics import FORMAT_VERSION, Direction
from gcs.logbook.writer import IDENTITY_METADATA, LIBRARY_PREFIX

MCAP_MAGIC = b"\x89MCAP0\r\n"
READABLE_FORMAT_VERSIONS = (1, FORMAT_VERSION)
"""The log format versions this mqs reads: its own (`topics.FORMAT_VERSION`) and 1, whose
inbound topics also held the frames the link refused (2 puts those on `/link/rejected`) and
whose decoded topics held every frame (2: at most 30 Hz of sim time)."""
# What the official reader raises on a damaged file besides McapError (fuzzing found each:
# struct cuts, bad seeks, absurd lengths, unknown channel ids, zstd errors of their own class).
_DAMAGE = (Exception,)


@dataclass(frozen=True)
class LoggedFrame:
    """One raw MAVLink frame as logged (bit-exact bytes); times in ns (sim, wall)."""

    direction: Direction
    sysid: int
    msg_name: str
    raw: bytes
    t_sim_ns: int
    t_wall_ns: int
    sequence: int


@dataclass(frozen=True)
class LoggedJson:
    """One JSON message as logged, parsed; times in ns (sim, wall)."""

    topic: str
    obj: Any
    t_sim_ns: int
    t_wall_ns: int


@dataclass(frozen=True)
class LogStats:
    """The log's summary statistics, per topic; times are log (sim) times in ns."""

    message_count: int
    chunk_count: int
    channel_message_counts: dict[str, int]
    message_start_ns: int
    message_end_ns: int
    metadata_count: int
    attachment_count: int


def check_mcap_file(path: str | Path) -> Path:
    """The path, if it names a file that starts with the MCAP magic; else a `LogError`."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"log {p} does not exist")
    if p.is_dir():
        raise LogError(f"log {p} is a directory, not an MCAP file")
    size = p.stat().st_size
    if size == 0:
        raise LogError(f"log {p} is empty (0 bytes)")
    with open(p, "rb") as f:
        head = f.read(MAGIC_SIZE)
    if not MCAP_MAGIC.startswith(head) or (len(head) == MAGIC_SIZE and head != MCAP_MAGIC):
        raise LogError(f"log {p} is not an MCAP file (it does not start with the MCAP magic)")
    return p


def is_complete(f: BinaryIO, size: int) -> bool:
    """True when the file ends in a footer record and the closing magic."""
    if size < 2 * MAGIC_SIZE + FOOTER_SIZE:
        return False
    f.seek(size - MAGIC_SIZE - FOOTER_SIZE)
    tail = f.read(MAGIC_SIZE + FOOTER_SIZE)
    return tail[0] == Opcode.FOOTER and tail[-MAGIC_SIZE:] == MCAP_MAGIC


class LogReader:
    """An open mqs log. Use as a context manager (or call `close`)."""

    def __init__(self, path: str | Path) -> None:
        self.path = check_mcap_file(path)
        self._file: BinaryIO = open(self.path, "rb")  # closed in close()
        try:
            size = self._size = self.path.stat().st_size
            if not is_complete(self._file, size):
                raise LogError(
                    f"log {self.path} is truncated (no footer: the writer did not close it); "
                    f"salvage it with `mqs log recover {self.path} OUT.mcap`"
                )
            self._file.seek(0)
            # chunk CRCs checked: a damaged chunk is an error, not garbage records
            self._reader: McapReader = make_reader(self._file, validate_crcs=True)
            try:
                self.library = self._reader.get_header().library
                summary = self._reader.get_summary()
            except _DAMAGE as exc:
                raise LogError(f"log {self.path} is corrupt: {_why(exc)}") from exc
            if not self.library.startswith(LIBRARY_PREFIX):
                raise LogError(
                    f"log {self.path} was not written by mqs (its writer is "
                    f"{self.library or 'unnamed'!r}); mqs reads only its own logs"
                )
            if summary is None or summary.statistics is None:
                raise LogError(f"log {self.path} has no summary section; recover it first")
            self._summary = summary
            self._metadata = self._read_metadata()
            self.format_version = self._check_format()
        except BaseException:
            self._file.close()
            raise

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    def topics(self) -> list[str]:
        """Every topic in the log, sorted."""
        return sorted({c.topic for c in self._summary.channels.values()})

    def statistics(self) -> LogStats:
        """The summary's statistics, with channel counts by topic."""
        st = self._summary.statistics
        assert st is not None  # checked in __init__
        by_topic: dict[str, int] = {}
        for cid, n in st.channel_message_counts.items():
            if cid not in self._summary.channels:
                raise LogError(f"log {self.path} is corrupt: statistics name unknown channel {cid}")
            topic = self._summary.channels[cid].topic
            by_topic[topic] = by_topic.get(topic, 0) + n
        return LogStats(
            message_count=st.message_count,
            chunk_count=st.chunk_count,
            channel_message_counts=by_topic,
            message_start_ns=st.message_start_time,
            message_end_ns=st.message_end_time,
            metadata_count=st.metadata_count,
            attachment_count=st.attachment_count,
        )

    def _iter(self, selected: list[str] | None, ordered: bool = True):
        if selected is not None and not selected:
            return
        try:
            yield from self._reader.iter_messages(topics=selected, log_time_order=ordered)
        except _DAMAGE as exc:
            raise LogError(f"log {self.path} is corrupt: {_why(exc)}") from exc

    def frames(
        self,
        direction: Direction | None = None,
        sysids: Iterable[int] | None = None,
        msg_names: Iterable[str] | None = None,
        log_time_order: bool = True,
    ) -> Iterator[LoggedFrame]:
        """Raw frames in log-time order (file order among equal times), optionally filtered.

        `log_time_order=False` yields them in file order, which is the same order for a log
        whose sim times never decrease (as the engines write them), and is faster.
        """
        ids = None if sysids is None else set(sysids)
        names = None if msg_names is None else set(msg_names)
        selected = []
        for topic in self.topics():
            key = topics.parse_raw_topic(topic)
            if key is None:
                continue
            d, s, m = key
            if (direction is None or d == direction) and (ids is None or s in ids):
                if names is None or m in names:
                    selected.append(topic)
        keys = {t: topics.parse_raw_topic(t) for t in selected}
        for _schema, channel, msg in self._iter(selected, log_time_order):
            d, s, m = keys[channel.topic]
            yield LoggedFrame(d, s, m, msg.data, msg.log_time, msg.publish_time, msg.sequence)

    def json(self, topic_names: Iterable[str] | str) -> Iterator[LoggedJson]:
        """Parsed JSON messages of the given topics in log-time order."""
        wanted = [topic_names] if isinstance(topic_names, str) else list(topic_names)
        known = set(self.topics())
        for t in wanted:
            if t not in known:
                raise LogError(f"log {self.path} has no topic {t!r}")
        for _schema, channel, msg in self._iter(wanted):
            if channel.message_encoding != topics.JSON_ENCODING:
                raise LogError(f"topic {channel.topic!r} is not JSON ({channel.message_encoding})")
            try:
                obj = json.loads(msg.data)
            except ValueError as exc:  # bad UTF-8 or bad JSON
                raise LogError(
                    f"log {self.path} is corrupt: a {channel.topic!r} message is not JSON "
                    f"({_why(exc)})"
                ) from exc
            yield LoggedJson(channel.topic, obj, msg.log_time, msg.publish_time)

    def raw_messages(self, topic_names: Iterable[str]) -> Iterator[tuple[str, int, int, bytes]]:
        """(topic, log time ns, publish time ns, data) of the given topics in file order (the
        chunks that hold them, through the summary's chunk index, CRC-checked)."""
        for _schema, channel, msg in self._iter(list(set(topic_names)), ordered=False):
            yield channel.topic, msg.log_time, msg.publish_time, msg.data

    def metadata(self) -> dict[str, dict[str, str]]:
        """Every Metadata record by name (a later record of the same name wins)."""
        return {name: dict(m) for name, m in self._metadata.items()}

    def _read_metadata(self) -> dict[str, dict[str, str]]:
        try:
            return {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        except _DAMAGE as exc:
            raise LogError(f"log {self.path} is corrupt: {_why(exc)}") from exc

    def _check_format(self) -> int:
        """The log's format version, if this mqs reads it; else a one-line `LogError`."""
        text = self._metadata.get(IDENTITY_METADATA, {}).get("format")
        version = int(text) if text is not None and text.isdecimal() else None
        if version is None or version not in READABLE_FORMAT_VERSIONS:
            shown = (
                f"no format version (no 'format' in its {IDENTITY_METADATA!r} metadata)"
                if text is None
                else f"format version {text!r}"
            )
            readable = " or ".join(map(str, READABLE_FORMAT_VERSIONS))
            raise LogError(f"log {self.path} has {shown}; this mqs reads format version {readable}")
        return version

    def attachments(self) -> dict[str, bytes]:
        """Every attachment's data by name."""
        try:
            return {a.name: a.data for a in self._reader.iter_attachments()}
        except _DAMAGE as exc:
            raise LogError(f"log {self.path} is corrupt: {_why(exc)}") from exc


def _why(exc: BaseException) -> str:
    """One line saying what the reader tripped on."""
    text = " ".join(str(exc).split()) or "no detail"
    return text if isinstance(exc, McapError | LogError) else f"{type(exc).__name__}: {text}"


def open_log(path: str | Path) -> LogReader:
    """Open an mqs log for reading; a `LogError` says in one line why a file is not one."""
    return LogReader(path)


__all__ = [
    "LogReader",
    "LogStats",
    "LoggedFrame",
    "LoggedJson",
    "check_mcap_file",
    "open_log",
]
