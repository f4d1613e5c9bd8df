"""The fusion center's batch decoders accept only what the exact decoders accept, and give
the same values: codec.decode_relative_batch and codec.decode_tick_ack_payload."""

import numpy as np
import pytest

from mavwire import codec
from mavwire.errors import WireError
from mavwire.framing import pack_frame, pack_payload, payload_of
from mavwire.generated import mqs as mav
from mavwire.signing import SigningKey

KEY = SigningKey.from_passphrase("test-batch")


def _as_received(msg: mav.MAVLink_message, sysid: int) -> mav.MAVLink_message:
    """``msg`` as a receiver decodes it from a frame of ``sysid``."""
    tx = mav.MAVLink(None, sysid, 1)
    return mav.MAVLink(None, 250, 190).decode(bytearray(pack_frame(msg, 0, sysid, 1, tx.signing)))


def _relative_cases(
    rng: np.random.Generator, orders: tuple[int, ...]
) -> list[tuple[int, mav.MAVLink_message]]:
    """(sender, MQS_RELATIVE_STATE): good ones and every way one is refused or differs."""
    out = []
    for k in range(300):
        sender = int(rng.integers(1, 256))
        nbr = int(rng.integers(1, 256))
        mask = sum(1 << o for o in orders)
        t_us = int(rng.integers(0, 10**12))
        rows = rng.normal(scale=10.0 ** rng.integers(-3, 5), size=(4, 3))
        bad = k % 10
        if bad == 1:
            rows[int(rng.integers(4)), int(rng.integers(3))] = rng.choice([np.nan, np.inf, -2e6])
        elif bad == 2:
            mask = int(rng.integers(0, 256))  # other or invalid orders
        elif bad == 3:
            nbr = rng.choice([0, sender])
        elif bad == 4:
            sender = 0
        elif bad == 5:
            t_us = 2**63 + int(rng.integers(0, 2**62))
        elif bad == 6:
            unmeasured = [o for o in range(4) if o not in orders] or [3]
            rows[unmeasured[0]] = np.nan  # an order not measured: never read
        ned = rows.tolist()
        msg = mav.MAVLink_mqs_relative_state_message(t_us, nbr, mask, *ned)
        out.append((sender, _as_received(msg, sender)))
    return out


@pytest.mark.parametrize("orders", [(0, 1, 2, 3), (0, 1, 2), (0, 2), (3,)])
def test_relative_batch_accepts_only_what_the_exact_decoder_accepts_with_its_values(orders):
    cases = _relative_cases(np.random.default_rng(len(orders)), orders)
    batch = codec.decode_relative_batch(
        [payload_of(m) for _, m in cases], [s for s, _ in cases], orders
    )
    assert batch.ok.sum() > 20 and (~batch.ok).sum() > 20
    for k, (sender, msg) in enumerate(cases):
        try:
            want = codec.decode_relative_measurement(msg)
        except WireError:
            assert not batch.ok[k]  # refused there: never accepted here
            continue
        if not batch.ok[k]:
            assert want.orders != orders  # accepted there, left to it here: other orders
            continue
        assert want.orders == orders
        assert (want.agent_id, want.neighbour_id, want.t_us) == (
            sender,
            batch.neighbour_id[k],
            batch.t_us[k],
        )
        assert np.array_equal(batch.values[k], want.values)
        assert np.array_equal(np.signbit(batch.values[k]), np.signbit(want.values))


def test_relative_batch_layout_comes_from_the_generated_class():
    cls = mav.MAVLink_mqs_relative_state_message
    dtype = codec.record_dtype(cls)
    assert dtype.itemsize == cls.unpacker.size
    assert list(dtype.names) == cls.ordered_fieldnames


def test_tick_ack_payload_decodes_as_the_message():
    for sysid, step, t_us in (
        (1, 0, 0),
        (255, 2**32 - 1, 2**63 - 1),
        (0, 3, 30),
        (4, 5, 2**64 - 1),
    ):
        msg = _as_received(mav.MAVLink_mqs_tick_ack_message(t_us, step), sysid)
        try:
            want: object = codec.decode_tick_ack(msg)
        except WireError as e:
            want = type(e)
        try:
            got: object = codec.decode_tick_ack_payload(sysid, payload_of(msg))
        except WireError as e:
            got = type(e)
        assert got == want


def test_payload_encoders_give_the_message_encoders_bytes():
    from mavwire.domain import LeaderMeasurement, RelativeMeasurement, Tick, TickAck

    rng = np.random.default_rng(8)
    for k in range(50):
        orders = ((0, 1, 2, 3), (0, 2), (1,), (0, 1, 3))[k % 4]
        values = rng.normal(scale=10.0 ** rng.integers(-3, 3), size=(len(orders), 3))
        values[0, 0] = -0.0 if k % 2 else 0.0
        t_us = int(rng.integers(0, 10**12))
        rel = RelativeMeasurement(4 + k % 5, 1 + k % 3, t_us, orders, values)
        lead = LeaderMeasurement(1 + k % 3, t_us, orders, values)
        pairs = [
            ([codec.encode_relative_payload(rel)], [codec.encode_relative_measurement(rel)]),
            (codec.encode_leader_measurement_payloads(lead), codec.encode_leader_measurement(lead)),
            (
                [codec.encode_tick_ack_payload(TickAck(3, k, t_us))],
                [codec.encode_tick_ack(TickAck(3, k, t_us))],
            ),
            (
                [codec.encode_tick_payload(Tick(k, k * 7, 7, k % 9))],
                [codec.encode_tick(Tick(k, k * 7, 7, k % 9))],
            ),
        ]
        for raws, msgs in pairs:
            assert [(r.msgid, r.crc_extra, r.payload) for r in raws] == [
                (m.id, m.crc_extra, payload_of(m)) for m in msgs
            ]


def test_payload_encoders_refuse_what_the_message_encoders_refuse():
    from mavwire.domain import RelativeMeasurement
    from mavwire.errors import EncodeError

    rel = RelativeMeasurement(4, 1, 0, (0, 1), np.array([[1.0, 2.0, 3.0], [2e4, 0.0, 0.0]]))
    for encode in (codec.encode_relative_measurement, codec.encode_relative_payload):
        with pytest.raises(EncodeError, match="exceed the limits"):
            encode(rel)


def test_a_bundle_of_relative_payloads_equals_the_per_measurement_payloads():
    from mavwire.domain import RelativeMeasurement

    rng = np.random.default_rng(9)
    for k in range(60):
        orders = ((0, 1, 2, 3), (0, 2), (1,), (0, 1, 3))[k % 4]
        ids = [int(j) for j in rng.choice(np.arange(1, 30), size=1 + k % 4, replace=False)]
        agent = 30 + k
        z = rng.normal(scale=10.0 ** rng.integers(-3, 3), size=(len(orders), len(ids), 3))
        z[0, 0, 0] = -0.0 if k % 2 else 0.0
        t_us = int(rng.integers(0, 10**12))
        got = codec.encode_relative_payloads(agent, ids, t_us, orders, z)
        want = [
            codec.encode_relative_payload(RelativeMeasurement(agent, j, t_us, orders, z[:, r]))
            for r, j in enumerate(ids)
        ]
        assert got == want


@pytest.mark.parametrize(
    "agent, ids, t_us, orders, bad",
    [
        (5, [1, 5], 0, (0, 1), None),  # measures itself
        (5, [1, 0], 0, (0, 1), None),  # not an agent id
        (5, [1, 2], -1, (0, 1), None),  # time
        (5, [1, 2], 0, (1, 0), None),  # orders not sorted
        (5, [1, 2], 0, (0, 4), None),  # order beyond jerk
        (5, [1, 2], 0, (0, 1), np.nan),
        (5, [1, 2], 0, (0, 1), 2e4),  # velocity beyond its limit
    ],
)
def test_a_bundle_refuses_what_the_per_measurement_way_refuses(agent, ids, t_us, orders, bad):
    from mavwire.domain import RelativeMeasurement

    z = np.ones((len(orders), len(ids), 3))
    if bad is not None:
        z[-1, -1, 2] = bad
    with pytest.raises(WireError) as want:
        for r, j in enumerate(ids):
            codec.encode_relative_payload(RelativeMeasurement(agent, j, t_us, orders, z[:, r]))
    with pytest.raises(WireError) as got:
        codec.encode_relative_payloads(agent, ids, t_us, orders, z)
    assert (type(got.value), str(got.value)) == (type(want.value), str(want.value))


def _leader_cases(rng: np.random.Generator, orders: tuple[int, ...]) -> list[tuple[int, list]]:
    """(sender, [LOCAL_POSITION_NED, MQS_LEADER_HIGHER_ORDER]): good pairs and every way one
    is refused or differs."""
    out = []
    for k in range(300):
        sender = int(rng.integers(1, 256))
        mask = sum(1 << o for o in orders)
        t_us = int(rng.integers(0, 10**12))
        ms = t_us // 1000
        rows = rng.normal(scale=10.0 ** rng.integers(-3, 5), size=(4, 3))
        bad = k % 10
        if bad == 1:
            rows[int(rng.integers(4)), int(rng.integers(3))] = rng.choice([np.nan, np.inf, -2e6])
        elif bad == 2:
            mask = int(rng.integers(0, 256))
        elif bad == 3:
            ms = (ms + int(rng.integers(1, 5))) % 2**32  # times disagree
        elif bad == 4:
            sender = 0
        elif bad == 5:
            t_us = 2**63 + int(rng.integers(0, 2**50))
            ms = (t_us // 1000) % 2**32
        elif bad == 6:
            unmeasured = [o for o in range(4) if o not in orders] or [3]
            rows[unmeasured[0]] = np.nan
        p, v, a, j = rows.tolist()
        lpn = mav.MAVLink_local_position_ned_message(ms, *p, *v)
        hi = mav.MAVLink_mqs_leader_higher_order_message(t_us, mask, a, j)
        out.append((sender, [_as_received(lpn, sender), _as_received(hi, sender)]))
    return out


@pytest.mark.parametrize("orders", [(0, 1, 2, 3), (0, 1), (0, 2), (1,)])
def test_leader_batch_accepts_only_what_the_exact_decoder_accepts_with_its_values(orders):
    cases = _leader_cases(np.random.default_rng(10 + len(orders)), orders)
    lpn = np.frombuffer(
        b"".join(payload_of(m[0]) for _, m in cases),
        codec.record_dtype(mav.MAVLink_local_position_ned_message),
    )
    hi = np.frombuffer(
        b"".join(payload_of(m[1]) for _, m in cases),
        codec.record_dtype(mav.MAVLink_mqs_leader_higher_order_message),
    )
    batch = codec.decode_leader_records(lpn, hi, [s for s, _ in cases], orders)
    assert batch.ok.sum() > 20 and (~batch.ok).sum() > 20
    for k, (sender, (m_lpn, m_hi)) in enumerate(cases):
        try:
            want = codec.decode_leader_measurement(m_lpn, m_hi)
        except WireError:
            assert not batch.ok[k]
            continue
        if not batch.ok[k]:
            assert want.orders != orders
            continue
        assert (want.agent_id, want.t_us, want.orders) == (sender, batch.t_us[k], orders)
        assert np.array_equal(batch.values[k], want.values)
        assert np.array_equal(np.signbit(batch.values[k]), np.signbit(want.values))


def test_a_batch_acks_only_what_the_message_decoder_accepts_for_the_step():
    """`step_kernels.take_batch` takes a vehicle's MQS_TICK_ACK of step k as acknowledged
    exactly when `codec.decode_tick_ack` accepts the frame and names step k."""
    from gcs.sitl.step_kernels import ACKED, take_batch
    from gcs.sitl.step_traffic import StepInbox
    from mavwire.link import Link

    cases = [(1, 7, 0), (2, 7, 2**63 - 1), (3, 7, 2**63), (4, 7, 2**64 - 1), (5, 6, 70)]
    cases += [(6, 7, 70), (7, 2**32 - 1, 5), (0, 7, 70), (9, 7, 70)]
    rx = Link(None, 250, 190, KEY)
    datagrams = []
    for i, step, t_us in cases:
        tx = Link(None, 1, 1, KEY)
        msg = mav.MAVLink_mqs_tick_ack_message(t_us, step)
        sign = tx._mav.signing  # sysid 0 (no agent id) is one a Link would not send as
        data = pack_payload(msg.id, msg.crc_extra, payload_of(msg), 0, i, 1, sign)
        datagrams.append((data, ("127.0.0.1", 41_000 + i)))
    batch = rx.parse_batch(datagrams)
    inbox = StepInbox({}, (0, 1))
    inbox.reserve(batch)
    n_acked = take_batch(batch.table, batch.payloads, 8, 7, inbox)[4]
    acked = inbox.scratch[ACKED, :n_acked].tolist()
    want = []
    for f in [f for d, a in datagrams for f in Link(None, 250, 190, KEY).parse_datagram(d, a)]:
        try:
            ack = codec.decode_tick_ack(f.msg)
        except WireError:
            continue
        if ack.step == 7 and ack.agent_id <= 8:
            want.append(ack.agent_id)
    assert acked == sorted(want) == [1, 2, 6]


def test_tick_records_equal_the_tick_payloads():
    from mavwire.domain import Tick

    for step, dt_us, ids in ((0, 10_000, [1, 2, 3]), (2**32 - 1, 7, [255, 0, 9])):
        rec = codec.tick_records(step, dt_us, ids)
        want = [codec.encode_tick_payload(Tick(step, step * dt_us, dt_us, i)) for i in ids]
        assert [r.tobytes() for r in rec] == [w.payload for w in want]
    for step, dt_us, ids in ((2**32, 1, [1]), (1, 0, [1]), (1, 1, [256]), (1, 1, [-1])):
        with pytest.raises(WireError):
            codec.tick_records(step, dt_us, ids)
