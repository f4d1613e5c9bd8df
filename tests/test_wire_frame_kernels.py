"""mavwire.frame_kernels: datagrams built byte for byte as pymavlink packs them, cut and checked
as its parser does, and Link's batch paths (receive_batch, pack_payloads) counting and
delivering exactly what the frame-by-frame paths do."""

import random

import numpy as np
import pytest
from test_wire_framing import KEY, T0, fresh_parser, reference_mav, sample_messages

from mavwire import frame_kernels as fk
from mavwire.endpoint import UdpEndpoint
from mavwire.framing import parse_frames, payload_of
from mavwire.generated import mqs as mav
from mavwire.link import Link
from mavwire.signing import SigningKey


def _payloads(msgs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(msgids, payloads, offsets) of ``msgs``, as ``Link.pack_payloads`` takes them."""
    pays = [payload_of(m) for m in msgs]
    offsets = np.cumsum([0] + [len(p) for p in pays]).astype(np.int64)
    ids = np.array([m._header.msgId for m in msgs], dtype=np.int64)
    return ids, np.frombuffer(b"".join(pays), dtype=np.uint8), offsets


def _packed(msgs, mv: mav.MAVLink) -> bytes:
    out = b""
    for m in msgs:
        out += m.pack(mv)
        mv.seq = (mv.seq + 1) % 256
    return out


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
@pytest.mark.parametrize("seq", [0, 250])  # 250: the sequence number wraps inside the datagram
def test_build_equals_pymavlink_pack_byte_for_byte(key, seq) -> None:
    msgs = sample_messages()
    want = _packed(msgs, reference_mav(seq, 4, 1, key))
    ids, payloads, offsets = _payloads(msgs)
    got = fk.build(payloads, offsets, ids, seq, 4, 1, key and key.secret, 1, T0)
    assert got == want


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_scan_cuts_what_the_parser_decodes(key) -> None:
    msgs = sample_messages()
    data = _packed(msgs, reference_mav(7, 9, 2, key))
    table, payloads, one_run = fk.scan(data, key and key.secret)
    assert one_run
    parsed, _ = parse_frames(fresh_parser(key), data)
    assert len(table) == len(parsed) == len(msgs)
    for row, msg in zip(table, parsed, strict=True):
        assert data[row[fk.START] : row[fk.END]] == bytes(msg.get_msgbuf())
        assert row[fk.MSGID] == msg.get_msgId() and row[fk.SEQ] == msg.get_seq()
        assert (row[fk.SYSID], row[fk.COMPID]) == (9, 2)
        assert row[fk.CRC] == msg.get_crc()
        size = type(msg).unpacker.size
        at = row[fk.PAYLOAD_AT]
        assert payloads[at : at + size].tobytes() == payload_of(msg)
    if key is not None:
        assert table[:, fk.TIMESTAMP].tolist() == list(range(T0, T0 + len(msgs)))
        assert set(table[:, fk.LINK_ID].tolist()) == {1}


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_scan_passes_only_datagrams_the_parser_takes_whole(key) -> None:
    rng = random.Random(3)
    other = SigningKey.from_passphrase("other")
    passed = 0
    for trial in range(600):
        msgs = [rng.choice(sample_messages()) for _ in range(rng.randint(1, 4))]
        data = bytearray(_packed(msgs, reference_mav(rng.randrange(256), 5, 1, key)))
        damage = trial % 5
        if damage == 1:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        elif damage == 2:
            data = data[: rng.randrange(1, len(data))]
        elif damage == 3:  # a frame of another key (or signed, without a key) in front
            data = bytearray(_packed(msgs[:1], reference_mav(0, 6, 1, other))) + data
        elif damage == 4:  # garbage in front
            data[0:0] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 5)))
        got = fk.scan(bytes(data), key and key.secret)
        parser = fresh_parser(key)
        parsed, cut_short = parse_frames(parser, bytes(data))
        whole = not cut_short and all(not isinstance(m, mav.MAVLink_bad_data) for m in parsed)
        if got is not None:
            passed += 1
            assert whole and len(got[0]) == len(parsed)
        elif damage == 0:
            pytest.fail("an undamaged datagram was not passed")
    assert passed > 120


def test_records_read_the_fields_pymavlink_decodes() -> None:
    msgs = sample_messages()
    table, payloads, _ = fk.scan(_packed(msgs, reference_mav(0, 3, 1, None)), None)
    for cls in {type(m) for m in msgs}:
        rows, recs = fk.records(table, payloads, cls)
        mine = [m for m in msgs if type(m) is cls]
        assert len(rows) == len(recs) == len(mine)
        for rec, m in zip(recs, mine, strict=True):
            for name in cls.fieldnames:
                want, got = getattr(m, name), rec[name]
                if isinstance(want, bytes):
                    assert got == want
                else:
                    np.testing.assert_array_equal(got, np.asarray(want, dtype=got.dtype))


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_pack_payloads_equals_pack_and_advances_the_same_state(key) -> None:
    msgs = sample_messages()
    with UdpEndpoint() as a, UdpEndpoint() as b:
        ref = Link(a, 4, 1, key, link_id=2)
        ours = Link(b, 4, 1, key, link_id=2)
        ours._mav.signing.timestamp = ref._mav.signing.timestamp
        for _ in range(30):  # the sequence number wraps
            assert ours.pack_payloads(*_payloads(msgs)) == ref.pack(msgs)
        assert ours._mav.seq == ref._mav.seq
        assert ours._mav.signing.timestamp == ref._mav.signing.timestamp


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_pack_rows_equals_pack_payloads_row_after_row(key) -> None:
    """One call framing a row of payloads per vehicle (the fusion center's step) gives the
    datagrams, sequence numbers and timestamps that pack_payloads gives one row at a time."""
    ids, payloads, offsets = _payloads(sample_messages())
    rng = np.random.default_rng(5)
    rows = np.tile(payloads, (7, 1))
    rows[:, ::3] = rng.integers(0, 256, rows[:, ::3].shape, dtype=np.uint8)  # rows differ
    rows[2, -9:] = 0  # trailing zeros of the last payload, stripped
    with UdpEndpoint() as a, UdpEndpoint() as b:
        one = Link(a, 250, 190, key, link_id=3)
        many = Link(b, 250, 190, key, link_id=3)
        many._mav.signing.timestamp = one._mav.signing.timestamp
        for _ in range(12):  # 84 frames a round: the sequence number wraps
            want = [one.pack_payloads(ids, row, offsets) for row in rows]
            data, ends = many.pack_rows(ids, rows, offsets)
            raw = data.tobytes()
            got = [raw[x:y] for x, y in zip([0, *ends[:-1].tolist()], ends.tolist(), strict=True)]
            assert got == want
        assert many._mav.seq == one._mav.seq
        assert many._mav.signing.timestamp == one._mav.signing.timestamp
    with pytest.raises(ValueError, match="offsets within a row"):
        fk.build_rows(rows[:, :10], offsets, ids, 0, 1, 1, None)


def _traffic(rng: random.Random, key: SigningKey | None) -> list[tuple[bytes, tuple]]:
    """Datagrams of three senders' streams over time, some damaged, replayed (a sender's newest
    datagram among them), duplicated, reordered, or from another key; each sender on its own
    address."""
    senders = {s: reference_mav(rng.randrange(256), s, 1, key) for s in (2, 5, 9)}
    other = SigningKey.from_passphrase("intruder")
    out: list[tuple[bytes, tuple]] = []
    for trial in range(700):
        s = rng.choice(sorted(senders))
        addr = ("127.0.0.1", 2000 + s)
        msgs = [rng.choice(sample_messages()) for _ in range(rng.randint(1, 5))]
        data = bytearray(_packed(msgs, senders[s]))
        damage = trial % 11
        if damage == 1:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        elif damage == 2 and out:  # an earlier datagram again: a duplicate soon, else a replay
            data = bytearray(out[rng.randrange(max(0, len(out) - 3), len(out))][0])
        elif damage == 3 and len(out) > 30:
            data = bytearray(out[rng.randrange(len(out) - 30)][0])
        elif damage == 4:
            data = bytearray(_packed(msgs[:1], reference_mav(0, s, 1, other))) + data
        elif damage == 6:  # this sender's newest datagram again (its newest timestamp re-sent)
            mine = [d for d, a in out if a == addr]
            if mine:
                data = bytearray(mine[-1])
        elif damage == 5 and out:  # swap with the previous one (the network reordered them)
            out.append((bytes(data), addr))
            out[-1], out[-2] = out[-2], out[-1]
            continue
        out.append((bytes(data), addr))
    return out


def _fed(traffic, key, batch: bool) -> tuple:
    with UdpEndpoint() as ep:
        rx = Link(ep, 250, 190, key, time_fn=lambda: T0 / 100_000 + 1420070400)
        clock = [0.0]
        rx._mav.guard._time = lambda: clock[0]  # duplicate vs replay: by this clock
        got = []
        for k, (data, addr) in enumerate(traffic):
            clock[0] = k * 0.01
            if batch:
                b = rx.parse_batch([(data, addr)])
                items = [(r[fk.SYSID], r[fk.COMPID], b.addrs[r[fk.ADDR]], r[fk.MSGID],
                          data[r[fk.START] : r[fk.END]],
                          b.payloads[r[fk.PAYLOAD_AT] :][: mav.mavlink_map[r[fk.MSGID]]
                                                          .unpacker.size].tobytes())
                         for r in b.table.tolist()]  # fmt: skip
                assert not (b.slow and len(b.table))  # one datagram: one path or the other
                for _, f in b.slow:
                    items.append((f.sysid, f.compid, f.addr, f.msg.get_msgId(),
                                  bytes(f.msg.get_msgbuf()), payload_of(f.msg)))  # fmt: skip
            else:
                items = [(f.sysid, f.compid, f.addr, f.msg.get_msgId(),
                          bytes(f.msg.get_msgbuf()), payload_of(f.msg))
                         for f in rx.parse_datagram(data, addr)]  # fmt: skip
            got.extend(items)
        s, g = rx._mav.signing, rx._mav.guard
        counters = (s.sig_count, s.goodsig_count, s.badsig_count, rx._mav.total_receive_errors)
        return got, rx.peer_addresses, counters, g._newest, g._seen, s.timestamp, rx._peers


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_receive_batch_delivers_and_counts_as_frame_by_frame(key) -> None:
    traffic = _traffic(random.Random(21), key)
    batch, exact = _fed(traffic, key, True), _fed(traffic, key, False)
    assert len(batch[0]) > 1000
    assert batch == exact
    if key is not None:
        stats = list(batch[1].values())
        for name in ("bad_signature", "replayed", "duplicate", "reordered", "bad_crc"):
            assert sum(getattr(st, name) for st in stats) > 0, name


def _fed_in_chunks(traffic, key, batch: bool) -> tuple:
    """Like _fed, the datagrams arriving 1 to 6 at a time (seeded): one parse_batch call per
    chunk, cut in one compiled call, against parse_datagram of each in turn."""
    rng = random.Random(8)
    with UdpEndpoint() as ep:
        rx = Link(ep, 250, 190, key, time_fn=lambda: T0 / 100_000 + 1420070400)
        clock = [0.0]
        rx._mav.guard._time = lambda: clock[0]
        got = []
        at = 0
        while at < len(traffic):
            chunk = traffic[at : at + rng.randint(1, 6)]
            clock[0] = at * 0.01
            at += len(chunk)
            if not batch:
                got.extend((f.sysid, f.compid, f.addr, f.msg.get_msgId(), payload_of(f.msg))
                           for d, a in chunk for f in rx.parse_datagram(d, a))  # fmt: skip
                continue
            b = rx.parse_batch(chunk)
            rows = b.table.tolist()
            items = [(r[fk.SYSID], r[fk.COMPID], b.addrs[r[fk.ADDR]], r[fk.MSGID],
                      b.payloads[r[fk.PAYLOAD_AT] :][: mav.mavlink_map[r[fk.MSGID]]
                                                      .unpacker.size].tobytes())
                     for r in rows]  # fmt: skip
            for pos, f in reversed(b.slow):  # the exact path's frames, where they arrived
                items.insert(pos, (f.sysid, f.compid, f.addr, f.msg.get_msgId(), payload_of(f.msg)))
            got.extend(items)
        s, g = rx._mav.signing, rx._mav.guard
        counters = (s.sig_count, s.goodsig_count, s.badsig_count, rx._mav.total_receive_errors)
        return got, rx.peer_addresses, counters, g._newest, g._seen, s.timestamp, rx._peers


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_several_datagrams_at_once_deliver_and_count_as_one_at_a_time(key) -> None:
    traffic = _traffic(random.Random(22), key)
    batch, exact = _fed_in_chunks(traffic, key, True), _fed_in_chunks(traffic, key, False)
    assert len(batch[0]) > 1000
    assert batch == exact


def test_receive_batch_concatenates_datagrams_in_arrival_order() -> None:
    tx = reference_mav(0, 4, 1, KEY)
    grams = [(_packed(sample_messages()[:3], tx), ("127.0.0.1", 7)) for _ in range(3)]
    junk = (b"\x00garbage", ("127.0.0.1", 8))
    with UdpEndpoint() as ep:
        rx = Link(ep, 250, 190, KEY, time_fn=lambda: T0 / 100_000 + 1420070400)
        b = rx.parse_batch([grams[0], junk, grams[1], grams[2]])
    assert len(b.table) == 9 and b.slow == []
    assert b.table[:, fk.SEQ].tolist() == list(range(9))
    assert b.addrs == [("127.0.0.1", 7)]
    rows, recs = b.records(mav.MAVLink_local_position_ned_message)
    assert len(rows) == 3 and len(set(b.table[rows, fk.PAYLOAD_AT].tolist())) == 3
    assert rx.stats(("127.0.0.1", 8)).garbage == 1
