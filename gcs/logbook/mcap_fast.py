"""`FastWriter`: mcap's `Writer`, with its per-message path done in one struct pack.

A run log is ~80 messages a step at N = 8, and mcap's pure-Python `Writer.add_message` costs
~7 µs a message (a `Message` dataclass, five `struct.pack` calls into a `BytesIO`, a seek back
to patch the record length, the statistics and the chunk's message index), most of a logged
in-process run's writer time. Here the same Message record (opcode, length, channel,
sequence, log and publish time, data) is packed with one `struct.pack` straight into the open
chunk, and the chunk's message indexes and the file's statistics are updated as the package
updates them; a chunk's message indexes are written with one pack each. Everything else
(schemas, channels, chunks and their compression, indexes, summary, footer) is the package's
own code. The file is byte for byte the one `mcap.writer.Writer` writes for the same calls
(tests/test_logbook_mcap_fast.py); should a version of the package lay out its writer
differently, the fast path switches itself off and the package's `add_message` is used.
"""

from __future__ import annotations

import struct
from typing import Any

from mcap.records import MessageIndex
from mcap.writer import Writer

_MESSAGE_OPCODE = 0x05  # mcap.opcode.Opcode.MESSAGE
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish
_MESSAGE_FIELDS = _MESSAGE.size - 9  # the record length counts the fields after opcode+length


class _Index(MessageIndex):
    """A chunk's message index for one channel, written with one pack (the same bytes)."""

    def write(self, stream: Any) -> None:
        recs = self.records
        stream._buffer.write(
            struct.pack(
                f"<BQHI{2 * len(recs)}Q",
                0x07,
                6 + 16 * len(recs),
                self.channel_id,
                16 * len(recs),
                *[v for rec in recs for v in rec],
            )  # fmt: skip
        )


class FastWriter(Writer):
    """`mcap.writer.Writer` with a fast `add_message` (same arguments, same bytes)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._stats = getattr(self, "_Writer__statistics", None)
        self._chunk = getattr(self, "_Writer__chunk_builder", None)
        self._limit = getattr(self, "_Writer__chunk_size", None)
        self._finalize = getattr(self, "_Writer__maybe_finalize_chunk", None)
        buf = getattr(getattr(self._chunk, "record_writer", None), "_buffer", None)
        self.fast = (
            self._stats is not None
            and self._chunk is not None
            and isinstance(self._limit, int)
            and callable(self._finalize)
            and all(hasattr(self._stats, a) for a in _STATS)
            and all(hasattr(self._chunk, a) for a in _CHUNK)
            and hasattr(buf, "tell")
            and hasattr(buf, "write")
        )
        if not self.fast:  # an mcap writer laid out otherwise: the package's own path
            self.add_message = super().add_message  # type: ignore[method-assign]

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        """As `Writer.add_message` (chunked): one Message record into the open chunk."""
        self.add_messages(log_time, publish_time, [(channel_id, sequence, data)])

    def add_messages(
        self, log_time: int, publish_time: int, messages: list[tuple[int, int, bytes]]
    ) -> None:
        """`add_message(channel, log_time, data, publish_time, sequence)` for each (channel,
        sequence, data) of `messages` in turn (one datagram's messages share their times)."""
        if not self.fast:
            for channel_id, sequence, data in messages:
                super().add_message(channel_id, log_time, data, publish_time, sequence)
            return
        st, cb = self._stats, self._chunk
        if st.message_count == 0:
            st.message_start_time = log_time
        elif log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.message_count += len(messages)
        counts, limit, pack = st.channel_message_counts, self._limit, _MESSAGE.pack
        buf = cb.record_writer._buffer
        for channel_id, sequence, data in messages:
            counts[channel_id] += 1
            if cb.num_messages == 0:
                cb.message_start_time = log_time
            elif log_time < cb.message_start_time:
                cb.message_start_time = log_time
            if log_time > cb.message_end_time:
                cb.message_end_time = log_time
            index = cb.message_indices.get(channel_id)
            if index is None:
                index = cb.message_indices[channel_id] = _Index(channel_id=channel_id, records=[])
            index.records.append((log_time, buf.tell()))
            cb.num_messages += 1
            buf.write(pack(_MESSAGE_OPCODE, _MESSAGE_FIELDS + len(data), channel_id, sequence,
                           log_time, publish_time))  # fmt: skip
            buf.write(data)
            if buf.tell() > limit:
                self._finalize()
                buf = cb.record_writer._buffer  # the next chunk's


_STATS = ("message_count", "message_start_time", "message_end_time", "channel_message_counts")
_CHUNK = ("num_messages", "message_start_time", "message_end_time", "message_indices")
