"""Hostile input on a real loopback UDP port, interleaved with a genuine fusion center's
setpoints: random bytes, truncated frames, bad CRCs, unknown sysids, unsigned and wrongly
signed frames, replays of old signed frames, and NaN / 1e30 setpoints signed with the right key.
Everything hostile is dropped and counted, nothing raises, and the setpoints a vehicle would
apply are exactly the genuine ones, in order."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from mavwire import codec
from mavwire.domain import Setpoint
from mavwire.endpoint import UdpEndpoint
from mavwire.generated import mqs as mav
from mavwire.inbox import decode_inbound
from mavwire.link import Link
from mavwire.signing import SigningKey

pytestmark = pytest.mark.timeout(60)
KEY = SigningKey(bytes(range(100, 132)))
FC_SYSID, FC_COMPID = 250, 190


def _setpoint(k: int, rng: np.random.Generator) -> Setpoint:
    return Setpoint(4, k * 10_000, rng.standard_normal((5, 3)), 0.1 * k, None)


def _poisoned(sp: Setpoint, value: float) -> list[mav.MAVLink_message]:
    msgs = codec.encode_setpoint(sp)
    msgs[0].vx = value  # a well-formed frame carrying an absurd velocity
    return msgs


def test_hostile_datagrams_never_change_the_applied_setpoints():
    rng = np.random.default_rng(31)
    n_steps = 200
    genuine: list[Setpoint] = []
    applied: list[Setpoint] = []
    foreign: list[int] = []
    refused: list[str] = []
    with (
        Link(UdpEndpoint(), 4, 1, KEY) as vehicle,
        Link(UdpEndpoint(), FC_SYSID, FC_COMPID, KEY) as fc,
        Link(UdpEndpoint(), FC_SYSID, FC_COMPID, None) as unsigned,
        Link(UdpEndpoint(), FC_SYSID, FC_COMPID, SigningKey(bytes(32))) as forger,
        Link(UdpEndpoint(), 77, 1, KEY, link_id=5) as stranger,
        Link(UdpEndpoint(), FC_SYSID, FC_COMPID + 1, KEY, link_id=9) as insider,
        UdpEndpoint() as raw,
    ):
        to = vehicle.endpoint.address
        old: list[bytes] = []
        hostile = 0
        for k in range(n_steps):
            sp = _setpoint(k, rng)
            genuine.append(sp)
            data = fc.pack(codec.encode_setpoint(sp))
            kind = k % 8
            # the attacker's datagram of this step, sent just before the genuine one
            if kind == 0:
                raw.send(rng.bytes(int(rng.integers(1, 300))), to)
            elif kind == 1 and old:
                raw.send(old[-1][: int(rng.integers(1, len(data)))], to)  # truncated
            elif kind == 2 and old:
                # a damaged copy of the last genuine datagram: bad CRC or signature (a copy of
                # the current one raced ahead of it would lock it out as a replay)
                b = bytearray(old[-1])
                b[int(rng.integers(10, len(b)))] ^= 0x10
                raw.send(bytes(b), to)
            elif kind == 3:
                unsigned.send(codec.encode_setpoint(_setpoint(k, rng)), to)
            elif kind == 4:
                forger.send(codec.encode_setpoint(_setpoint(k, rng)), to)
            elif kind == 5 and old:
                raw.send(old[int(rng.integers(len(old)))], to)  # replay of an old frame
            elif kind == 6:
                stranger.send(codec.encode_setpoint(_setpoint(k, rng)), to)  # unknown sysid
            else:
                bad = (math.nan, math.inf, 1e30)[k % 3]
                insider.send(_poisoned(_setpoint(k, rng), bad), to)  # signed, absurd
            hostile += 1
            fc._send(data, to)
            old.append(data)
            deadline = time.monotonic() + 2.0
            got_genuine = False
            while not got_genuine and time.monotonic() < deadline:
                if not vehicle.wait(0.5):
                    continue
                frames = vehicle.receive()
                out = decode_inbound(frames, own_id=4)
                for f, obj in out.items:
                    if not isinstance(obj, Setpoint):
                        continue
                    if f.sysid != FC_SYSID:  # a vehicle applies the fusion center's only
                        foreign.append(f.sysid)
                        continue
                    applied.append(obj)
                    got_genuine = got_genuine or obj.t_us == sp.t_us
                refused += [str(err) for _, err in out.rejected]
        st = vehicle.stats()
    assert len(applied) == n_steps
    for a, g in zip(applied, genuine, strict=True):
        assert a.t_us == g.t_us
        np.testing.assert_array_equal(a.ref, codec.to_wire_precision(g.ref))
    # every hostile datagram was dropped and counted by the link (kinds 0-5), passed it only
    # to be ignored as another system's (6) or refused by the codec (7)
    # (counters count frames: a setpoint datagram holds two)
    per_kind = n_steps // 8
    assert st.unsigned == 2 * per_kind
    # a replay within a second of the original is counted as a network duplicate
    assert st.bad_signature >= 2 * per_kind and st.replayed + st.duplicate >= 2 * per_kind
    assert st.dropped >= 6 * per_kind
    assert st.received == 2 * (n_steps + 2 * per_kind)
    assert foreign == [77] * per_kind
    assert len(refused) == per_kind
    assert all("not finite or exceed" in r or "non-finite" in r for r in refused), refused[:3]
    assert hostile == n_steps


def test_racing_copies_of_the_current_datagram_never_inject_a_value():
    """An on-path attacker who sends a cut or damaged copy of the genuine datagram *before* it
    can make the genuine frames look replayed (signing timestamps only increase): that step's
    setpoint may be lost, or arrive without its jerk/snap companion (then jerk and snap are
    "keep current"), but every component applied is one the fusion center sent."""
    rng = np.random.default_rng(5)
    n_steps = 120
    with (
        Link(UdpEndpoint(), 4, 1, KEY) as vehicle,
        Link(UdpEndpoint(), FC_SYSID, FC_COMPID, KEY) as fc,
        UdpEndpoint() as raw,
    ):
        to = vehicle.endpoint.address
        genuine: dict[int, Setpoint] = {}
        applied: list[Setpoint] = []
        for k in range(n_steps):
            sp = _setpoint(k, rng)
            genuine[sp.t_us] = sp
            data = fc.pack(codec.encode_setpoint(sp))
            b = bytearray(data[: int(rng.integers(1, len(data) + 1))])
            if rng.random() < 0.5:
                b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
            raw.send(bytes(b), to)
            fc._send(data, to)
            if vehicle.wait(0.5):
                time.sleep(0.0005)  # both datagrams are on loopback already
                out = decode_inbound(vehicle.receive(), own_id=4)
                applied += out.of_type(Setpoint)
    assert 0 < len(applied) <= n_steps
    partial = 0
    for a in applied:
        g = genuine[a.t_us]
        want = codec.to_wire_precision(g.ref)
        np.testing.assert_array_equal(a.ref[a.ref_valid], want[a.ref_valid])
        assert a.ref_valid[:3].all()
        partial += not a.ref_valid.all()
    assert len({a.t_us for a in applied}) == len(applied)  # each step at most once
    assert partial > 0  # the race does happen: some steps lose their jerk/snap companion
