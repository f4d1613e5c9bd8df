"""Link faults on loopback: a seeded FaultyEndpoint's statistics match its FaultSpec, a seed
fixes every fate, delayed datagrams leave on time, and what a receiver makes of the faults
(signed duplicates applied once and reordered frames delivered, step accounting, the filter's
mask)."""

from __future__ import annotations

import argparse
import math
import struct
import time

import numpy as np
import pytest

from mavwire import codec
from mavwire.clock import StepAccounting
from mavwire.domain import Tick
from mavwire.endpoint import UdpEndpoint
from mavwire.errors import WireError
from mavwire.faults import (
    REORDER_MAX_HOLD_S,
    FaultSpec,
    FaultSpecError,
    FaultyEndpoint,
    faulty,
    link_faults_arg,
    parse_fault_spec,
)
from mavwire.link import Link
from mavwire.signing import SigningKey

pytestmark = pytest.mark.timeout(60)


class FakeClock:
    """Monotonic seconds under the test's control."""

    def __init__(self) -> None:
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s


def _numbered(k: int) -> bytes:
    return struct.pack("<I", k)


def _drain(rx: UdpEndpoint) -> list[int]:
    return [struct.unpack("<I", d)[0] for d, _ in rx.recv_all()]


def _run(spec: FaultSpec, n: int, *, clock: FakeClock | None = None) -> tuple[list[int], object]:
    """Send datagrams 0..n-1 through a FaultyEndpoint; the receiver's sequence and the stats."""
    clock = clock or FakeClock()
    got: list[int] = []
    with UdpEndpoint() as rx, FaultyEndpoint(UdpEndpoint(), spec, time_fn=clock) as tx:
        for k in range(n):
            tx.send(_numbered(k), rx.address)
            clock.t_s += 1e-3
            if k % 200 == 199:  # keep the receive buffer from overflowing
                tx.recv_all()
                time.sleep(0.002)
                got += _drain(rx)
        clock.t_s += 10.0
        tx.flush()
        time.sleep(0.01)
        got += _drain(rx)
        return got, tx.stats()


def _within(count: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


def test_seeded_run_statistics_match_the_spec():
    n = 20_000
    spec = FaultSpec(loss=0.2, duplicate=0.1, reorder=0.05, seed=11)
    got, st = _run(spec, n)
    assert st.sent == n
    assert _within(st.dropped, n, spec.loss)
    kept = n - st.dropped
    assert _within(st.duplicated, kept, spec.duplicate)
    # every copy handed to the OS arrived on loopback, none invented
    assert len(got) == st.delivered == kept + st.duplicated
    counts = np.bincount(got, minlength=n)
    assert counts.max() <= 2
    assert int((counts == 0).sum()) == st.dropped
    assert int((counts == 2).sum()) == st.duplicated
    # a reordered datagram arrives after a later one: the sequence goes backwards there
    # the peer's slot is busy right after a hold, so holds happen at about p / (1 + p)
    assert _within(st.reordered, kept, spec.reorder / (1 + spec.reorder))
    # a held one goes right after the later datagram that overtook it: one descent each (the
    # last may have been released alone at the end)
    descents = sum(1 for a, b in zip(got, got[1:], strict=False) if b < a)
    assert st.reordered - 1 <= descents <= st.reordered


def test_a_seed_fixes_every_fate_and_another_seed_changes_them():
    spec = FaultSpec(loss=0.3, duplicate=0.2, reorder=0.2, seed=5)
    a, sa = _run(spec, 2000)
    b, sb = _run(spec, 2000)
    c, _ = _run(FaultSpec(loss=0.3, duplicate=0.2, reorder=0.2, seed=6), 2000)
    assert a == b and sa == sb
    assert a != c


def test_latency_and_jitter_delay_each_copy_inside_its_window():
    spec = FaultSpec(latency_s=0.02, jitter_s=0.03, seed=2)
    clock = FakeClock()
    arrival: dict[int, float] = {}
    n, tick_s = 400, 1e-3
    with UdpEndpoint() as rx, FaultyEndpoint(UdpEndpoint(), spec, time_fn=clock) as tx:
        for k in range(n):
            tx.send(_numbered(k), rx.address)
            assert tx.pending >= 1  # nothing leaves before its latency
            for _ in range(3):
                clock.t_s += tick_s / 3
                tx.recv_all()  # releases what is due
            time.sleep(0)
            for j in _drain(rx):
                arrival.setdefault(j, clock.t_s)
        for _ in range(200):
            clock.t_s += tick_s
            tx.recv_all()
            for j in _drain(rx):
                arrival.setdefault(j, clock.t_s)
        st = tx.stats()
    assert st.delayed == n and st.dropped == 0 and len(arrival) == n
    delays = np.array([arrival[k] - k * tick_s for k in range(n)])
    # released at the first poll after its due time; seen at most one receive poll later
    assert delays.min() >= spec.latency_s - 1e-9
    assert delays.max() <= spec.latency_s + spec.jitter_s + 2 * tick_s
    mean = spec.latency_s + spec.jitter_s / 2
    assert abs(delays.mean() - mean) < 5 * spec.jitter_s / math.sqrt(12 * n) + tick_s


def test_wait_releases_delayed_datagrams_on_the_wall_clock():
    spec = FaultSpec(latency_s=0.05, seed=1)
    with UdpEndpoint() as rx, FaultyEndpoint(UdpEndpoint(), spec) as tx:
        t0 = time.monotonic()
        tx.send(b"late", rx.address)
        assert not rx.wait(0.02)  # not yet: it is queued on the sender
        assert tx.wait(0.15) is False  # nothing comes to tx, but its queue drains meanwhile
        assert rx.wait(0.5)
        t_arrived = time.monotonic() - t0
        assert [d for d, _ in rx.recv_all()] == [b"late"]
        assert t_arrived >= spec.latency_s
        assert tx.pending == 0


def test_a_reordered_datagram_alone_leaves_after_the_hold():
    spec = FaultSpec(reorder=1.0, seed=0)
    clock = FakeClock()
    with UdpEndpoint() as rx, FaultyEndpoint(UdpEndpoint(), spec, time_fn=clock) as tx:
        tx.send(b"only", rx.address)
        assert tx.pending == 1
        clock.t_s += REORDER_MAX_HOLD_S * 0.9
        tx.recv_all()
        assert tx.pending == 1
        clock.t_s += REORDER_MAX_HOLD_S * 0.2
        tx.recv_all()
        assert tx.pending == 0
        assert rx.wait(1.0) and [d for d, _ in rx.recv_all()] == [b"only"]


def test_close_discards_and_counts_what_is_queued():
    clock = FakeClock()
    tx = FaultyEndpoint(UdpEndpoint(), FaultSpec(latency_s=1.0), time_fn=clock)
    with UdpEndpoint() as rx:
        for k in range(5):
            tx.send(_numbered(k), rx.address)
        tx.close()
        assert tx.closed and tx.stats().discarded == 5 and tx.stats().delivered == 0


def test_observer_sees_every_fault_event():
    events: list[str] = []
    spec = FaultSpec(loss=0.2, duplicate=0.2, reorder=0.2, latency_s=0.001, seed=4)
    clock = FakeClock()
    with UdpEndpoint() as rx:
        tx = FaultyEndpoint(
            UdpEndpoint(), spec, time_fn=clock, observer=lambda e, d, a: events.append(e)
        )
        for k in range(500):
            tx.send(_numbered(k), rx.address)
            clock.t_s += 0.01
        st = tx.stats()
        tx.close()
    for name in ("dropped", "duplicated", "delayed", "reordered"):
        assert events.count(name) == getattr(st, name) > 0, name


def test_clean_spec_leaves_the_endpoint_unwrapped():
    ep = UdpEndpoint()
    try:
        assert faulty(ep, None) is ep
        assert faulty(ep, FaultSpec(seed=9)) is ep
        wrapped = faulty(ep, FaultSpec(loss=0.1))
        assert isinstance(wrapped, FaultyEndpoint) and wrapped.port == ep.address[1]
    finally:
        ep.close()


# --- what the receiving side makes of the faults --------------------------------------------


def _tick(k: int) -> Tick:
    return Tick(k, k * 10_000, 10_000, 0)


def _send_ticks(spec: FaultSpec, key: SigningKey | None, n: int):
    """Ticks 0..n-1 from a faulty link to a clean one: the received frames, the fault stats,
    which steps were duplicated / held for reordering, and whether the last held one left
    alone (nothing later came to overtake it)."""
    events: dict[str, set[int]] = {"duplicated": set(), "reordered": set()}

    steps_of: dict[bytes, int] = {}

    def observe(event: str, data: bytes, addr: object) -> None:
        if event in events:
            events[event].add(steps_of[data])

    ep = FaultyEndpoint(UdpEndpoint(), spec, observer=observe)
    with Link(UdpEndpoint(), 250, 190, key) as rx, Link(ep, 4, 1, key) as tx:
        frames = []
        for k in range(n):
            data = tx.pack([codec.encode_tick(_tick(k))])
            steps_of[data] = k
            tx.endpoint.send(data, rx.endpoint.address)
            if k % 50 == 49:
                time.sleep(0.002)
                frames += rx.receive()
        alone = ep.pending  # a held datagram nothing overtook: it leaves alone, in order
        ep.flush()
        time.sleep(0.01)
        frames += rx.receive()
        return frames, ep.stats(), events["duplicated"], events["reordered"], alone, rx.stats()


def test_signed_duplicates_are_applied_once_and_reordered_frames_delivered():
    key = SigningKey(bytes(range(32)))
    spec = FaultSpec(duplicate=0.3, reorder=0.1, seed=8)
    n = 600
    frames, fs, dup, held, alone, st = _send_ticks(spec, key, n)
    accepted = [codec.decode_tick(f.msg).step for f in frames]
    assert fs.duplicated > 0 and fs.reordered > 0
    # every step exactly once: nothing was lost, duplicates are dropped, held frames arrive
    assert sorted(accepted) == list(range(n))
    assert st.duplicate == fs.duplicated  # each second copy (a held one's is the held copy)
    # a held frame overtaken by a later one is reordered, not a replay
    assert st.reordered == len(held - dup) - alone > 0
    assert st.replayed == 0
    assert accepted != sorted(accepted)


def test_replay_guard_tells_duplicates_and_reordering_from_replays():
    from mavwire.signing import REORDER_WINDOW, ReplayGuard

    clock = FakeClock()
    g = ReplayGuard(time_fn=clock)
    s = (0, 4, 1)
    assert g.check(s, 1000, b"a", 1000) == "accepted"
    assert g.check(s, 1003, b"d", 1000) == "accepted"
    assert g.check(s, 1001, b"b", 1000) == "reordered"  # behind the newest, never seen
    assert g.check(s, 1001, b"b", 1000) == "duplicate"  # its copy, at once
    assert g.check(s, 1001, b"x", 1000) == "replayed"  # same timestamp, other bytes
    clock.t_s += 5.0
    assert g.check(s, 1003, b"d", 1000) == "replayed"  # a seen frame, long after
    assert g.check(s, 1002, b"c", 1000) == "reordered"  # still inside the window
    assert g.check(s, 1003 + REORDER_WINDOW + 5, b"e", 1000) == "accepted"
    assert g.check(s, 1004, b"f", 1000) == "replayed"  # fell out of the window
    # a new stream far older than the receiver's clock is a recording
    assert g.check((0, 5, 1), 10, b"g", 10 + 6000 * 1000 + 1) == "replayed"
    assert g.newest((0, 5, 1)) is None and g.newest(s) == 1003 + REORDER_WINDOW + 5


def test_unsigned_faults_classified_by_step_accounting():
    spec = FaultSpec(loss=0.1, duplicate=0.2, reorder=0.1, seed=3)
    n = 1000
    frames, fs, dup, held, alone, _ = _send_ticks(spec, None, n)
    acc = StepAccounting()
    steps = [codec.decode_tick(f.msg).step for f in frames]
    kinds = [acc.observe(f.sysid, s) for f, s in zip(frames, steps, strict=True)]
    applied = [s for s, k in zip(steps, kinds, strict=True) if k == "on_time"]
    assert fs.dropped > 0 and fs.duplicated > 0 and fs.reordered > 0
    assert applied == sorted(set(applied))  # duplicates applied once, late ones never
    assert acc.late == fs.reordered - alone
    # a held step's duplicate arrives on time, the held copy late (not as a duplicate)
    assert acc.duplicate == fs.duplicated - len(dup & held)
    assert acc.on_time == n - fs.dropped - len(held - dup) + alone


def test_filter_ignores_whatever_sits_in_lost_rows():
    """The fusion center's mask: a lost vehicle's rows may hold anything (here NaN)."""
    from gcs.fusion import FusionCenter
    from gcs.mission import plan_mission
    from gcs.planning.plan import plan_for_time
    from gcs.scenario import load_scenario

    sc = load_scenario(None)
    plan = plan_mission(sc, 200.0)
    traj = plan_for_time(plan.path, sc, plan.total_time_s).trajectory
    a, b = FusionCenter(sc, traj, 50), FusionCenter(sc, traj, 50)
    rng = np.random.default_rng(0)
    for k in range(50):
        y, mask = a.empty_measurements()
        y[:] = rng.standard_normal(y.shape) * 0.1
        mask[:] = True
        lost = a.rows[int(rng.integers(a.n_agents))]
        mask[lost] = False
        y_nan = y.copy()
        y_nan[:, :, lost] = np.nan
        out_a, out_b = a.step(k, y, mask), b.step(k, y_nan, mask)
        assert np.isfinite(out_b.estimate).all()
        np.testing.assert_array_equal(out_a.estimate, out_b.estimate)


# --- the spec and its text form ------------------------------------------------------------


def test_text_round_trip_and_aliases():
    spec = parse_fault_spec("loss=0.2, latency=0.01,jitter=0.005,dup=0.01,reorder=0.05,seed=3")
    assert spec == FaultSpec(0.2, 0.01, 0.005, 0.01, 0.05, 3)
    assert parse_fault_spec(spec.to_text()) == spec
    assert parse_fault_spec("") == FaultSpec()
    assert FaultSpec.from_mapping({"latency_s": 0.1, "duplicate": 0.5}).latency_s == 0.1


def test_derived_links_get_independent_seeds():
    spec = FaultSpec(loss=0.5, seed=1)
    seeds = {spec.derive(i).seed for i in range(8)}
    assert len(seeds) == 8 and spec.derive(3) == spec.derive(3)
    assert spec.derive(3).loss == 0.5


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"loss": -0.1}, "loss=-0.1"),
        ({"loss": 1.0}, "loss=1.0 must be < 1"),
        ({"loss": float("nan")}, "loss=nan"),
        ({"duplicate": 1.5}, "duplicate=1.5"),
        ({"reorder": "a lot"}, "reorder='a lot' must be a number"),
        ({"latency_s": -1.0}, "latency_s=-1.0"),
        ({"jitter_s": 1e9}, "jitter_s=1000000000.0"),
        ({"seed": -3}, "seed=-3"),
        ({"seed": 1.5}, "seed=1.5"),
        ({"loss": True}, "loss=True"),
    ],
)
def test_bad_spec_names_the_field(kwargs, words):
    with pytest.raises(FaultSpecError, match=words.replace("(", r"\(").replace(".", r"\.")):
        FaultSpec(**kwargs)
    assert issubclass(FaultSpecError, WireError) and issubclass(FaultSpecError, ValueError)


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("loss", "'loss' is not key=value"),
        ("loss=", "'loss=' is not key=value"),
        ("loss=abc", "loss='abc' must be a number"),
        ("seed=1.5", "seed='1.5' must be an integer"),
        ("bogus=1", "unknown key 'bogus'"),
        ("loss=0.1,loss=0.2", "loss is given twice"),
        ("latency=0.1,latency_s=0.2", "latency_s is given twice"),
        ("loss=2", "loss=2.0 must be a probability"),
    ],
)
def test_bad_text_names_the_key(text, words):
    with pytest.raises(FaultSpecError) as exc:
        parse_fault_spec(text)
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_argparse_type_gives_a_usage_error(capsys):
    p = argparse.ArgumentParser(prog="mqs")
    p.add_argument("--link-faults", type=link_faults_arg)
    assert p.parse_args(["--link-faults", "loss=0.5,seed=2"]).link_faults == FaultSpec(0.5, seed=2)
    with pytest.raises(SystemExit) as exc:
        p.parse_args(["--link-faults", "loss=7"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "loss=7.0 must be a probability" in err and "Traceback" not in err


def test_wait_readable_keeps_delayed_datagrams_flowing_across_endpoints():
    from mavwire.faults import wait_readable

    spec = FaultSpec(latency_s=0.04, seed=1)
    with (
        UdpEndpoint() as peer,
        FaultyEndpoint(UdpEndpoint(), spec) as tx,
        UdpEndpoint() as other,
    ):
        tx.send(b"ping", peer.address)
        assert tx.next_release_in_s() is not None
        t0 = time.monotonic()
        # nothing arrives at tx or other: the call times out, but tx's datagram left on time
        assert wait_readable([tx, other], 0.15) == []
        assert tx.pending == 0 and tx.next_release_in_s() is None
        assert time.monotonic() - t0 >= 0.15
        assert peer.wait(0.5) and [d for d, _ in peer.recv_all()] == [b"ping"]
        other.send(b"x", tx.address)
        assert wait_readable([tx, other], 1.0) == [tx]
        with pytest.raises(WireError, match="timeout_s=-1"):
            wait_readable([tx], -1)
