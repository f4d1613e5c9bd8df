"""Fuzz the wire's parser entry points: hostile bytes into `Link.parse_datagram`, hostile but
well-formed frames into `decode_inbound`, hostile field values into every `codec.decode_*`.

Each entry point takes at least 100 000 inputs from a seeded generator (fast enough for CI);
no exception may escape except the documented `WireError` family, and nothing hostile may come
out as a domain object (a setpoint, a measurement) with a non-finite or absurd value.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable

import numpy as np
import pytest

from mavwire import codec
from mavwire.domain import (
    ArmCommand,
    Attitude,
    CommandAck,
    FlightMode,
    LandCommand,
    LeaderMeasurement,
    Neighbours,
    RelativeMeasurement,
    RepositionCommand,
    SetModeCommand,
    Setpoint,
    SimSpeedup,
    StateEstimate,
    TakeoffCommand,
    Tick,
    TickAck,
    Truth,
    VehiclePose,
    VehicleStatus,
)
from mavwire.errors import DecodeError, WireError
from mavwire.frames import GeodeticOrigin
from mavwire.framing import pack_frame, payload_of
from mavwire.generated import mqs as mav
from mavwire.inbox import decode_inbound
from mavwire.link import Link
from mavwire.signing import SigningKey

pytestmark = pytest.mark.timeout(120)

N_INPUTS = 100_000
N_QUICK = 20_000  # per decoder in the quick suite (the slow one runs N_INPUTS each)
KEY = SigningKey(bytes(range(1, 33)))
ADDR = ("127.0.0.1", 40000)
ORIGIN = GeodeticOrigin(47.0, 8.0, 400.0)
POSE = VehiclePose(np.array([1.0, 2.0, 3.0]), 0.3)
SPECIAL_FLOATS = (
    math.nan,
    math.inf,
    -math.inf,
    1e30,
    -1e30,
    3.4e38,
    1e7,
    -1e6,
    0.0,
    -0.0,
    1e-45,
)
INT_RANGES = {
    "uint8_t": (0, 2**8 - 1),
    "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


class _NoTransport:
    """An endpoint that is never used: these tests hand datagrams to parse_datagram."""

    address = ("127.0.0.1", 0)

    def close(self) -> None:
        pass


def _link(key: SigningKey | None, sysid: int = 250, compid: int = 190) -> Link:
    return Link(_NoTransport(), sysid, compid, key)  # type: ignore[arg-type]


def _hostile_float(rng: np.random.Generator) -> float:
    """A float32-representable value, often special (NaN, inf, 1e30, huge, tiny)."""
    if rng.random() < 0.5:
        return SPECIAL_FLOATS[int(rng.integers(len(SPECIAL_FLOATS)))]
    v = float(rng.standard_normal()) * 10.0 ** float(rng.uniform(-3.0, 9.0))
    return float(np.float32(v))


def _hostile_int(rng: np.random.Generator, ftype: str) -> int:
    lo, hi = INT_RANGES[ftype]
    r = rng.random()
    if r < 0.3:
        return (lo, hi, 0, 1, hi - 1)[int(rng.integers(5))]
    if r < 0.6:
        return int(rng.integers(0, min(hi, 300) + 1))
    return int(rng.integers(lo, hi, endpoint=True, dtype=np.int64 if lo < 0 else np.uint64))


def _hostile_value(rng: np.random.Generator, ftype: str, length: int) -> object:
    one = (lambda: _hostile_float(rng)) if ftype == "float" else (lambda: _hostile_int(rng, ftype))
    return one() if length == 0 else [one() for _ in range(length)]


def _fields(cls: type) -> list[tuple[str, str, int]]:
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    return [(n, t, lengths[n]) for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]


def _values(msg: mav.MAVLink_message) -> dict[str, object]:
    """The constructor's arguments: a char field (decoded to str on the object) as bytes."""
    vals = {n: getattr(msg, n) for n in msg.fieldnames}
    return {n: v.encode("ascii") if isinstance(v, str) else v for n, v in vals.items()}


def _reposition() -> mav.MAVLink_message:
    """COMMAND_INT DO_REPOSITION (CHANGE_MODE) to a point near ORIGIN, 4 m above it."""
    return mav.MAVLink_command_int_message(
        4, 1, mav.MAV_FRAME_GLOBAL_INT, mav.MAV_CMD_DO_REPOSITION, 0, 0, -1.0, 1.0, 0.0, 0.0,
        470_000_300, 80_000_200, 404.0,
    )  # fmt: skip


def _valid_messages(rng: np.random.Generator) -> list[mav.MAVLink_message]:
    """One genuine, decodable message (or companion pair, flattened) of every kind mqs uses."""
    z = rng.standard_normal
    ref = z((5, 3))
    return [
        *codec.encode_leader_measurement(LeaderMeasurement(1, 120_000, (0, 1, 2, 3), z((4, 3)))),
        codec.encode_relative_measurement(RelativeMeasurement(4, 1, 120_000, (0, 1), z((2, 3)))),
        codec.encode_truth(Truth(4, 120_000, z((4, 3)))),
        codec.encode_tick(Tick(12, 120_000, 10_000)),
        codec.encode_tick_ack(TickAck(4, 12, 120_000)),
        codec.encode_state_estimate(StateEstimate(4, 120_000, z(3), z(3), [0.1] * 3, [0.2] * 3)),
        *codec.encode_setpoint(Setpoint(4, 120_000, ref, 0.5, 0.1)),
        codec.encode_heartbeat(VehicleStatus(4, True, FlightMode.GUIDED)),
        codec.encode_attitude(Attitude(4, 120_000, z(3) * 0.1, z(3))),
        codec.encode_command(ArmCommand(4, True)),
        codec.encode_command(TakeoffCommand(4, 5.0, 0.2)),
        codec.encode_command(SetModeCommand(4, FlightMode.HOLD)),
        codec.encode_command(LandCommand(4)),
        _reposition(),
        mav.MAVLink_set_mode_message(4, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4),
        codec.encode_command_ack(CommandAck(4, 250, 400, 0)),
        codec.encode_global_position(ORIGIN, 120_000, z(3), z(3), 0.4),
        codec.encode_sim_speedup(SimSpeedup(4, 0.5)),
        codec.encode_neighbours(Neighbours(6, 120_000, Neighbours.IN, (4, 7, 8))),
    ]


def _set_header(msg: mav.MAVLink_message, sysid: int, compid: int = 1) -> mav.MAVLink_message:
    msg._header = mav.MAVLink_header(msg.get_msgId(), 0, 0, 0, 0, sysid, compid)
    return msg


def _mutate(rng: np.random.Generator, base: mav.MAVLink_message) -> mav.MAVLink_message:
    """A copy of ``base`` with 0..3 fields replaced by hostile values and a random sender."""
    cls = type(base)
    vals = _values(base)
    fields = _fields(cls)
    for _ in range(int(rng.integers(0, 4))):
        name, ftype, length = fields[int(rng.integers(len(fields)))]
        if ftype == "char":
            continue
        vals[name] = _hostile_value(rng, ftype, length)
    msg = cls(**vals)
    sysid = int(rng.integers(0, 256)) if rng.random() < 0.2 else base.get_srcSystem() or 4
    return _set_header(msg, sysid)


def _assert_sane(obj: object) -> None:
    """A decoded domain object holds only finite, physically bounded values."""
    arrays: list[tuple[np.ndarray, tuple[int, ...]]] = []
    if isinstance(obj, Setpoint):
        arrays.append((obj.ref, tuple(range(5))))
    elif isinstance(obj, LeaderMeasurement | RelativeMeasurement):
        arrays.append((obj.values, obj.orders))
    elif isinstance(obj, Truth):
        arrays.append((obj.derivs, (0, 1, 2, 3)))
    elif isinstance(obj, RepositionCommand):
        arrays.append((obj.pos_m[None], (0,)))
    elif isinstance(obj, StateEstimate):
        arrays += [(obj.pos_m[None], (0,)), (obj.vel_m_s[None], (1,))]
        assert np.isfinite(obj.pos_var_m2).all() and (obj.pos_var_m2 >= 0).all()
    for a, orders in arrays:
        assert np.isfinite(a).all(), obj
        for row, o in zip(a, orders, strict=True):
            assert np.abs(row).max() <= codec.ABSURD_LIMIT[o], (obj, row)
    for name in ("yaw_rad", "yaw_rate_rad_s", "height_m"):
        v = getattr(obj, name, None)
        assert v is None or math.isfinite(v), (obj, name)


# --- Link.parse_datagram: hostile bytes -----------------------------------------------------


def _genuine_datagrams(
    rng: np.random.Generator, n: int, key: SigningKey | None = KEY, sysid: int = 4
) -> list[bytes]:
    """Datagrams a vehicle link with ``key`` would send (several frames each)."""
    tx = _link(key, sysid=sysid, compid=1)
    msgs = _valid_messages(rng)
    out = []
    for _ in range(n):
        k = int(rng.integers(1, 4))
        pick = [msgs[int(i)] for i in rng.integers(len(msgs), size=k)]
        out.append(tx.pack(pick))
    return out


def _hostile_bytes(rng: np.random.Generator, genuine: list[bytes], foreign: list[bytes]) -> bytes:
    """Random bytes, a foreign datagram (unsigned, wrongly signed, unknown sysid), or a genuine
    one cut, bit-flipped, spliced, replayed or re-prefixed."""
    g = genuine[int(rng.integers(len(genuine)))]
    r = rng.random()
    if r < 0.05:
        return foreign[int(rng.integers(len(foreign)))]
    if r < 0.15:
        return rng.bytes(int(rng.integers(0, 300)))
    if r < 0.25:  # MAVLink 2 magic then random: the parser's header path
        return b"\xfd" + rng.bytes(int(rng.integers(0, 300)))
    if r < 0.30:  # MAVLink 1 magic
        return b"\xfe" + rng.bytes(int(rng.integers(0, 300)))
    if r < 0.45:
        return g[: int(rng.integers(0, len(g)))]  # truncated
    if r < 0.65:
        b = bytearray(g)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        return bytes(b)
    if r < 0.75:  # length byte lies
        b = bytearray(g)
        b[1] = int(rng.integers(256))
        return bytes(b)
    if r < 0.85:
        h = genuine[int(rng.integers(len(genuine)))]
        return g[: int(rng.integers(len(g)))] + h  # a cut frame followed by a whole one
    if r < 0.92:
        return g  # a replay of an old genuine datagram
    return rng.bytes(int(rng.integers(1, 20))) + g  # garbage prefix


def test_parse_datagram_survives_hostile_bytes_and_accepts_only_genuine_frames():
    rng = np.random.default_rng(20261212)
    genuine = _genuine_datagrams(rng, 400)
    foreign = [
        *_genuine_datagrams(rng, 50, key=None),
        *_genuine_datagrams(rng, 50, key=SigningKey(bytes(32)), sysid=77),
    ]
    genuine_frames: set[bytes] = set()
    tx_frames = _link(None)
    for d in genuine:
        for m in tx_frames._mav.parse_buffer(d) or []:
            genuine_frames.add(bytes(m.get_msgbuf()))
    rx = _link(KEY)
    seen: set[bytes] = set()
    for _ in range(N_INPUTS):
        for f in rx.parse_datagram(_hostile_bytes(rng, genuine, foreign), ADDR):
            raw = bytes(f.msg.get_msgbuf())
            # with signing on, nothing but a genuine frame gets through, and each only once
            assert raw in genuine_frames and raw not in seen
            seen.add(raw)
    st = rx.stats()
    assert st.datagrams == N_INPUTS
    assert st.garbage and st.bad_crc and st.truncated and st.replayed and st.unsigned
    assert st.bad_signature and st.malformed
    assert st.received == len(seen) > 0


def test_parse_datagram_unsigned_survives_hostile_bytes():
    rng = np.random.default_rng(7)
    genuine = _genuine_datagrams(rng, 200, key=None)
    foreign = _genuine_datagrams(rng, 50, key=KEY, sysid=200)
    rx = _link(None)
    for _ in range(N_INPUTS // 2):
        frames = rx.parse_datagram(_hostile_bytes(rng, genuine, foreign), ADDR)
        decode_inbound(frames, own_id=4, pose=POSE, origin=ORIGIN)
    assert rx.stats().datagrams == N_INPUTS // 2


# --- decode_inbound: well-formed frames with hostile values ---------------------------------


def test_decode_inbound_on_hostile_well_formed_frames():
    """Frames with valid CRC and signature but hostile contents: every one is decoded,
    rejected with a WireError, or left unhandled; none escapes and none decodes to nonsense."""
    rng = np.random.default_rng(99)
    bases = _valid_messages(rng)
    # unsigned: the signature path is the parse_datagram tests' subject, the contents are this one's
    tx = _link(None, sysid=4, compid=1)
    rx = _link(None)
    n_rejected = n_items = 0
    done = 0
    while done < N_INPUTS:
        k = int(rng.integers(1, 5))
        msgs = [_mutate(rng, bases[int(i)]) for i in rng.integers(len(bases), size=k)]
        # the sender's sysid travels in the header the link writes: vary the link
        tx._mav.srcSystem = msgs[0].get_srcSystem() or 4
        try:
            data = tx.pack(msgs)
        except Exception:  # pymavlink refuses to pack some values (e.g. struct range)
            continue
        frames = rx.parse_datagram(data, ADDR)
        out = decode_inbound(frames, own_id=4, pose=POSE, origin=ORIGIN)
        for _, obj in out.items:
            _assert_sane(obj)
        for _, err in out.rejected:
            assert isinstance(err, WireError)
        assert len(out.items) + len(out.rejected) + len(out.unhandled) <= len(frames)
        n_rejected += len(out.rejected)
        n_items += len(out.items)
        done += k
    assert n_rejected > 1000 and n_items > 1000


# --- every codec.decode_*: hostile field values ---------------------------------------------


def _decoders() -> dict[str, tuple[Callable[..., object], list[str]]]:
    """decoder name -> (call on the mutated message(s), the message types it takes)."""
    return {
        "decode_leader_measurement": (
            codec.decode_leader_measurement,
            ["LOCAL_POSITION_NED", "MQS_LEADER_HIGHER_ORDER"],
        ),
        "decode_relative_measurement": (codec.decode_relative_measurement, ["MQS_RELATIVE_STATE"]),
        "decode_truth": (codec.decode_truth, ["MQS_TRUTH"]),
        "decode_tick": (codec.decode_tick, ["MQS_TICK"]),
        "decode_tick_ack": (codec.decode_tick_ack, ["MQS_TICK_ACK"]),
        "decode_state_estimate": (lambda m: codec.decode_state_estimate(m, 4), ["ODOMETRY"]),
        "decode_setpoint": (
            lambda m, h: codec.decode_setpoint(m, h, POSE),
            ["SET_POSITION_TARGET_LOCAL_NED", "MQS_SETPOINT_HIGHER_ORDER"],
        ),
        "decode_heartbeat": (codec.decode_heartbeat, ["HEARTBEAT"]),
        "decode_attitude": (codec.decode_attitude, ["ATTITUDE"]),
        "decode_command": (codec.decode_command, ["COMMAND_LONG"]),
        "decode_command_int": (lambda m: codec.decode_command_int(m, ORIGIN), ["COMMAND_INT"]),
        "decode_command_ack": (codec.decode_command_ack, ["COMMAND_ACK"]),
        "decode_set_mode": (codec.decode_set_mode, ["SET_MODE"]),
        "decode_sim_speedup": (codec.decode_sim_speedup, ["PARAM_SET"]),
        "decode_neighbours": (codec.decode_neighbours, ["MQS_NEIGHBOURS"]),
        "decode_global_position": (
            lambda m: codec.decode_global_position(m, ORIGIN),
            ["GLOBAL_POSITION_INT"],
        ),
        "decode_relative_batch": (_relative_batch, ["MQS_RELATIVE_STATE"]),
        "decode_tick_ack_payload": (_tick_ack_payload, ["MQS_TICK_ACK"]),
        "decode_relative_records": (_relative_batch, ["MQS_RELATIVE_STATE"]),
        "decode_leader_records": (
            _leader_records,
            ["LOCAL_POSITION_NED", "MQS_LEADER_HIGHER_ORDER"],
        ),
    }


class _Unpackable(WireError):
    """Values pymavlink cannot pack (counted as refused): they never reach a receiver."""


def _on_the_wire(msg: mav.MAVLink_message) -> mav.MAVLink_message:
    """``msg`` as a receiver decodes it (float32 fields rounded, the header's sysid)."""
    try:
        frame = pack_frame(msg, 0, msg.get_srcSystem(), 1, None)
    except Exception as e:
        raise _Unpackable(str(e)) from e
    return mav.MAVLink(None, 250, 190).decode(bytearray(frame))


def _relative_batch(msg: mav.MAVLink_message) -> object:
    """The batch decoder on one frame: what it accepts, the exact decoder accepts with the
    same values; the exact decoder's result (or refusal) is the answer."""
    w = _on_the_wire(msg)
    b = codec.decode_relative_batch([payload_of(w)], [w.get_srcSystem()], (0, 1, 2, 3))
    try:
        want = codec.decode_relative_measurement(w)
    except WireError:
        assert not b.ok[0]
        raise
    if b.ok[0]:
        assert (b.neighbour_id[0], b.t_us[0]) == (want.neighbour_id, want.t_us)
        assert np.array_equal(b.values[0], want.values)
    return want


def _records(msgs: list) -> np.ndarray:
    """The full payloads of ``msgs`` (one class) as records of its generated layout."""
    dtype = codec.record_dtype(type(msgs[0]))
    return np.frombuffer(b"".join(payload_of(m) for m in msgs), dtype)


def _leader_records(lpn: mav.MAVLink_message, hi: mav.MAVLink_message) -> object:
    """The leader batch decoder on one pair (the pairing gives it one sender): what it
    accepts, the exact decoder accepts with the same values."""
    w, h = _on_the_wire(lpn), _on_the_wire(hi)
    b = codec.decode_leader_records(_records([w]), _records([h]), [w.get_srcSystem()], (0, 1))
    try:
        want = codec.decode_leader_measurement(w, h)
    except WireError:
        assert not b.ok[0] or h.get_srcSystem() != w.get_srcSystem()
        raise
    if b.ok[0]:
        assert b.t_us[0] == want.t_us and want.orders == (0, 1)
        assert np.array_equal(b.values[0], want.values)
    return want


def _tick_ack_payload(msg: mav.MAVLink_message) -> object:
    """The payload decoder gives what the message decoder gives, and refuses what it does."""
    w = _on_the_wire(msg)
    try:
        want = codec.decode_tick_ack(w)
    except WireError:
        with pytest.raises(WireError):
            codec.decode_tick_ack_payload(w.get_srcSystem(), payload_of(w))
        raise
    assert codec.decode_tick_ack_payload(w.get_srcSystem(), payload_of(w)) == want
    return want


def test_every_codec_decoder_is_fuzzed():
    public = {n for n in dir(codec) if n.startswith("decode_")}
    assert public == set(_decoders())


class _InPlace:
    """Hostile values written into a reused message and undone afterwards: the fuzz loop's
    cost is then the decoder's, not message construction's."""

    def __init__(self, base: mav.MAVLink_message) -> None:
        self.msg = base
        self.fields = [f for f in _fields(type(base)) if f[1] != "char"]
        self.header = base._header
        self.saved: list[tuple[str, object]] = []

    def poison(self, rng: np.random.Generator) -> mav.MAVLink_message:
        for _ in range(int(rng.integers(0, 4))):
            name, ftype, length = self.fields[int(rng.integers(len(self.fields)))]
            self.saved.append((name, getattr(self.msg, name)))
            setattr(self.msg, name, _hostile_value(rng, ftype, length))
        if rng.random() < 0.2:
            _set_header(self.msg, int(rng.integers(0, 256)))
        return self.msg

    def restore(self) -> None:
        for name, value in reversed(self.saved):
            setattr(self.msg, name, value)
        self.saved.clear()
        self.msg._header = self.header


@pytest.mark.parametrize(
    "n_inputs", [N_QUICK, pytest.param(N_INPUTS, marks=pytest.mark.slow, id="100k")]
)
@pytest.mark.parametrize("name", sorted(_decoders()))
def test_codec_decoder_survives_hostile_values(name, n_inputs):
    """Each decoder alone (decode_inbound above already feeds them 100 000 frames together):
    N_QUICK inputs in the quick suite, 100 000 in the slow one."""
    fn, types = _decoders()[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    by_type: dict[str, list[_InPlace]] = {}
    for m in _valid_messages(rng):
        by_type.setdefault(m.get_type(), []).append(_InPlace(_set_header(m, 4)))
    ok = refused = 0
    for _ in range(n_inputs):
        slots = [by_type[t][int(rng.integers(len(by_type[t])))] for t in types]
        msgs = [s.poison(rng) for s in slots]
        try:
            obj = fn(*msgs)
        except WireError:
            refused += 1
            continue
        else:
            ok += 1
            _assert_sane(obj)
        finally:
            for s in slots:
                s.restore()
    assert ok > 0 and refused > 0, (ok, refused)


# --- NaN and 1e30 in the fields a setpoint or measurement uses: refused ---------------------


def _signed_round_trip(msgs: list[mav.MAVLink_message]) -> list[mav.MAVLink_message]:
    tx, rx = _link(KEY, sysid=4, compid=1), _link(KEY)
    return [f.msg for f in rx.parse_datagram(tx.pack(msgs), ADDR)]


USED_FIELDS = {
    # (genuine messages, index of the frame to poison, poisoned field, decoder)
    "setpoint": (
        lambda: codec.encode_setpoint(Setpoint(4, 10_000, np.ones((5, 3)), 0.5, 0.1)),
        {
            0: ["x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate"],
            1: ["jerk_ned", "snap_ned"],
        },
        lambda m: codec.decode_setpoint(m[0], m[1]),
    ),
    "leader": (
        lambda: codec.encode_leader_measurement(
            LeaderMeasurement(1, 10_000, (0, 1, 2, 3), np.ones((4, 3)))
        ),
        {0: ["x", "y", "z", "vx", "vy", "vz"], 1: ["acc_ned", "jerk_ned"]},
        lambda m: codec.decode_leader_measurement(m[0], m[1]),
    ),
    "relative": (
        lambda: [
            codec.encode_relative_measurement(
                RelativeMeasurement(4, 1, 10_000, (0, 1, 2, 3), np.ones((4, 3)))
            )
        ],
        {0: ["pos_ned", "vel_ned", "acc_ned", "jerk_ned"]},
        lambda m: codec.decode_relative_measurement(m[0]),
    ),
    "truth": (
        lambda: [codec.encode_truth(Truth(4, 10_000, np.ones((4, 3))))],
        {0: ["pos_ned", "vel_ned", "acc_ned", "jerk_ned"]},
        lambda m: codec.decode_truth(m[0]),
    ),
    "estimate": (
        lambda: [
            codec.encode_state_estimate(
                StateEstimate(4, 10_000, np.ones(3), np.ones(3), [0.1] * 3, [0.1] * 3)
            )
        ],
        {0: ["x", "y", "z", "vx", "vy", "vz"]},
        lambda m: codec.decode_state_estimate(m[0], 4),
    ),
}
CASES = [
    (kind, frame, field, bad)
    for kind, (_, poison, _) in USED_FIELDS.items()
    for frame, names in poison.items()
    for field in names
    for bad in (math.nan, math.inf, -math.inf, 1e30, -1e30)
]


@pytest.mark.parametrize(("kind", "frame", "field", "bad"), CASES)
def test_nan_and_absurd_values_in_used_fields_are_refused(kind, frame, field, bad):
    make, _, decode = USED_FIELDS[kind]
    msgs = make()
    assert decode(_signed_round_trip(msgs)) is not None  # the genuine frames decode
    value = getattr(msgs[frame], field)
    if isinstance(value, list):
        value = list(value)
        value[1] = bad
    else:
        value = bad
    setattr(msgs[frame], field, value)
    received = _signed_round_trip(msgs)
    assert len(received) == len(msgs)  # valid frames on the wire: the codec must refuse them
    with pytest.raises(DecodeError):
        decode(received)
