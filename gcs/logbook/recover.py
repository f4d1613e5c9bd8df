"""Salvage a truncated mqs log (a fusion center killed mid-run) into a valid, summarised MCAP.

How: one pass over the records' 9-byte framing (opcode, length) finds where the last complete
record ends; the official `mcap` stream reader then parses every record before that point, each
chunk is decompressed and CRC-checked, and every schema, channel, message, metadata and
attachment found is written to a new file by the official `mcap` writer, which adds the summary
(statistics, chunk and message indexes). Messages keep their log time, publish time and
sequence, so the salvage reads exactly like the original up to its last complete chunk.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from gcs import __version__
from gcs.errors import LogError
from gcs.logbook.reader import check_mcap_file
from gcs.logbook.writer import LIBRARY_PREFIX

RECOVERED_METADATA = "mqs.recovered"
_RECORD_HEAD = struct.Struct("<BQ")
# what decompressing or checking a damaged chunk raises: the chunk is skipped, never the log
# (lz4's frame decoder raises RuntimeError)
_CHUNK_DAMAGE = (McapError, ValueError, zlib.error, EOFError, zstandard.ZstdError, RuntimeError)


@dataclass(frozen=True)
class RecoverReport:
    """What a recovery kept. `bytes_read`: bytes of the input up to its last complete record."""

    messages_kept: int
    chunks_kept: int
    bytes_read: int
    reason: str
    metadata_kept: int = 0
    attachments_kept: int = 0
    chunks_skipped: int = 0
    messages_lost: int = 0  # in the chunks skipped, as their message indexes count them


class _Limited:
    """A read-only view of a file's first `limit` bytes (what the stream reader may see)."""

    def __init__(self, f: BinaryIO, limit: int) -> None:
        self._f = f
        self._left = limit

    def read(self, n: int = -1) -> bytes:
        n = self._left if n < 0 else min(n, self._left)
        data = self._f.read(n)
        self._left -= len(data)
        return data


def _opcode_name(op: int) -> str:
    try:
        return Opcode(op).name.lower()
    except ValueError:
        return f"unknown (opcode {op:#04x})"


def _complete_prefix(f: BinaryIO, size: int) -> tuple[int, str]:
    """End offset of the last complete record, and a sentence on what follows it."""
    pos = MAGIC_SIZE
    while True:
        if pos + _RECORD_HEAD.size > size:
            if pos == size:
                return pos, "the file ends on a record boundary without a footer"
            return pos, f"the file ends inside a record header at byte {pos}"
        f.seek(pos)
        op, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
        end = pos + _RECORD_HEAD.size + length
        if end > size:
            return pos, (
                f"the file ends {size - pos} bytes into a {_opcode_name(op)} record of "
                f"{_RECORD_HEAD.size + length} bytes at byte {pos}"
            )
        if op == Opcode.FOOTER:
            if end + MAGIC_SIZE > size:  # as the reader sees it: no closing magic, truncated
                return end, f"the file ends inside its closing magic bytes at byte {end}"
            return end, "the file was complete (it has its footer)"
        pos = end


def recover(in_path: str | Path, out_path: str | Path) -> RecoverReport:
    """Write every complete record of the log `in_path` to the new valid log `out_path`.

    Raises `LogError` if `in_path` is not an mqs MCAP file, if `out_path` exists or is the
    input, or if nothing beyond the header survived (nothing to salvage).
    """
    src = check_mcap_file(in_path)
    dst = Path(out_path)
    if dst.exists():
        if dst.resolve() == src.resolve():
            raise LogError(f"recover output {dst} is the input; give a new file name")
        raise LogError(f"recover output {dst} already exists; a log is never overwritten")
    size = src.stat().st_size
    with open(src, "rb") as f:
        limit, reason = _complete_prefix(f, size)
        f.seek(0)
        records = StreamReader(_Limited(f, limit), emit_chunks=True).records
        try:
            header = next(records)
        except (EndOfFile, McapError, struct.error, StopIteration):
            raise LogError(
                f"log {src} is truncated inside its header; nothing to salvage"
            ) from None
        if not isinstance(header, Header) or not header.library.startswith(LIBRARY_PREFIX):
            library = header.library if isinstance(header, Header) else "unknown"
            raise LogError(
                f"log {src} was not written by mqs (its writer is {library or 'unnamed'!r}); "
                "mqs recovers only its own logs"
            )
        try:
            out_file = open(dst, "xb")  # closed below
        except OSError as exc:
            raise LogError(f"recover output {dst} cannot be created: {exc.strerror}") from None
        try:
            report = _copy(records, header, out_file, src, limit, reason)
        except BaseException:
            out_file.close()
            dst.unlink(missing_ok=True)
            raise
        out_file.close()
    return report


def _copy(records, header: Header, out: BinaryIO, src: Path, limit: int, reason: str):
    writer = Writer(out, compression=CompressionType.ZSTD)
    writer.start(profile=header.profile, library=f"{header.library} recovered-by mqs/{__version__}")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    messages = chunks = metadata = attachments = skipped = lost = 0
    after_skipped = False  # the message indexes that follow a skipped chunk count its loss

    def take(rec) -> None:
        nonlocal messages
        if isinstance(rec, Schema):
            if rec.id not in schema_ids:
                schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            if rec.id not in channel_ids:
                sid = schema_ids.get(rec.schema_id, 0) if rec.schema_id else 0
                channel_ids[rec.id] = writer.register_channel(
                    rec.topic, rec.message_encoding, sid, dict(rec.metadata)
                )
        elif isinstance(rec, Message):
            chan = channel_ids.get(rec.channel_id)
            if chan is not None:  # a message whose channel was lost cannot be read back
                writer.add_message(chan, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                messages += 1

    try:
        for rec in records:
            if isinstance(rec, DataEnd):
                break  # what follows is the summary, which the writer rebuilds
            if isinstance(rec, MessageIndex):
                lost += len(rec.records) if after_skipped else 0
                continue
            after_skipped = False
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except _CHUNK_DAMAGE:
                    # A damaged chunk is skipped; the chunks after it are still good.
                    skipped += 1
                    after_skipped = True
                    continue
                chunks += 1
                for r in inner:
                    take(r)
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, dict(rec.metadata))
                metadata += 1
            elif isinstance(rec, Attachment):
                writer.add_attachment(
                    rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data
                )
                attachments += 1
            else:
                take(rec)
    except EndOfFile:
        pass  # the reader reached the end of the complete records, as it should
    except (McapError, struct.error, UnicodeDecodeError) as exc:
        reason = f"{reason}; the record reader stopped early: {exc or type(exc).__name__}"
    if messages == 0 and metadata <= 1 and attachments == 0:
        raise LogError(f"log {src}: nothing to salvage, no complete chunk survived ({reason})")
    if skipped:
        reason = (
            f"{reason}; skipped {skipped} damaged chunk(s) (their CRC or compression failed), "
            f"losing {lost} message(s)"
        )
    writer.add_metadata(
        RECOVERED_METADATA,
        {
            "source": str(src),
            "messages_kept": str(messages),
            "chunks_kept": str(chunks),
            "bytes_read": str(limit),
            "chunks_skipped": str(skipped),
            "messages_lost": str(lost),
            "reason": reason,
        },
    )
    writer.finish()
    return RecoverReport(messages, chunks, limit, reason, metadata, attachments, skipped, lost)
