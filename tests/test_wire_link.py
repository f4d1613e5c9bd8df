"""Link over loopback UDP: bundling, signing (good, unsigned, wrong key, replayed), garbage."""

import hashlib
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavwire import codec
from mavwire.domain import FlightMode, RelativeMeasurement, Tick, VehicleStatus
from mavwire.endpoint import UdpEndpoint
from mavwire.errors import SigningKeyError, WireError
from mavwire.generated import mqs as mav
from mavwire.link import Link, signing_timestamp
from mavwire.signing import SigningKey

KEY = SigningKey.from_passphrase("test-link")
OTHER_KEY = SigningKey.from_passphrase("not-the-run-key")
NOW_S = 1_765_000_000.0  # a fixed UNIX time for the signing clock
FAR = ("127.0.0.1", 9)  # address label for datagrams parsed without a socket


@pytest.fixture
def sockets() -> Iterator[tuple[UdpEndpoint, UdpEndpoint]]:
    with UdpEndpoint() as a, UdpEndpoint() as b:
        yield a, b


def frames_of(n: int = 3) -> list[mav.MAVLink_message]:
    rel = RelativeMeasurement(4, 1, 10_000, (0, 1), np.ones((2, 3)))
    msgs = [codec.encode_heartbeat(VehicleStatus(4, True, FlightMode.GUIDED))]
    msgs += [codec.encode_relative_measurement(rel) for _ in range(n - 1)]
    return msgs


def test_one_datagram_carries_a_bundle_over_loopback(sockets) -> None:
    a, b = sockets
    tx = Link(a, 4, 1, KEY, time_fn=lambda: NOW_S)
    rx = Link(b, 250, 190, KEY, time_fn=lambda: NOW_S)
    assert tx.send(frames_of(3), b.address)
    assert rx.wait(2.0)
    got = rx.receive()
    assert [g.msg.get_type() for g in got] == ["HEARTBEAT"] + ["MQS_RELATIVE_STATE"] * 2
    assert {(g.sysid, g.compid, g.addr) for g in got} == {(4, 1, a.address)}
    s = rx.stats(a.address)
    assert (s.datagrams, s.received, s.dropped) == (1, 3, 0)
    assert rx.address_of(4) == a.address and rx.address_of(5) is None
    # reply routed by sysid
    assert rx.send([codec.encode_tick(Tick(2, 20_000, 10_000))], rx.address_of(4))
    assert tx.wait(2.0)
    (reply,) = tx.receive()
    assert codec.decode_tick(reply.msg).step == 2


def test_signed_frames_carry_the_signature_block() -> None:
    with UdpEndpoint() as a:
        signed = Link(a, 4, 1, KEY).pack(frames_of(1))
        plain = Link(a, 4, 1, None).pack(frames_of(1))
    assert signed[2] & mav.MAVLINK_IFLAG_SIGNED and not plain[2] & mav.MAVLINK_IFLAG_SIGNED
    assert len(signed) == len(plain) + mav.MAVLINK_SIGNATURE_BLOCK_LEN


def test_unsigned_and_wrongly_signed_frames_are_dropped_and_counted(sockets) -> None:
    a, b = sockets
    rx = Link(b, 250, 190, KEY, time_fn=lambda: NOW_S)
    unsigned = Link(a, 4, 1, None).pack(frames_of(3))
    forged = Link(a, 5, 1, OTHER_KEY, time_fn=lambda: NOW_S).pack(frames_of(2))
    assert rx.parse_datagram(unsigned, FAR) == []
    assert rx.parse_datagram(forged, FAR) == []
    s = rx.stats(FAR)
    assert (s.unsigned, s.bad_signature, s.received, s.dropped) == (3, 2, 0, 5)
    # MAVLink 1 frames cannot be signed: unsigned as well
    v1 = mav.MAVLink(None, 4, 1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    hb = codec.encode_heartbeat(VehicleStatus(4, False, FlightMode.HOLD)).pack(
        v1, force_mavlink1=True
    )
    assert hb[0] == mav.PROTOCOL_MARKER_V1
    assert rx.parse_datagram(hb, FAR) == []
    assert rx.stats(FAR).unsigned == 4


def test_replayed_frames_are_rejected(sockets) -> None:
    a, b = sockets
    tx = Link(a, 4, 1, KEY, time_fn=lambda: NOW_S)
    rx = Link(b, 250, 190, KEY, time_fn=lambda: NOW_S)
    first = tx.pack(frames_of(2))
    assert len(rx.parse_datagram(first, FAR)) == 2
    assert rx.parse_datagram(first, FAR) == []  # the same bytes again, at once: a duplicate
    assert rx.stats(FAR).duplicate == 2
    assert len(rx.parse_datagram(tx.pack(frames_of(1)), FAR)) == 1  # fresh frames still pass
    # a recording from two minutes ago, on a stream this receiver never saw
    old = Link(a, 6, 1, KEY, time_fn=lambda: NOW_S - 120.0).pack(frames_of(1))
    assert rx.parse_datagram(old, FAR) == []
    assert rx.stats(FAR).replayed == 1


@pytest.mark.parametrize("forged", [False, True], ids=["clean", "with-a-forgery"])
def test_each_refused_frame_is_counted_by_its_own_reason(sockets, forged) -> None:
    """A datagram mixing a duplicate, a replay (and a forgery) counts each under its reason,
    whether it takes the one-pass path (all signatures right) or frame by frame."""
    a, b = sockets
    tx = Link(a, 4, 1, KEY, time_fn=lambda: NOW_S)
    rx = Link(b, 250, 190, KEY, time_fn=lambda: NOW_S)
    clock = [0.0]
    rx._mav.guard._time = lambda: clock[0]
    replay = tx.pack(frames_of(1))
    assert len(rx.parse_datagram(replay, FAR)) == 1
    clock[0] = 5.0  # past the duplicate window: that frame again is a replay
    dup = tx.pack(frames_of(1))
    assert len(rx.parse_datagram(dup, FAR)) == 1
    fresh = tx.pack(frames_of(1))
    mixed = dup + replay + fresh
    if forged:
        mixed += Link(a, 4, 1, OTHER_KEY, time_fn=lambda: NOW_S).pack(frames_of(1))
    clock[0] = 5.5  # `dup` again within the window, `replay` again after it
    assert len(rx.parse_datagram(mixed, FAR)) == 1
    s = rx.stats(FAR)
    assert (s.duplicate, s.replayed, s.bad_signature) == (1, 1, int(forged))


def test_forged_future_timestamp_does_not_lock_out_the_genuine_sender(sockets) -> None:
    a, b = sockets
    rx = Link(b, 250, 190, KEY, time_fn=lambda: NOW_S)
    attacker = Link(a, 4, 1, OTHER_KEY, time_fn=lambda: NOW_S + 3600.0)
    assert rx.parse_datagram(attacker.pack(frames_of(1)), FAR) == []
    genuine = Link(a, 4, 1, KEY, time_fn=lambda: NOW_S)
    assert len(rx.parse_datagram(genuine.pack(frames_of(1)), FAR)) == 1


def test_no_signing_mode_accepts_unsigned_and_signed(sockets) -> None:
    a, b = sockets
    rx = Link(b, 250, 190, None)
    assert len(rx.parse_datagram(Link(a, 4, 1, None).pack(frames_of(2)), FAR)) == 2
    assert len(rx.parse_datagram(Link(a, 5, 1, KEY).pack(frames_of(1)), FAR)) == 1


def test_bad_crc_truncated_and_garbage_are_counted_and_parsing_recovers(sockets) -> None:
    a, b = sockets
    tx = Link(a, 4, 1, None)
    rx = Link(b, 250, 190, None)
    good = tx.pack(frames_of(1))
    corrupt = bytearray(good)
    corrupt[12] ^= 0xFF  # a payload byte: the CRC no longer matches
    assert rx.parse_datagram(bytes(corrupt), FAR) == []
    assert rx.stats(FAR).bad_crc == 1
    assert rx.parse_datagram(good[:-5], FAR) == []
    assert rx.stats(FAR).truncated == 1
    # leftover bytes of the cut frame must not poison the next datagram
    assert len(rx.parse_datagram(tx.pack(frames_of(1)), FAR)) == 1
    junk = bytes(range(1, 0x40))  # no 0xFD / 0xFE start byte
    got = rx.parse_datagram(junk + tx.pack(frames_of(2)), FAR)
    assert len(got) == 2 and rx.stats(FAR).garbage == 1
    assert rx.stats().received == rx.stats(FAR).received == 3


def test_random_datagrams_never_raise_and_every_byte_run_is_accounted() -> None:
    rng = np.random.default_rng(99)
    with UdpEndpoint() as a:
        rx = Link(a, 250, 190, KEY, time_fn=lambda: NOW_S)
        good = Link(a, 4, 1, KEY, time_fn=lambda: NOW_S)
        delivered = 0
        for _ in range(300):
            n = int(rng.integers(0, 400))
            data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
            if rng.random() < 0.3:  # random bytes inside a genuine datagram
                frame = bytearray(good.pack(frames_of(1)))
                k = int(rng.integers(0, len(frame)))
                frame[k] = int(rng.integers(0, 256))
                data = bytes(frame)
            delivered += len(rx.parse_datagram(data, FAR))
        s = rx.stats()
        assert s.datagrams == 300 and s.received == delivered
        assert s.dropped > 0


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_fuzzed_datagram_never_raises(data: bytes) -> None:
    with UdpEndpoint() as a:
        rx = Link(a, 250, 190, KEY, time_fn=lambda: NOW_S)
        rx.parse_datagram(data, FAR)
        rx.parse_datagram(b"\xfd" + data, FAR)
        assert rx.stats().datagrams == 2


def test_signing_keys() -> None:
    k1, k2 = SigningKey.generate(), SigningKey.generate()
    assert k1.secret != k2.secret and len(k1.secret) == 32
    assert k1.secret.hex() not in repr(k1) and k1.secret.hex() not in str(k1)
    assert k1.fingerprint == hashlib.sha256(k1.secret).hexdigest()[:16] in repr(k1)
    assert SigningKey.from_hex(k1.to_hex()) == k1
    assert SigningKey.from_passphrase("abc").secret == hashlib.sha256(b"abc").digest()
    assert SigningKey.from_env("K", {"K": k1.to_hex()}) == k1
    with pytest.raises(SigningKeyError, match="not set"):
        SigningKey.from_env("MQS_TEST_UNSET_VAR", {})
    with pytest.raises(SigningKeyError, match="64 hex"):
        SigningKey.from_hex("abcd")
    with pytest.raises(SigningKeyError, match="32 bytes"):
        SigningKey(b"short")


def test_signing_key_files(tmp_path) -> None:
    k = SigningKey.generate()
    hex_file = tmp_path / "run.key"
    k.write(hex_file)
    assert hex_file.stat().st_mode & 0o077 == 0
    assert SigningKey.from_file(hex_file) == k
    raw_file = tmp_path / "raw.key"
    raw_file.write_bytes(k.secret)
    assert SigningKey.from_file(raw_file) == k
    (tmp_path / "bad.key").write_text("nope")
    with pytest.raises(SigningKeyError, match="bad.key"):
        SigningKey.from_file(tmp_path / "bad.key")
    with pytest.raises(SigningKeyError, match="cannot read"):
        SigningKey.from_file(tmp_path / "missing.key")


def test_signing_timestamp_epoch_and_link_validation() -> None:
    assert signing_timestamp(1420070400.0) == 0
    assert signing_timestamp(1420070401.0) == 100_000  # 10 µs units
    with UdpEndpoint() as a:
        with pytest.raises(WireError, match="sysid=0"):
            Link(a, 0, 1, None)
    assert a.closed


def test_endpoint_tolerates_a_closed_peer_and_bounds_its_waits() -> None:
    with UdpEndpoint() as a:
        with UdpEndpoint() as gone:
            dead = gone.address
        a.send(b"hello", dead)  # nobody listens: no exception
        assert a.recv_all() == []
        assert not a.wait(0.01)


def test_unknown_message_ids_are_counted_not_delivered() -> None:
    with UdpEndpoint() as a:
        rx = Link(a, 250, 190, KEY, time_fn=lambda: NOW_S)
        frame = bytearray(Link(a, 4, 1, KEY, time_fn=lambda: NOW_S).pack(frames_of(1)))
        frame[7:10] = b"\xff\xff\xff"  # message id 16777215: in no dialect
        assert rx.parse_datagram(bytes(frame), FAR) == []
        assert rx.stats(FAR).unknown == 1


def test_send_to_routes_by_sysid_and_names_unknown_ones(sockets) -> None:
    a, b = sockets
    fc = Link(a, 250, 190, KEY, time_fn=lambda: NOW_S)
    v7 = Link(b, 7, 1, KEY, time_fn=lambda: NOW_S)
    with pytest.raises(WireError, match=r"sysid 7 yet; known sysids: \[\]"):
        fc.send_to(7, frames_of(1))
    v7.send(frames_of(1), a.address)
    assert fc.wait(2.0) and len(fc.receive()) == 1
    assert fc.send_to(7, [codec.encode_tick(Tick(0, 0, 10_000, 7))])
    assert v7.wait(2.0)
    (got,) = v7.receive()
    assert codec.decode_tick(got.msg).target_id == 7


def test_observer_sees_raw_datagrams_both_ways(sockets) -> None:
    a, b = sockets
    seen_tx: list[tuple[str, bytes, tuple]] = []
    seen_rx: list[tuple[str, bytes, tuple]] = []
    tx = Link(a, 4, 1, KEY, time_fn=lambda: NOW_S, observer=lambda *e: seen_tx.append(e))
    rx = Link(b, 250, 190, KEY, time_fn=lambda: NOW_S, observer=lambda *e: seen_rx.append(e))
    tx.send(frames_of(2), b.address)
    assert rx.wait(2.0)
    got = rx.receive()
    assert [(d, addr) for d, _, addr in seen_tx] == [("out", b.address)]
    assert [(d, addr) for d, _, addr in seen_rx] == [("in", a.address)]
    assert seen_tx[0][1] == seen_rx[0][1]  # the same bytes
    # each accepted frame keeps its own raw bytes, which concatenate to the datagram
    assert b"".join(bytes(g.msg.get_msgbuf()) for g in got) == seen_rx[0][1]


def test_packed_frames_take_consecutive_sequence_numbers():
    from mavwire import codec
    from mavwire.domain import Tick
    from mavwire.endpoint import UdpEndpoint
    from mavwire.link import Link

    with UdpEndpoint() as a, UdpEndpoint() as b:
        tx = Link(a, 7, 1, None)
        rx = Link(b, 9, 1, None)
        msgs = [codec.encode_tick(Tick(k, k * 10_000, 10_000)) for k in range(300)]
        frames = []
        for i in range(0, 300, 100):
            frames += rx.parse_datagram(tx.pack(msgs[i : i + 100]), ("127.0.0.1", 1))
        seqs = [f.msg.get_seq() for f in frames]
        assert seqs == [k % 256 for k in range(300)]
