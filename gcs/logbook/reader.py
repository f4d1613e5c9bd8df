"""Reading an mqs log: typed one-line errors, frames and JSON topics in log-time order, metadata.

Built on the official `mcap` reader (`mcap.reader.make_reader`); this module adds the checks
that turn a bad file into a `LogError` naming the file and what is wrong with it.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import McapReader, make_reader
from mcap.stream_reader import MAGIC_SIZE

from gcs.errors import LogError
from gcs.logbook import topics
from gcs.logbook.topics import Direction
from gcs.logbook.writer import LIBRARY_PREFIX

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, offset_start, crc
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
    if size < 2 * MAGIC_SIZE + _FOOTER_RECORD_SIZE:
        return False
    f.seek(size - MAGIC_SIZE - _FOOTER_RECORD_SIZE)
    tail = f.read(MAGIC_SIZE + _FOOTER_RECORD_SIZE)
    return tail[0] == 0x02 and tail[-MAGIC_SIZE:] == MCAP_MAGIC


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
        """(topic, log time ns, publish time ns, data) of the given topics in file order.

        A lean reader for replay and inspect: it walks the summary's chunk index, reads and
        decompresses each chunk that holds a wanted channel (CRC-checked), and cuts its
        message records with `struct` (the official reader parses every field of every record
        through a stream object, ~5x slower). A log without chunks falls back to that reader.
        """
        wanted = set(topic_names)
        chans = {cid: c.topic for cid, c in self._summary.channels.items() if c.topic in wanted}
        if not chans:
            return
        chunks = sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        if not chunks:
            for _schema, channel, msg in self._iter(sorted(wanted), False):
                yield channel.topic, msg.log_time, msg.publish_time, msg.data
            return
        unpack_msg = _MESSAGE_HEAD.unpack_from
        for ci in chunks:
            if ci.message_index_offsets and not any(c in ci.message_index_offsets for c in chans):
                continue
            records = self._chunk_records(ci)
            for body, length in self._message_records(ci, records, chans):
                cid, _seq, log_time, pub_time = unpack_msg(records, body)
                topic = chans.get(cid)
                if topic is not None:
                    yield (
                        topic,
                        log_time,
                        pub_time,
                        records[body + _MESSAGE_HEAD.size : body + length],
                    )

    def _message_records(
        self, ci: Any, records: bytes, chans: dict[int, str]
    ) -> Iterator[tuple[int, int]]:
        """(body offset, body length) of the chunk's Message records: through its message
        indexes when it has them (only the wanted channels' records), else by scanning every
        record. A record that does not fit the chunk is a LogError."""
        unpack_head = _RECORD_HEAD.unpack_from
        end = len(records)
        at = self._indexed_offsets(ci, chans)
        if at is not None:
            for pos in at:
                body = pos + _RECORD_HEAD.size
                op, length = unpack_head(records, pos) if body <= end else (0, end)
                if op != 0x05 or length < _MESSAGE_HEAD.size or body + length > end:
                    raise LogError(
                        f"log {self.path} is corrupt: a message index of the chunk at "
                        f"byte {ci.chunk_start_offset} points at no message (byte {pos})"
                    )
                yield body, length
            return
        pos = 0
        while pos < end:
            body = pos + _RECORD_HEAD.size
            op, length = unpack_head(records, pos) if body <= end else (0, end)
            if body + length > end or (op == 0x05 and length < _MESSAGE_HEAD.size):
                raise LogError(
                    f"log {self.path} is corrupt: a record at byte {pos} of the chunk at "
                    f"byte {ci.chunk_start_offset} runs past the chunk's end"
                )
            if op == 0x05:  # Message
                yield body, length
            pos = body + length

    def _indexed_offsets(self, ci: Any, chans: dict[int, str]) -> list[int] | None:
        """Offsets in the chunk's records of the wanted channels' messages, in file order,
        from the message index records after the chunk; None if the chunk has none (then
        the caller scans every record). A log with decoded JSON has ~5 messages for every
        raw datagram replay reads: the indexes spare it scanning them."""
        offsets = ci.message_index_offsets
        if not offsets or not ci.message_index_length:
            return None
        base = ci.chunk_start_offset + ci.chunk_length
        if base + ci.message_index_length > self._size:
            raise LogError(f"log {self.path} is corrupt: a chunk's message index runs past its end")
        try:
            self._file.seek(base)
            block = self._file.read(ci.message_index_length)
            parts = []
            for cid in chans:
                off = offsets.get(cid)
                if off is None:
                    continue
                pos = off - base
                if pos < 0:
                    raise ValueError(f"message index of channel {cid} before its chunk's end")
                op, _length = _RECORD_HEAD.unpack_from(block, pos)
                chan, n_bytes = struct.unpack_from("<HI", block, pos + _RECORD_HEAD.size)
                if op != 0x07 or chan != cid or n_bytes % 16:
                    raise ValueError(f"no message index of channel {cid} at byte {off}")
                pairs = np.frombuffer(block, "<u8", n_bytes // 8, pos + _RECORD_HEAD.size + 6)
                parts.append(pairs[1::2])
        except (ValueError, struct.error, OverflowError) as exc:
            raise LogError(f"log {self.path} is corrupt: {exc}") from exc
        if not parts:
            return []
        return np.sort(np.concatenate(parts)).tolist()

    def _chunk_records(self, ci: Any) -> bytes:
        try:
            self._file.seek(ci.chunk_start_offset)
            rec = self._file.read(ci.chunk_length)
            op, _length = _RECORD_HEAD.unpack_from(rec, 0)
            if op != 0x06:
                raise ValueError(f"no chunk record at byte {ci.chunk_start_offset}")
            pos = _RECORD_HEAD.size + 24  # message start and end times, uncompressed size
            crc, clen = struct.unpack_from("<II", rec, pos)
            pos += 8
            compression = rec[pos : pos + clen].decode()
            pos += clen
            (rlen,) = struct.unpack_from("<Q", rec, pos)
            data = rec[pos + 8 : pos + 8 + rlen]
            if compression == "zstd":
                import zstandard

                data = zstandard.decompress(data, ci.uncompressed_size)
            elif compression == "lz4":
                import lz4.frame

                data = lz4.frame.decompress(data)
            elif compression:
                raise ValueError(f"unknown chunk compression {compression!r}")
            if crc and zlib.crc32(data) != crc:
                raise ValueError(f"chunk at byte {ci.chunk_start_offset} fails its CRC check")
            return data
        except (ValueError, struct.error, EOFError, UnicodeDecodeError) as exc:
            raise LogError(f"log {self.path} is corrupt: {exc}") from exc
        except Exception as exc:  # zstandard / lz4 errors have their own classes
            raise LogError(
                f"log {self.path} is corrupt: a chunk does not decompress ({exc})"
            ) from exc

    def metadata(self) -> dict[str, dict[str, str]]:
        """Every Metadata record by name (a later record of the same name wins)."""
        try:
            return {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        except _DAMAGE as exc:
            raise LogError(f"log {self.path} is corrupt: {_why(exc)}") from exc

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
