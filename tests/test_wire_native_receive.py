"""mavwire.native_receive: `Link.receive_batch` on a real loopback socket (the compiled receive,
check and admission, then the link's booking) delivers, counts and records exactly what
`Link.parse_batch` of the same datagrams does, over hostile traffic; and it is the path the
common case takes. `Link.send_rows` (one compiled call of sendto) delivers each row's bytes
to its own address."""

import random
import time

import numpy as np
import pytest
from test_wire_frame_kernels import _traffic
from test_wire_framing import KEY, T0, reference_mav, sample_messages

from mavwire import frame_kernels as fk
from mavwire import native_receive as nr
from mavwire.endpoint import MAX_DATAGRAM, UdpEndpoint
from mavwire.errors import WireError
from mavwire.framing import payload_of
from mavwire.generated import mqs as mav
from mavwire.link import Link


def _items(batch, frame_bytes=None) -> list[tuple]:
    """(sysid, compid, sender, msgid, full payload) of every accepted frame, in arrival order."""
    items = [
        (r[fk.SYSID], r[fk.COMPID], batch.addrs[r[fk.ADDR]], r[fk.MSGID],
         batch.payloads[r[fk.PAYLOAD_AT] :][: mav.mavlink_map[r[fk.MSGID]].unpacker.size]
         .tobytes())
        for r in batch.table.tolist()
    ]  # fmt: skip
    for pos, f in reversed(batch.slow):
        items.insert(pos, (f.sysid, f.compid, f.addr, f.msg.get_msgId(), payload_of(f.msg)))
    return items


def _state(rx: Link) -> tuple:
    s, g = rx._mav.signing, rx._mav.guard
    counters = (s.sig_count, s.goodsig_count, s.badsig_count, rx._mav.total_receive_errors)
    return rx.peer_addresses, counters, g._newest, g._seen, s.timestamp, rx._peers


def _codes(monkeypatch) -> list[int]:
    """The code of every compiled receive call from now on."""
    codes: list[int] = []
    real = nr.NativeReceiver.receive

    def counted(self, wait_s=0.0):
        out = real(self, wait_s)
        codes.append(out[0])
        return out

    monkeypatch.setattr(nr.NativeReceiver, "receive", counted)
    return codes


def _arrived(rx: Link, n_datagrams: int, got: list) -> None:
    """receive_batch until the link has counted ``n_datagrams`` datagrams in all."""
    deadline = time.monotonic() + 5.0
    while rx.stats().datagrams < n_datagrams:
        assert time.monotonic() < deadline, "datagrams sent on loopback did not arrive"
        rx.wait(0.05)
        got.extend(_items(rx.receive_batch()))


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_receive_batch_on_a_socket_equals_parse_batch(key, monkeypatch) -> None:
    traffic = _traffic(random.Random(23), key)
    codes = _codes(monkeypatch)
    rng = random.Random(9)
    senders = {port: UdpEndpoint() for port in sorted({a[1] for _, a in traffic})}
    clock = [0.0]
    with UdpEndpoint() as ep, UdpEndpoint() as ep_ref:
        rx = Link(ep, 250, 190, key, time_fn=lambda: T0 / 100_000 + 1420070400)
        ref = Link(ep_ref, 250, 190, key, time_fn=lambda: T0 / 100_000 + 1420070400)
        for link in (rx, ref):
            link._mav.guard._time = lambda: clock[0]  # duplicate vs replay: by this clock
        got, want = [], []
        at = 0
        while at < len(traffic):
            chunk = traffic[at : at + rng.randint(1, 6)]
            clock[0] = at * 0.01
            at += len(chunk)
            for data, (_, port) in chunk:
                senders[port].send(data, ep.address)
            _arrived(rx, at, got)
            real = [(d, senders[port].address) for d, (_, port) in chunk]
            want.extend(_items(ref.parse_batch(real)))
        assert len(got) > 1000
        assert got == want
        assert _state(rx) == _state(ref)
    for s in senders.values():
        s.close()
    assert codes.count(nr.TAKEN) > 30 and codes.count(nr.HANDED_BACK) > 30


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_a_swarm_step_of_clean_datagrams_takes_the_compiled_path(key, monkeypatch) -> None:
    """Several senders' clean datagrams queued at once (a lockstep step): one compiled call
    takes them all, in arrival order, each sender's frames under its own address slot, and
    the observer sees every datagram."""
    codes = _codes(monkeypatch)
    seen = []
    with UdpEndpoint() as ep:
        rx = Link(
            ep, 250, 190, key, time_fn=lambda: T0 / 100_000 + 1420070400,
            observer=lambda d, data, a: seen.append((d, data, a)),
        )  # fmt: skip
        senders = {s: (UdpEndpoint(), reference_mav(0, s, 1, key)) for s in (3, 1, 2)}
        want = []
        for step in range(4):
            for s, (tx, mv) in senders.items():
                msgs = sample_messages()[: 2 + s]
                data = b"".join(m.pack(mv) for m in msgs)
                tx.send(data, ep.address)
                want += [(s, m.get_msgId(), payload_of(m)) for m in msgs]
            got = []
            _arrived(rx, 3 * (step + 1), got)
            if step == 0:  # the streams are new: the Python path takes them
                continue
            assert [(g[0], g[3], g[4]) for g in got] == want[-len(got) :]
            assert [g[2] for g in got] == [senders[g[0]][0].address for g in got]
        assert codes[-1] == nr.TAKEN and codes.count(nr.HANDED_BACK) <= 1
        assert len(seen) == 12 and all(d == "in" for d, _, _ in seen)
        for tx, _ in senders.values():
            tx.close()


@pytest.mark.parametrize("observed", [False, True], ids=["plain", "observed"])
def test_send_rows_sends_each_datagram_to_its_address(observed) -> None:
    seen = []
    observer = (lambda d, data, a: seen.append((d, data, a))) if observed else None
    with UdpEndpoint() as ep:
        tx = Link(ep, 250, 190, KEY, observer=observer)
        rxs = [UdpEndpoint() for _ in range(3)]
        msgs = sample_messages()
        flat = [b"".join(m.pack(reference_mav(r, 9, 1, KEY)) for m in msgs[: r + 2]) for r in
                range(3)]  # fmt: skip
        data = np.frombuffer(b"".join(flat), dtype=np.uint8)
        ends = np.cumsum([len(f) for f in flat]).astype(np.int64)
        assert tx.send_rows(data, ends, [r.address for r in rxs]) == 3
        for r, want in zip(rxs, flat, strict=True):
            assert r.wait(2.0)
            assert [d for d, _ in r.recv_all()] == [want]
            r.close()
        if observed:
            assert seen == [("out", f, r.address) for f, r in zip(flat, rxs, strict=True)]
        too_big = np.zeros(MAX_DATAGRAM + 1, dtype=np.uint8)
        with pytest.raises(WireError, match="exceeds"):
            tx.send_rows(too_big, np.array([too_big.size]), [rxs[0].address])
