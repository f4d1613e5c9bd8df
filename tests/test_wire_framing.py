"""mavwire.framing: frames byte for byte pymavlink's, parse results equal to parse_buffer's."""

import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavwire import codec
from mavwire.domain import (
    FlightMode,
    LeaderMeasurement,
    RelativeMeasurement,
    Setpoint,
    StateEstimate,
    Tick,
    TickAck,
    Truth,
    VehicleStatus,
)
from mavwire.framing import pack_frame, parse_frames, payload_of
from mavwire.generated import mqs as mav
from mavwire.signing import SigningKey

KEY = SigningKey.from_passphrase("test-framing")
T0 = 123_456_789_000  # a signing timestamp (10 µs units)


def sample_messages() -> list[mav.MAVLink_message]:
    """Every kind a run sends, plus payloads with trailing zeros, a string and an all-zero one."""
    rng = np.random.default_rng(5)
    d = rng.normal(size=(5, 3))
    msgs = codec.encode_leader_measurement(LeaderMeasurement(2, 10_000, (0, 1, 2, 3), d[:4]))
    msgs += codec.encode_setpoint(Setpoint(4, 20_000, d, yaw_rad=0.3))
    msgs += [
        codec.encode_relative_measurement(RelativeMeasurement(5, 1, 30_000, (0, 1), d[:2])),
        codec.encode_state_estimate(StateEstimate(4, 10_000, d[0], d[1], np.ones(3), np.ones(3))),
        codec.encode_truth(Truth(3, 40_000, d[:4])),
        codec.encode_tick(Tick(7, 70_000, 10_000, 3)),
        codec.encode_tick_ack(TickAck(3, 7, 70_000)),
        codec.encode_heartbeat(VehicleStatus(6, True, FlightMode.GUIDED)),
        mav.MAVLink_actuator_output_status_message(5, 0b1111, [1.0, 2.0, 3.0, 4.0] + [0.0] * 28),
        mav.MAVLink_statustext_message(4, b"hold position", 0, 0),
        mav.MAVLink_command_ack_message(400, 0, 0, 0, 0, 0),  # payload all zeros
    ]
    return msgs


def reference_mav(seq: int, sysid: int, compid: int, key: SigningKey | None) -> mav.MAVLink:
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = seq
    if key is not None:
        m.signing.secret_key = key.secret
        m.signing.sign_outgoing = True
        m.signing.link_id = 1
        m.signing.timestamp = T0
    return m


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
@pytest.mark.parametrize("seq", [0, 17, 255])
def test_frames_equal_pymavlink_pack_byte_for_byte(key, seq) -> None:
    ref = reference_mav(seq, 4, 1, key)
    ours = reference_mav(seq, 4, 1, key)
    for msg in sample_messages():
        want = msg.pack(ref)
        got = pack_frame(msg, seq, 4, 1, ours.signing)
        assert got == want, msg.get_type()
        assert ours.signing.timestamp == ref.signing.timestamp
        # the message object is left as it was: packing again gives the same payload
        assert payload_of(msg) == payload_of(msg)
        assert "_pack" not in vars(msg)


def test_a_packed_frame_decodes_to_the_same_fields() -> None:
    rx = reference_mav(0, 250, 190, KEY)
    tx = reference_mav(0, 4, 1, KEY)
    for msg in sample_messages():
        back = rx.decode(bytearray(pack_frame(msg, 3, 4, 1, tx.signing)))
        assert back.get_type() == msg.get_type()
        assert payload_of(back) == payload_of(msg)  # every field, at wire precision
        assert back.get_srcSystem() == 4 and back.get_seq() == 3


def fresh_parser(key: SigningKey | None) -> mav.MAVLink:
    p = mav.MAVLink(None, 250, 190)
    p.robust_parsing = True
    if key is not None:
        p.signing.secret_key = key.secret
        p.signing.timestamp = T0 - 10
    return p


def summary(msgs: list[mav.MAVLink_message]) -> list[tuple]:
    out = []
    for m in msgs:
        if isinstance(m, mav.MAVLink_bad_data):
            out.append(("bad", str(m.reason), bytes(m.data)))
        else:
            out.append((m.get_type(), bytes(m.get_msgbuf()), m.get_srcSystem(), m.get_seq()))
    return out


def assert_same_as_parse_buffer(data: bytes, key: SigningKey | None) -> None:
    ref, ours = fresh_parser(key), fresh_parser(key)
    want = ref.parse_buffer(data) or []
    got, cut_short = parse_frames(ours, data)
    assert summary(got) == summary(want)
    assert cut_short == (ref.buf_len() > 0)
    assert ours.signing.stream_timestamps == ref.signing.stream_timestamps


def signed_datagram(rng: random.Random, key: SigningKey | None, n: int) -> bytearray:
    tx = reference_mav(rng.randrange(256), rng.randrange(1, 255), 1, key)
    pool = sample_messages()
    data = bytearray()
    for _ in range(n):
        data += pack_frame(rng.choice(pool), tx.seq, tx.srcSystem, 1, tx.signing)
        tx.seq = (tx.seq + 1) % 256
    return data


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_parse_of_damaged_datagrams_equals_pymavlink(key) -> None:
    rng = random.Random(11)
    for trial in range(600):
        data = signed_datagram(rng, key, rng.randint(1, 4))
        damage = trial % 6
        if damage == 1:  # a flipped byte anywhere (CRC, length, magic, signature)
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        elif damage == 2:  # cut short
            data = data[: rng.randrange(1, len(data))]
        elif damage == 3:  # garbage in front or between frames
            at = rng.randrange(len(data))
            data[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif damage == 4:  # a replayed frame (same datagram twice)
            data = data + data
        elif damage == 5:  # unknown incompat flag bits
            data[2] |= 0x02
        assert_same_as_parse_buffer(bytes(data), key)
    # frames from another key: rejected the same way
    other = signed_datagram(rng, SigningKey.from_passphrase("other"), 3)
    assert_same_as_parse_buffer(bytes(other), key)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_parse_of_arbitrary_bytes_equals_pymavlink(data: bytes) -> None:
    assert_same_as_parse_buffer(data, KEY)
    assert_same_as_parse_buffer(b"\xfd" + data, None)


# --- the batch receive path: Link.parse_datagram on a clean datagram ------------------------


def _links_fed(datagrams, key, hot, exact: bool, monkeypatch) -> tuple:
    """A fresh Link's deliveries and counters after ``datagrams`` (from two addresses); with
    ``exact`` the clean-datagram pass is off (every datagram frame by frame)."""
    from mavwire import link as link_mod
    from mavwire.endpoint import UdpEndpoint

    clean = []
    scan = link_mod.fk.scan
    with monkeypatch.context() as mp:
        if exact:
            mp.setattr(link_mod.fk, "scan", lambda data, secret: None)
        else:  # count the datagrams the one pass takes
            mp.setattr(link_mod.fk, "scan", lambda d, s: clean.append(scan(d, s)) or clean[-1])
        with UdpEndpoint() as ep:
            rx = link_mod.Link(ep, 250, 190, key, time_fn=lambda: T0 / 100_000 + 1420070400)
            clock = [0.0]
            rx._mav.guard._time = lambda: clock[0]  # duplicate vs replay: by this clock
            got = []
            for k, data in enumerate(datagrams):
                clock[0] = k * 0.02  # a datagram again after 50 others is a replay
                addr = ("127.0.0.1", 1000 + k % 2)
                for f in rx.parse_datagram(data, addr, hot):
                    if isinstance(f, link_mod.HotFrame):
                        msg = link_mod.message_of(f)
                        assert f.payload == payload_of(msg)
                    else:
                        msg = f.msg
                    got.append((f.sysid, f.compid, f.addr, msg.get_type(), bytes(msg.get_msgbuf())))
                    got[-1] += (payload_of(msg), msg._signed, msg.get_seq())
            s = rx._mav.signing
            counters = (s.sig_count, s.goodsig_count, s.badsig_count, rx._mav.total_receive_errors)
            taken = sum(c is not None for c in clean)
            assert exact or taken > 120  # most datagrams are clean
            return got, rx.peer_addresses, counters, rx._mav.guard._newest, s.timestamp


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
@pytest.mark.parametrize("hot", [frozenset(), frozenset({60101, 60106, 0})], ids=["objects", "hot"])
def test_clean_datagrams_taken_in_one_pass_count_as_frame_by_frame(key, hot, monkeypatch):
    rng = random.Random(12)
    datagrams = []
    for trial in range(300):
        data = signed_datagram(rng, key, rng.randint(1, 5))
        damage = trial % 7
        if damage == 1:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        elif damage == 2:
            data = data[: rng.randrange(1, len(data))]
        elif damage == 3 and datagrams:  # a whole earlier datagram again (replay, duplicate)
            data = bytearray(datagrams[rng.randrange(len(datagrams))])
        elif damage == 4:  # a frame of another key, or unsigned, in front
            other = signed_datagram(rng, SigningKey.from_passphrase("o") if key else KEY, 1)
            data = other + data
        datagrams.append(bytes(data))
    fast = _links_fed(datagrams, key, hot, False, monkeypatch)
    exact = _links_fed(datagrams, key, hot, True, monkeypatch)
    assert len(fast[0]) > 300
    assert fast == exact
