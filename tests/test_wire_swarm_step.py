"""codec.encode_swarm_step: the per-vehicle setpoint and ODOMETRY frames, in one pass."""

import numpy as np
import pytest

from mavwire import codec
from mavwire.domain import Setpoint, StateEstimate, Tick
from mavwire.errors import EncodeError, WireError
from mavwire.framing import payload_of


def per_vehicle(t_us, ids, ref, pos, vel, pvar, vvar):
    out = []
    for k, i in enumerate(ids):
        frames = codec.encode_setpoint(Setpoint(i, t_us, ref[k]))
        frames.append(
            codec.encode_state_estimate(StateEstimate(i, t_us, pos[k], vel[k], pvar[k], vvar[k]))
        )
        out.append(frames)
    return out


def test_equals_the_per_vehicle_encoders_field_for_field() -> None:
    rng = np.random.default_rng(3)
    for trial in range(20):
        n = 1 + trial % 9
        ids = list(rng.choice(np.arange(1, 250), size=n, replace=False).tolist())
        ref = rng.normal(scale=10.0 ** rng.integers(-3, 3), size=(n, 5, 3))
        ref[0, 2, 1] = 0.0  # zeros and negative zeros keep their sign bit
        ref[-1, 4, 2] = -0.0
        pos, vel = rng.normal(size=(2, n, 3)) * 50
        pvar, vvar = rng.uniform(0, 1, size=(2, n, 3))
        t_us = int(rng.integers(0, 10**9))
        want = per_vehicle(t_us, ids, ref, pos, vel, pvar, vvar)
        got = codec.encode_swarm_step(t_us, ids, ref, pos, vel, pvar, vvar)
        assert [[m.get_type() for m in f] for f in got] == [[m.get_type() for m in f] for f in want]
        for fg, fw in zip(got, want, strict=True):
            for mg, mw in zip(fg, fw, strict=True):
                assert payload_of(mg) == payload_of(mw)


@pytest.mark.parametrize("bad", [np.nan, np.inf, 2e6])
def test_refuses_what_the_per_vehicle_encoders_refuse(bad) -> None:
    ref = np.zeros((2, 5, 3))
    own = np.zeros((2, 3))
    ref[1, 0, 2] = bad
    with pytest.raises(EncodeError, match="agent 8"):
        codec.encode_swarm_step(0, [7, 8], ref, own, own, own, own)
    with pytest.raises(EncodeError, match="variances"):
        codec.encode_swarm_step(0, [7, 8], np.zeros((2, 5, 3)), own, own, own - 1.0, own)


def test_payloads_equal_the_messages_payloads_byte_for_byte() -> None:
    rng = np.random.default_rng(4)
    for trial in range(20):
        n = 1 + trial % 9
        ids = list(rng.choice(np.arange(1, 250), size=n, replace=False).tolist())
        ref = rng.normal(scale=10.0 ** rng.integers(-3, 3), size=(n, 5, 3))
        ref[0, 2, 1] = 0.0
        ref[-1, 4, 2] = -0.0
        pos, vel = rng.normal(size=(2, n, 3)) * 50
        pvar, vvar = rng.uniform(0, 1, size=(2, n, 3))
        pvar[0, 0] = 3.0e38  # rounds to float32's largest, does not overflow
        t_us = int(rng.integers(0, 10**9))
        want = codec.encode_swarm_step(t_us, ids, ref, pos, vel, pvar, vvar)
        got = codec.encode_swarm_step_payloads(t_us, ids, ref, pos, vel, pvar, vvar)
        for fg, fw in zip(got, want, strict=True):
            assert [p.msgid for p in fg] == [m.id for m in fw]
            assert [p.crc_extra for p in fg] == [m.crc_extra for m in fw]
            assert [p.payload for p in fg] == [payload_of(m) for m in fw]


def test_payloads_refuse_what_the_messages_refuse() -> None:
    ref = np.zeros((2, 5, 3))
    own = np.zeros((2, 3))
    ref[1, 0, 2] = np.nan
    with pytest.raises(EncodeError, match="agent 8"):
        codec.encode_swarm_step_payloads(0, [7, 8], ref, own, own, own, own)
    for encode in (codec.encode_swarm_step, codec.encode_swarm_step_payloads):
        with pytest.raises(WireError, match="agent id=0"):
            encode(0, [7, 0], np.zeros((2, 5, 3)), own, own, own, own)
    huge = own + 1e39  # finite, beyond float32: the message objects, whose packing refuses it
    got = codec.encode_swarm_step_payloads(0, [7, 8], np.zeros((2, 5, 3)), own, own, huge, own)
    with pytest.raises(OverflowError):
        payload_of(got[0][2])


def test_tick_payload_equals_the_message_payload() -> None:
    for tick in (Tick(0, 0, 10_000, 0), Tick(2**32 - 1, (2**32 - 1) * 7, 7, 255)):
        raw = codec.encode_tick_payload(tick)
        msg = codec.encode_tick(tick)
        assert (raw.msgid, raw.crc_extra, raw.payload) == (msg.id, msg.crc_extra, payload_of(msg))


def test_a_step_for_no_vehicle_encodes_to_nothing():
    # every vehicle lost or taken back and not yet answered: nobody to send to
    z = np.zeros
    assert codec.encode_swarm_step_payloads(0, [], z((0, 5, 3)), z((0, 3)), z((0, 3)),
                                            z((0, 3)), z((0, 3))) == []  # fmt: skip
