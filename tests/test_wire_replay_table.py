"""Replay protection: one table of hostile traffic, run through every receive path a link has.

Each case is a sequence of datagrams, sent in order on a signed link (the guard's clock moved on
by a given time before each), with what must happen to each one: how many of its frames are
delivered, and which per-sender counter moves by how much. The table is the rule; every path
(`Link.parse_datagram`, `Link.parse_batch` one datagram at a time and all at once, and
`Link.receive_batch` from a real loopback socket) must give it exactly, and leave the replay
guard with the same record (each stream's newest timestamp).

The rules the table states (docs/wire.md, "Signing and replay"):
- a frame whose timestamp is not newer than its stream's newest is delivered only if it was never
  seen and lies inside the reordering window (`reordered`); a byte-identical copy within
  `DUPLICATE_WINDOW_S` is a `duplicate`, anything else seen or older than the window `replayed`;
- a stream is (link id, sysid, compid): equal timestamps on two link ids are two streams;
- a new stream more than `NEW_STREAM_WINDOW` (60 s) behind the receiver's signing clock is
  `replayed`;
- unsigned, truncated and bad-CRC frames on a signed link are refused and counted as such;
- a validly signed frame from a system id outside the link's `accept_sysids` is refused and
  counted as `foreign` under its sender's address, never delivered as anyone's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import pytest

from mavwire.endpoint import UdpEndpoint
from mavwire.generated import mqs as mav
from mavwire.link import NEW_STREAM_WINDOW, SIGNING_EPOCH_UNIX_S, Link, PeerStats
from mavwire.signing import DUPLICATE_WINDOW_S, REORDER_WINDOW, SigningKey

KEY = SigningKey.from_passphrase("replay-table")
OTHER_KEY = SigningKey.from_passphrase("someone else")
RX_TS = 500_000_000_000  # the receiver's signing clock (10 µs units since 2015)
RUN_SYSIDS = frozenset({1, 2, 3, 250})  # the run's vehicles and its fusion center


def _frame(sysid: int, ts: int, *, link_id: int = 1, key: SigningKey | None = KEY, seq=0, x=1.0):
    """One LOCAL_POSITION_NED frame from ``sysid``, signed at timestamp ``ts`` (unless no key)."""
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
    m.seq = seq
    if key is not None:
        m.signing.secret_key = key.secret
        m.signing.sign_outgoing = True
        m.signing.link_id = link_id
        m.signing.timestamp = ts
    return mav.MAVLink_local_position_ned_message(10, x, 2.0, 3.0, 0.0, 0.0, 0.0).pack(m)


def _multi(sysid: int, ts: int, n: int = 3, **kw) -> bytes:
    return b"".join(_frame(sysid, ts + i, seq=i, x=float(i), **kw) for i in range(n))


def _bad_crc(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[12] ^= 0x40  # a payload byte: the CRC no longer matches
    return bytes(b)


@dataclass(frozen=True)
class Sent:
    """One datagram of a case: its bytes, its sender (a name: each name is its own address),
    the guard's clock step before it (s), and what must happen to it."""

    data: bytes
    delivered: int
    moved: dict[str, int] = field(default_factory=dict)  # PeerStats counter -> increase
    sender: str = "a"
    after_s: float = 0.01


T = RX_TS - 1000  # a stream's first timestamp, just behind the receiver's clock
D1 = _frame(2, T)
D1_MULTI = _multi(2, T)
LATE = DUPLICATE_WINDOW_S + 0.5  # past the duplicate window: a copy is a replay

CASES: dict[str, list[Sent]] = {
    "newest single-frame datagram re-sent at once, then later": [
        Sent(D1, 1),
        Sent(D1, 0, {"duplicate": 1}),
        Sent(D1, 0, {"duplicate": 1}),
        Sent(D1, 0, {"replayed": 1}, after_s=LATE),
    ],
    "newest multi-frame datagram re-sent": [
        Sent(D1_MULTI, 3),
        Sent(D1_MULTI, 0, {"duplicate": 3}),
        Sent(D1_MULTI, 0, {"replayed": 3}, after_s=LATE),
    ],
    "newest frame re-sent behind a newer datagram of another sender": [
        Sent(D1, 1),
        Sent(_frame(3, T), 1, sender="b"),
        Sent(D1, 0, {"duplicate": 1}),
    ],
    "older frame re-sent inside the window": [
        Sent(_frame(2, T), 1),
        Sent(_frame(2, T + 1), 1),
        Sent(_frame(2, T), 0, {"duplicate": 1}),
        Sent(_frame(2, T), 0, {"replayed": 1}, after_s=LATE),
    ],
    "older frame never seen, inside the window: reordered by the network": [
        Sent(_frame(2, T + 5), 1),
        Sent(_frame(2, T + 2), 1, {"reordered": 1}),
        Sent(_frame(2, T + 2), 0, {"duplicate": 1}),
    ],
    "older frame outside the window, seen or not": [
        Sent(_frame(2, T), 1),
        Sent(_frame(2, T + REORDER_WINDOW + 10), 1),
        Sent(_frame(2, T + 5), 0, {"replayed": 1}),
        Sent(_frame(2, T), 0, {"replayed": 1}),
    ],
    "equal timestamps on different link ids are different streams": [
        Sent(_frame(2, T, link_id=1), 1),
        Sent(_frame(2, T, link_id=2), 1),
        Sent(_frame(2, T, link_id=2), 0, {"duplicate": 1}),
    ],
    "a new stream more than 60 s behind the receiver's clock": [
        Sent(_frame(2, RX_TS - NEW_STREAM_WINDOW - 1), 0, {"replayed": 1}),
        Sent(_frame(2, RX_TS - NEW_STREAM_WINDOW + 1), 1),
    ],
    "unsigned, truncated, bad-CRC and wrongly signed frames on a signed link": [
        Sent(_frame(2, T, key=None), 0, {"unsigned": 1}),
        Sent(D1[:-4], 0, {"truncated": 1}),
        Sent(_bad_crc(D1), 0, {"bad_crc": 1}),
        Sent(_frame(2, T, key=OTHER_KEY), 0, {"bad_signature": 1}),
        Sent(D1, 1),  # the genuine frame still gets in after all of them
        Sent(_frame(2, T + 1) + _frame(2, T + 2)[:-4], 1, {"truncated": 1}),
    ],
    "a validly signed frame from a system id not in the run": [
        Sent(_frame(9, T), 0, {"foreign": 1}, sender="intruder"),
        Sent(_multi(9, T + 1), 0, {"foreign": 3}, sender="intruder"),
        Sent(_frame(2, T + 3) + _frame(9, T + 4), 1, {"foreign": 1}),
        Sent(_frame(9, T + 5), 0, {"foreign": 1}, sender="intruder"),
    ],
}

COUNTERS = [f.name for f in fields(PeerStats) if f.name not in ("datagrams", "received")]


def _moved(before: PeerStats, after: PeerStats) -> dict[str, int]:
    return {
        c: getattr(after, c) - getattr(before, c)
        for c in COUNTERS
        if getattr(after, c) != getattr(before, c)
    }


def _receiver(ep: UdpEndpoint, clock: list[float], seen: list | None = None) -> Link:
    """The signed receiver of the table; with ``seen``, its observers append ("in", bytes,
    address) for what it admitted and ("rejected", bytes, address, reasons) for what not."""
    rx = Link(
        ep,
        250,
        190,
        KEY,
        time_fn=lambda: SIGNING_EPOCH_UNIX_S + RX_TS / 100_000,
        accept_sysids=RUN_SYSIDS,
        observer=None if seen is None else (lambda d, data, a: seen.append((d, data, a))),
        on_reject=None if seen is None else (lambda *r: seen.append(("rejected", *r))),
    )
    rx._mav.guard._time = lambda: clock[0]  # duplicate or replay: by the case's clock
    return rx


def _delivered(path: str, rx: Link, sent: list[tuple[bytes, tuple]], tx: dict) -> int:
    """How many frames ``path`` delivers of these datagrams (sent in order)."""
    if path == "parse_datagram":
        return sum(len(rx.parse_datagram(d, a)) for d, a in sent)
    if path == "parse_batch":
        b = rx.parse_batch(sent)
        return len(b.table) + len(b.slow)
    assert path == "receive_batch"
    before = rx.stats().datagrams
    for d, a in sent:
        tx[a].send(d, rx.endpoint.address)
    got, deadline = 0, time.monotonic() + 5.0
    while rx.stats().datagrams < before + len(sent):
        assert time.monotonic() < deadline, "datagrams sent on loopback did not arrive"
        b = rx.receive_batch(0.05)
        got += len(b.table) + len(b.slow)
    return got


PATHS = ["parse_datagram", "parse_batch", "receive_batch"]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("case", list(CASES))
def test_each_datagram_meets_the_table(case: str, path: str) -> None:
    steps = CASES[case]
    clock = [0.0]
    names = sorted({s.sender for s in steps})
    with UdpEndpoint() as ep:
        tx = {n: UdpEndpoint() for n in names}
        try:
            addr = {n: (tx[n].address if path == "receive_batch" else ("10.0.0.1", 2000 + i))
                    for i, n in enumerate(names)}  # fmt: skip
            by_addr = {addr[n]: tx[n] for n in names}
            seen: list = []
            rx = _receiver(ep, clock, seen)
            for i, s in enumerate(steps):
                clock[0] += s.after_s
                before = rx.stats(addr[s.sender])
                seen.clear()
                got = _delivered(path, rx, [(s.data, addr[s.sender])], by_addr)
                after = rx.stats(addr[s.sender])
                where = f"{case!r}, datagram {i}, {path}"
                assert got == s.delivered, where
                assert after.received - before.received == s.delivered, where
                assert _moved(before, after) == s.moved, where
                _assert_observed(seen, s, addr[s.sender], where)
            # refused frames are never routed: only the run's senders that got in are known
            assert set(rx._peers) <= RUN_SYSIDS
        finally:
            for e in tx.values():
                e.close()


def _split(data: bytes) -> list[bytes]:
    """The MAVLink 2 frames of a datagram, by their headers' lengths (signed: 13 bytes more)."""
    out, at = [], 0
    while at + 10 <= len(data) and data[at] == 0xFD:
        end = at + 12 + data[at + 1] + (13 if data[at + 2] & 1 else 0)
        out.append(data[at:end])
        at = end
    return out


def _assert_observed(seen: list, s: Sent, addr: tuple, where: str) -> None:
    """The observers saw the datagram as the table decides it: the frames delivered as "in"
    (the datagram itself when all were), and, when any was refused, the datagram with the
    counters it moved (reordering is a delivery, not a refusal)."""
    refused = {c: n for c, n in s.moved.items() if c != "reordered"}
    ins = [e for e in seen if e[0] == "in"]
    rejected = [e for e in seen if e[0] == "rejected"]
    if s.delivered:
        ((_, kept, a),) = ins
        assert a == addr, where
        assert len(_split(kept)) == s.delivered, where
        if refused:  # the admitted frames alone, each as it came
            assert len(kept) < len(s.data) and all(f in _split(s.data) for f in _split(kept))
        else:
            assert kept == s.data, where
    else:
        assert not ins, where
    if refused:
        assert rejected == [("rejected", s.data, addr, refused)], where
    else:
        assert not rejected, where


def _run_whole(path: str, steps: list[Sent]) -> tuple:
    """The case's datagrams in one call, on one clock (a late copy is then a duplicate, not a
    replay: both are refused), to compare the batch paths' record with one at a time."""
    clock = [steps[0].after_s]
    with UdpEndpoint() as ep:
        names = sorted({s.sender for s in steps})
        tx = {n: UdpEndpoint() for n in names}
        try:
            rx = _receiver(ep, clock)
            addr = {n: tx[n].address for n in names}
            sent = [(s.data, addr[s.sender]) for s in steps]
            got = _delivered(path, rx, sent, {addr[n]: tx[n] for n in names})
            stats = {n: rx.stats(addr[n]) for n in names}
            return got, stats, dict(rx._mav.guard._newest)
        finally:
            for e in tx.values():
                e.close()


@pytest.mark.parametrize("case", list(CASES))
def test_a_case_sent_at_once_is_decided_as_one_at_a_time(case: str) -> None:
    """Every datagram of a case queued before one receive call: the batch paths decide each as
    the frame-by-frame path does (same deliveries, counters and guard record)."""
    steps = [Sent(s.data, s.delivered, s.moved, s.sender, 0.0) for s in CASES[case]]
    want = _run_whole("parse_datagram", steps)
    for path in ("parse_batch", "receive_batch"):
        assert _run_whole(path, steps) == want, path
    assert want[0] == sum(s.delivered for s in CASES[case])


def test_the_newest_frame_of_each_stream_is_what_the_guard_records() -> None:
    clock = [0.0]
    with UdpEndpoint() as ep:
        rx = _receiver(ep, clock)
        for d in (_frame(2, T), _frame(2, T + 7), _frame(2, T + 3), _frame(3, T + 1, link_id=2)):
            rx.parse_datagram(d, ("10.0.0.1", 2000))
        assert rx._mav.guard.newest((1, 2, 1)) == T + 7
        assert rx._mav.guard.newest((2, 3, 1)) == T + 1
        assert rx._mav.guard.newest((1, 9, 1)) is None


def test_an_observer_alone_sees_only_admitted_frames_on_the_frame_by_frame_path() -> None:
    """Without ``on_reject`` too, refused frames never reach the "in" observer: a datagram of
    garbage then a valid frame goes frame by frame (not clean), the garbage is dropped."""
    seen: list = []
    with UdpEndpoint() as ep:
        rx = Link(ep, 250, 190, None, observer=lambda d, data, a: seen.append((d, data)))
        good = _frame(2, T, key=None)
        rx.parse_datagram(b"\x00\x01garbage" + good, ("10.0.0.1", 2000))
        rx.parse_batch([(b"\x00\x01garbage" + good, ("10.0.0.1", 2000))])
    assert seen == [("in", good), ("in", good)]
