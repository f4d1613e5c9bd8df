"""The lockstep fusion center's array path over a step's traffic (`gcs.sitl.step_traffic`)
gives the y / mask and link counters the exact path gives: frame objects from
`Link.receive`, `decode_inbound`, each measurement placed in arrival order.

Seeded random steps of the default swarm, with late, duplicated, replayed, damaged and foreign
frames (another sysid, another key, unsigned, garbage), measurements the batch check refuses
(absurd values, other orders), edges the graph lacks, a companion missing, acks of other steps.
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
from engine_scenarios import edited_default

import gcs.sitl.fusion_process as fp
from gcs.planning.plan import plan_for_time, plan_path
from gcs.scenario import parse_scenario
from gcs.sitl.fusion_process import FusionCenterProcess, LinkState
from gcs.sitl.step_traffic import StepDatagrams
from mavwire import codec
from mavwire.domain import LeaderMeasurement, RelativeMeasurement, Tick, TickAck
from mavwire.generated import mqs as mav
from mavwire.ids import GCS_COMPID, GCS_SYSID
from mavwire.inbox import decode_inbound
from mavwire.link import Link
from mavwire.signing import SigningKey
from mavwire.status import diverged_step

KEY = SigningKey.from_passphrase("test-step-traffic")
OTHER_KEY = SigningKey.from_passphrase("another run")


@pytest.fixture(scope="module")
def scenario():
    return parse_scenario(edited_default(), "<default>")


@pytest.fixture(scope="module")
def fc(scenario):
    traj = plan_for_time(plan_path(scenario), scenario, 2.0).trajectory
    out = FusionCenterProcess(scenario, traj, key=KEY)
    yield out
    out.close()


def _addr(sysid: int, other: int = 0) -> tuple[str, int]:
    return ("127.0.0.1", 40_000 + 300 * other + sysid)


class Traffic:
    """Seeded senders: each vehicle's link, and foreign ones."""

    def __init__(self, scenario, rng: np.random.Generator, dt_us: int) -> None:
        self.sc, self.rng, self.dt_us = scenario, rng, dt_us
        self.n = scenario.n_agents
        self.orders = tuple(scenario.measured_orders)
        self.links = {i: Link(None, i, 1, KEY) for i in range(1, self.n + 1)}
        self.foreign = Link(None, 200, 1, KEY)
        self.wrong_key = Link(None, 5, 1, OTHER_KEY)
        self.unsigned = Link(None, 6, 1, None)
        self.nbrs = {i: [j + 1 for a, j in scenario.graph.edges if a == i - 1] for i in self.links}

    def values(self, n_orders: int) -> np.ndarray:
        v = self.rng.normal(scale=10.0 ** self.rng.integers(-2, 2), size=(n_orders, 3))
        if self.rng.random() < 0.2:
            v[0, int(self.rng.integers(3))] = -0.0
        return v

    def vehicle_frames(self, i: int, k: int) -> list:
        rng, t_us = self.rng, k * self.dt_us
        out: list = []

        def when() -> int:
            return (k - 1) * self.dt_us if rng.random() < 0.1 and k else t_us

        if i <= 3 or rng.random() < 0.03:  # a follower sending a leader's frames: dropped
            m = LeaderMeasurement(i, when(), self.orders, self.values(len(self.orders)))
            pair = codec.encode_leader_measurement_payloads(m)
            r = rng.random()
            if r < 0.05:
                pair = pair[:1]  # no companion: a plain position report
            elif r < 0.08:
                pair = pair[1:]  # a companion alone
            elif r < 0.11:  # times that disagree: the exact decoder refuses it
                lpn = codec.encode_leader_measurement(m)
                lpn[0].time_boot_ms += 7
                pair = lpn
            out += pair
        for j in self.nbrs[i] if i > 3 else []:
            r = rng.random()
            orders = self.orders
            if r < 0.05:
                orders = (0, 1) if orders != (0, 1) else (0,)  # other orders: counted
            if r < 0.1 and 0.05 <= r:
                j = int(rng.choice([x for x in range(1, self.n + 1) if x not in (i, j)]))
            m = RelativeMeasurement(i, j, when(), orders, self.values(len(orders)))
            out.append(codec.encode_relative_payload(m))
            if 0.1 <= r < 0.15:
                out.append(out[-1])  # the same row twice: applied once
            if 0.15 <= r < 0.19:  # absurd: the batch check refuses it, and so does the exact way
                mask = sum(1 << o for o in self.orders)
                rows = np.zeros((4, 3))
                rows[0, 0] = 2e6
                out.append(mav.MAVLink_mqs_relative_state_message(t_us, j, mask, *rows.tolist()))
        if rng.random() < 0.05:
            out.append(mav.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3))
        if rng.random() < 0.05:
            out.append(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_INFO, b"hello"))
        if rng.random() < 0.95:  # else its ack is lost
            step = k if rng.random() < 0.9 else k + int(rng.choice([-1, 1]))
            out.append(codec.encode_tick_ack_payload(TickAck(i, max(step, 0), t_us)))
        return out

    def step(self, k: int) -> list[list[tuple[bytes, tuple]]]:
        """Step k's datagrams, in random order and batches."""
        rng = self.rng
        datagrams = []
        for i, link in self.links.items():
            frames = self.vehicle_frames(i, k)
            cut = int(rng.integers(1, len(frames))) if rng.random() < 0.2 and len(frames) > 1 else 0
            for part in (frames[:cut], frames[cut:]) if cut else (frames,):
                data = link.pack(part)
                if rng.random() < 0.05:
                    b = bytearray(data)
                    b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
                    data = bytes(b)  # damaged: the exact parser takes the datagram
                datagrams.append((data, _addr(i)))
                if rng.random() < 0.05:
                    datagrams.append((data, _addr(i)))  # replayed by the network: dropped
        z = self.values(len(self.orders))
        rel = codec.encode_relative_payload(
            RelativeMeasurement(200, 1, k * self.dt_us, self.orders, z)
        )
        ack = codec.encode_tick_ack_payload(TickAck(200, k, k * self.dt_us))
        if rng.random() < 0.3:
            datagrams.append((self.foreign.pack([rel, ack]), _addr(200)))
        if rng.random() < 0.2:
            frames = self.vehicle_frames(5, k)
            datagrams.append((self.wrong_key.pack(frames), _addr(5, 1)))
        if rng.random() < 0.2:
            datagrams.append((self.unsigned.pack(self.vehicle_frames(6, k)), _addr(6, 2)))
        if rng.random() < 0.1:
            datagrams.append((rng.bytes(int(rng.integers(1, 80))), _addr(7, 3)))
        order = rng.permutation(len(datagrams))
        datagrams = [datagrams[j] for j in order]
        cuts = sorted(rng.choice(np.arange(1, len(datagrams)), size=int(rng.integers(0, 3))))
        return [list(g) for g in np.split(np.array(datagrams, dtype=object), cuts) if len(g)]


def exact_step(sc, link, links, groups, k, dt_us, live) -> tuple:
    """The exact path: each batch's frames as objects, decoded by `decode_inbound`; the step's
    measurements placed at its end in arrival order (late, duplicate, on time)."""
    edge_row = {e: 3 + r for r, e in enumerate(sc.graph.edges)}
    waiting, pending = set(live), []
    for group in groups:
        frames = [f for data, addr in group for f in link.parse_datagram(data, addr)]
        for f in frames:
            ls = links.get(f.sysid)
            if ls is not None:
                ls.frames += 1
                if f.msg.get_type() == "STATUSTEXT" and ls.diverged_at_step is None:
                    ls.diverged_at_step = diverged_step(f.msg)
        for f, obj in decode_inbound(frames).items:
            ls = links.get(f.sysid)
            if ls is None:
                continue
            if isinstance(obj, TickAck) and obj.step == k:
                ls.steps_acked += obj.agent_id in waiting
                waiting.discard(obj.agent_id)
            elif isinstance(obj, LeaderMeasurement | RelativeMeasurement):
                pending.append((ls, obj))
    y = np.zeros((3, len(sc.measured_orders), sc.graph.n_rows))
    mask = np.zeros(sc.graph.n_rows, dtype=bool)
    for ls, obj in pending:
        if obj.orders != tuple(sc.measured_orders):
            ls.wrong_orders += 1
            continue
        if isinstance(obj, LeaderMeasurement):
            row = obj.agent_id - 1 if obj.agent_id <= 3 else None
        else:
            row = edge_row.get((obj.agent_id - 1, obj.neighbour_id - 1))
        if row is None:
            continue
        if obj.t_us != k * dt_us:
            ls.late += 1
        elif mask[row]:
            ls.duplicate += 1
        else:
            ls.on_time += 1
            y[:, :, row] = obj.values.T
            mask[row] = True
    for i in live:
        if not mask[list(sc.graph.rows_of(i - 1))].all():
            links[i].steps_incomplete += 1
    return y, mask, waiting


_COUNTERS = [f.name for f in fields(LinkState) if not f.name.endswith("wall_s")]


def test_the_array_path_equals_the_exact_path_on_hostile_steps(scenario, fc, monkeypatch):
    exact_batches = []
    real = fp.batch_inbounds
    monkeypatch.setattr(fp, "batch_inbounds", lambda b: exact_batches.append(1) or real(b))
    oracle = Link(None, GCS_SYSID, GCS_COMPID, KEY, accept_sysids=fc.link.accept_sysids)
    links = {i: LinkState(i) for i in fc.links}
    traffic = Traffic(scenario, np.random.default_rng(6), fc.dt_us)
    n_batches = 0
    for k in range(120):
        groups = traffic.step(k)
        live = list(fc.links)
        fc._inbox.clear()
        waiting = set(live)
        for group in groups:
            fc._take(fc.link.parse_batch(group), k, waiting)
            n_batches += 1
        y, mask = fc._close_step(k, live)
        y_want, mask_want, waiting_want = exact_step(
            scenario, oracle, links, groups, k, fc.dt_us, live
        )
        assert np.array_equal(mask, mask_want), k
        assert np.array_equal(y, y_want) and np.array_equal(np.signbit(y), np.signbit(y_want))
        assert waiting == waiting_want
        for i, ls in links.items():
            got = {name: getattr(fc.links[i], name) for name in _COUNTERS}
            assert got == {name: getattr(ls, name) for name in _COUNTERS}, (k, i)
    assert fc.link.peer_addresses == oracle.peer_addresses
    sums = ("frames", "steps_acked", "on_time", "late", "duplicate", "wrong_orders")
    total = {name: sum(getattr(ls, name) for ls in links.values()) for name in sums}
    total["steps_incomplete"] = sum(ls.steps_incomplete for ls in links.values())
    assert min(total[c] for c in ("on_time", "late", "duplicate", "wrong_orders")) > 5, total
    assert total["steps_incomplete"] > 5 and total["steps_acked"] > 500
    assert 10 < len(exact_batches) < n_batches - 50  # both ways were taken, the fast one most


def test_a_steps_datagrams_are_the_codec_payloads_framed_as_link_pack_frames_them(scenario):
    """`StepDatagrams` rows framed by `Link.pack_payloads` are the bytes `Link.pack` gives of
    `codec.encode_swarm_step_payloads` + `encode_tick_payload`, sequence numbers and signing
    timestamps advancing alike."""
    from gcs.fusion import FusionOutput

    rng = np.random.default_rng(3)
    n = scenario.n_agents
    out = FusionOutput(
        step=0, t_s=0.0, estimate=np.zeros((3, 4, n)), p_diag=rng.uniform(0, 1, (3, 4, n)),
        ref=rng.normal(size=(n, 5, 3)), fb_pos_m=rng.normal(size=(n, 3)),
        fb_vel_m_s=rng.normal(size=(n, 3)), lead=np.zeros((3, 5, 3)),
    )  # fmt: skip
    dg = StepDatagrams()
    for ids in ([1, 2, 4, 7], list(range(1, n + 1))):  # some vehicles lost; none
        a = [i - 1 for i in ids]
        rows = dg.records(12, 10_000, ids, out, 13)
        fast, slow = (Link(None, GCS_SYSID, GCS_COMPID, KEY, time_fn=lambda: 1.7e9) for _ in "ab")
        p = out.p_diag[:, :, a].transpose(2, 1, 0)
        bundles = codec.encode_swarm_step_payloads(
            120_000, ids, out.ref[a], out.fb_pos_m[a], out.fb_vel_m_s[a], p[:, 0], p[:, 1]
        )
        flat = rows.view(np.uint8).reshape(len(ids), -1)
        for i, row, frames in zip(ids, flat, bundles, strict=True):
            tick = codec.encode_tick_payload(Tick(13, 130_000, 10_000, i))
            assert fast.pack_payloads(dg.msgids, row, dg.offsets) == slow.pack([*frames, tick])
    huge = out.p_diag.copy()
    huge[0, 0, 0] = 1e39  # beyond float32: the message objects, as the codec does
    bad = FusionOutput(**{**out.__dict__, "p_diag": huge})
    assert dg.records(12, 10_000, ids, bad, 13) is None
