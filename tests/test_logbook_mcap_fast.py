"""`FastWriter` writes the very bytes mcap's own `Writer` writes for the same calls."""

from __future__ import annotations

import io

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from gcs.logbook.mcap_fast import FastWriter


def _write(
    cls: type, rng_seed: int, compression: CompressionType, chunk_size: int, batched: bool = False
) -> bytes:
    """A seeded sequence of every call a run log makes, through writer class `cls`
    (`batched`: each group of messages through `FastWriter.add_messages`)."""
    rng = np.random.default_rng(rng_seed)
    out = io.BytesIO()
    w = cls(out, chunk_size=chunk_size, compression=compression)
    w.start(profile="", library="test")
    sid = w.register_schema("s", "jsonschema", b'{"type":"object"}')
    chans = [w.register_channel(f"/t/{c}", "json", sid if c % 2 else 0) for c in range(7)]
    seqs = dict.fromkeys(chans, 0)
    t = 0
    for k in range(3000):
        if k % 400 == 17:
            w.add_metadata(f"m{k}", {"k": str(k)})
        if k % 700 == 5:
            w.add_attachment(k, t, f"a{k}", "text/plain", rng.bytes(50))
        if k % 250 == 99:
            w.flush()  # what the logbook does every wall second
        if k == 1500:  # a channel registered mid-run
            chans.append(w.register_channel("/late", "json", sid))
            seqs[chans[-1]] = 0
        t = max(0, t + int(rng.integers(-3, 10)))  # log times not always increasing
        t_pub = int(rng.integers(0, 2**63))
        group = []  # a datagram: its messages share their times
        for _ in range(int(rng.integers(1, 6))):
            c = chans[int(rng.integers(len(chans)))]
            group.append((c, seqs[c], rng.bytes(int(rng.integers(0, 300)))))
            seqs[c] += 1
        if batched:
            w.add_messages(t, t_pub, group)
        else:
            for c, seq, data in group:
                w.add_message(c, t, data, t_pub, seq)
    w.finish()
    return out.getvalue()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4,
                                         CompressionType.NONE])  # fmt: skip
@pytest.mark.parametrize("chunk_size", [1024, 256 * 1024])
def test_same_bytes_as_mcap_writer(compression, chunk_size):
    assert FastWriter(io.BytesIO()).fast  # the installed mcap is the layout the fast path knows
    stock = _write(Writer, 7, compression, chunk_size)
    assert _write(FastWriter, 7, compression, chunk_size) == stock
    assert _write(FastWriter, 7, compression, chunk_size, batched=True) == stock


def test_official_reader_reads_it_with_right_statistics():
    data = _write(FastWriter, 3, CompressionType.ZSTD, 4096)
    reader = make_reader(io.BytesIO(data))
    stats = reader.get_summary().statistics
    msgs = list(reader.iter_messages())
    assert stats.message_count == len(msgs) > 3000
    assert stats.message_start_time == min(m.log_time for _, _, m in msgs)
    assert stats.message_end_time == max(m.log_time for _, _, m in msgs)
    counts: dict[int, int] = {}
    for _, ch, _m in msgs:
        counts[ch.id] = counts.get(ch.id, 0) + 1
    assert dict(stats.channel_message_counts) == counts
    # the chunks' message indexes lead to the same messages as a scan
    scanned = [(m.channel_id, m.sequence, m.data) for _, _, m in msgs]
    seq = make_reader(io.BytesIO(data)).iter_messages(log_time_order=False)
    assert sorted(scanned) == sorted((m.channel_id, m.sequence, m.data) for _, _, m in seq)


def test_falls_back_to_the_package_path_when_unchunked():
    out = io.BytesIO()
    w = FastWriter(out, use_chunking=False)
    assert not w.fast
    w.start(profile="", library="test")
    ch = w.register_channel("/x", "json", 0)
    w.add_message(ch, 1, b"{}", 2, 0)
    w.add_messages(3, 4, [(ch, 1, b"[]"), (ch, 2, b"1")])
    w.finish()
    msgs = list(make_reader(io.BytesIO(out.getvalue())).iter_messages())
    assert [(m.data, m.log_time, m.sequence) for _, _, m in msgs] == [
        (b"{}", 1, 0),
        (b"[]", 3, 1),
        (b"1", 3, 2),
    ]
