"""Truncation at random (seeded) byte offsets: recover keeps every complete chunk, exactly."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from gcs.errors import LogError
from gcs.logbook import Logbook, open_log, recover
from gcs.logbook.topics import Direction

DT_NS = 10_000_000


@pytest.fixture(scope="module")
def full_log(tmp_path_factory):
    rng = np.random.default_rng(2024)
    path = tmp_path_factory.mktemp("full") / "full.mcap"
    with Logbook(path, chunk_size=4096) as lb:
        lb.metadata("mqs.run", {"seed": "5"})
        for k in range(300):
            for s in range(1, 9):
                raw = rng.integers(0, 256, 40, dtype=np.uint8).tobytes()
                lb.frame(Direction.IN, s, "ODOMETRY", raw, {"k": k, "s": s}, k * DT_NS)
            lb.estimate(k, k * DT_NS, rng.standard_normal((3, 4, 8)), rng.random(96))
    return path


def _chunks(path):
    """(start, end offset, messages in file order) of each chunk, from the official summary."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset)
            (chunk,) = [next(StreamReader(f, skip_magic=True, emit_chunks=True).records)]
            assert isinstance(chunk, Chunk)
            msgs = [r for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message)]
            out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, msgs))
    return out


def _file_order(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [
            (c.topic, m.log_time, m.data) for _s, c, m in reader.iter_messages(log_time_order=False)
        ]


def test_truncation_at_random_offsets_keeps_every_complete_chunk(full_log, tmp_path):
    data = full_log.read_bytes()
    chunks = _chunks(full_log)
    assert len(chunks) > 30
    original = _file_order(full_log)
    rng = np.random.default_rng(99)
    first_end = chunks[0][1]
    offsets = sorted(set(rng.integers(first_end, len(data), 25).tolist()) | {first_end})
    for n, cut in enumerate(offsets):
        cut_path = tmp_path / f"cut{n}.mcap"
        cut_path.write_bytes(data[:cut])
        out = tmp_path / f"rec{n}.mcap"
        report = recover(cut_path, out)
        complete = [msgs for _start, end, msgs in chunks if end <= cut]
        expected = sum(len(m) for m in complete)
        assert report.chunks_kept == len(complete), cut
        assert report.messages_kept == expected, cut
        assert report.bytes_read <= cut
        # The salvage is the original's first `expected` messages, byte for byte, valid MCAP.
        assert _file_order(out) == original[:expected]
        with open_log(out) as log:
            stats = log.statistics()
            assert stats.message_count == expected
            assert log.metadata()["mqs.run"] == {"seed": "5"}


def test_recovering_a_complete_log_keeps_everything(full_log, tmp_path):
    report = recover(full_log, tmp_path / "copy.mcap")
    assert report.messages_kept == len(_file_order(full_log))
    assert "complete" in report.reason
    assert _file_order(tmp_path / "copy.mcap") == _file_order(full_log)


def test_a_corrupt_chunk_is_skipped_and_the_rest_kept(full_log, tmp_path):
    data = bytearray(full_log.read_bytes())
    chunks = _chunks(full_log)
    start4, end4, msgs4 = chunks[4]
    data[(start4 + end4) // 2] ^= 0xFF  # in the middle of the 5th chunk's compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "rec.mcap")
    assert report.chunks_skipped == 1 and report.chunks_kept == len(chunks) - 1
    original = _file_order(full_log)
    before = sum(len(m) for _s, _e, m in chunks[:4])
    expected = original[:before] + original[before + len(msgs4) :]
    assert _file_order(tmp_path / "rec.mcap") == expected


def test_a_flipped_byte_anywhere_in_a_chunk_never_stops_recover(full_log, tmp_path):
    """#23 item 10: a flipped byte inside a compressed chunk raised zstandard's ZstdError
    (status 1). Every flip is now a skipped chunk, counted with the messages it held."""
    data = full_log.read_bytes()
    chunks = _chunks(full_log)
    rng = np.random.default_rng(10)
    for _ in range(40):
        c = int(rng.integers(len(chunks)))
        start, end, msgs = chunks[c]
        at = int(rng.integers(start + 40, end))  # inside the chunk's compressed records
        bad = bytearray(data)
        bad[at] ^= 1 << int(rng.integers(8))
        src, out = tmp_path / "bad.mcap", tmp_path / "out.mcap"
        src.write_bytes(bytes(bad))
        out.unlink(missing_ok=True)
        report = recover(src, out)
        assert report.chunks_skipped == 1 and report.messages_lost == len(msgs), at
        assert report.messages_kept == len(_file_order(full_log)) - len(msgs)
        assert f"losing {len(msgs)} message(s)" in report.reason


def test_recover_and_inspect_agree_on_a_file_missing_its_last_byte(full_log, tmp_path):
    short = tmp_path / "short.mcap"
    short.write_bytes(full_log.read_bytes()[:-1])
    report = recover(short, tmp_path / "out.mcap")
    assert "was complete" not in report.reason and "closing magic" in report.reason
    with pytest.raises(LogError, match="is truncated"):  # inspect, replay, view say the same
        open_log(short)
