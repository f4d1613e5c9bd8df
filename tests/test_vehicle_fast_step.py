"""The vehicle process's compiled lockstep step (vehicle_sim.fast_step) is its exact path.

Two vehicle processes with the same configuration, seed and signing state get the same
datagrams from a fusion-center link: one takes every batch through the exact path
(`_handle`: decode_inbound, the codec, onboard.act / sense), the other through
`_receive_lockstep`, which takes the fusion center's common datagram through the compiled
step. After every step their states, generators and truth-board slots must be bit-equal and
the datagrams they answer with byte-equal; batches not in the common form (a re-sent tick,
another type_mask, a refused estimate, a foreign sender, a missing neighbour) must go the
exact way in both.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from gcs.sitl.launcher import free_udp_ports
from mavwire import codec
from mavwire.domain import Setpoint, StateEstimate, Tick, Truth
from mavwire.endpoint import UdpEndpoint
from mavwire.ids import GCS_SYSID
from mavwire.link import Link
from mavwire.signing import SigningKey
from mavwire.truth_board import TruthBoard, create_board_file
from vehicle_sim.process import VehicleConfig, VehicleProcess
from vehicle_sim.state import hover_state

pytestmark = pytest.mark.timeout(300)

N_AGENTS = 8
DT_US = 10_000
START = (2.0, -1.0, 10.0)
# one field of the fusion center's step frames changed: (message class, field, new value)
MUTATIONS = {
    "offset_frame": ("set_position_target_local_ned", "coordinate_frame", 7),
    "sp_target": ("set_position_target_local_ned", "target_system", 9),
    "higher_target": ("mqs_setpoint_higher_order", "target_system", 9),
    "higher_time": ("mqs_setpoint_higher_order", "time_usec", +1000),
    "jerk_only": ("mqs_setpoint_higher_order", "valid_orders", 0b01000),
    "snap_too_big": ("mqs_setpoint_higher_order", "snap_ned", 2e7),
    "odom_frame": ("odometry", "frame_id", 8),
    "odom_variance": ("odometry", "pose_covariance", -1.0),
    "tick_dt": ("mqs_tick", "dt_usec", 0),
    "tick_time": ("mqs_tick", "time_usec", +1),
}
ODD_CASES = (
    "yaw", "nan_estimate", "no_estimate", "foreign", "resend", "missing_neighbour", "other_target",
    *MUTATIONS,
)  # fmt: skip


def _vehicle(sc, agent_id, nbrs, fc_addr, board, key, truth_timeout_s) -> VehicleProcess:
    """A vehicle process's objects (not running); ``board`` None: its truth goes as datagrams."""
    ports = free_udp_ports(N_AGENTS)
    cfg = VehicleConfig(
        agent_id=agent_id, n_agents=N_AGENTS, in_neighbour_ids=nbrs, out_neighbour_ids=(),
        params=sc.quad, gains=sc.gains, yaw_gains=sc.yaw_gains, snap_feedforward=True,
        dt_s=DT_US * 1e-6, orders=(0, 1, 2, 3), measurement_sigma=0.1,
        disturbance_sigma_m_s2=0.2, seed=11, start_pos_m=START, gcs_addr=fc_addr,
        truth_addrs={i + 1: ("127.0.0.1", p) for i, p in enumerate(ports)}, key=key,
        truth_board=None if board is None else str(board), truth_timeout_s=truth_timeout_s,
    )  # fmt: skip
    v = VehicleProcess(cfg)
    v.link._mav.signing.timestamp = 10**12  # both sign alike: their datagrams compare bytes
    return v


def _deliver(v: VehicleProcess, exact: bool) -> None:
    assert v.link.wait(2.0)
    time.sleep(0.002)
    if exact:
        v._handle(v.link.receive())
    else:
        v._receive_lockstep()


def _answers(fc: Link, vs) -> dict:
    """The raw datagrams each vehicle sent the fusion center since the last call."""
    time.sleep(0.01)
    got: dict = {v.link.endpoint.address: [] for v in vs}
    for data, addr in fc.endpoint.recv_all():
        got[addr].append(data)
    return [got[v.link.endpoint.address] for v in vs]


def _step_payloads(rng, agent_id, k, x):
    """The fusion center's frames of step k for one vehicle: a seeded random setpoint near
    hover and an estimate near its true position, as encode_swarm_step_payloads sends them."""
    ref = np.zeros((1, 5, 3))
    ref[0, 0] = x[0, :3] + rng.normal(0.0, 0.3, 3)
    ref[0, 1:] = rng.normal(0.0, 0.3, (4, 3))
    pos = x[:, :3] + rng.normal(0.0, 0.05, (1, 3))
    vel = x[:, 3:6] + rng.normal(0.0, 0.05, (1, 3))
    var = rng.uniform(0.0, 0.1, (2, 1, 3))
    return codec.encode_swarm_step_payloads(k * DT_US, [agent_id], ref, pos, vel, *var)[0]


def _mutated(frames: list, case: str) -> list:
    """``frames`` (RawPayloads) with the field MUTATIONS[case] names changed."""
    from mavwire.framing import RawPayload
    from mavwire.generated import mqs as mav

    name, field, value = MUTATIONS[case]
    cls = getattr(mav, f"MAVLink_{name}_message")
    out = []
    for f in frames:
        if f.msgid == cls.id:
            rec = np.frombuffer(f.payload, dtype=codec.record_dtype(cls)).copy()
            if field.endswith("time_usec"):
                rec[field] += np.uint64(value)
            elif rec[field].ndim > 1:
                rec[field][0, 0] = value
            else:
                rec[field] = value
            f = RawPayload(f.msgid, f.crc_extra, rec.tobytes())
        out.append(f)
    return out


def _odd_step(rng, case, agent_id, k, x):
    """Step frames the compiled step must leave to the exact path."""
    t_us = k * DT_US
    est = StateEstimate(agent_id, t_us, x[0, :3], x[0, 3:6], np.ones(3), np.ones(3))
    ref = np.vstack([x[0, :3] + rng.normal(0.0, 0.3, 3), np.zeros((4, 3))])
    if case == "yaw":  # another type_mask: yaw commanded
        return [*codec.encode_setpoint(Setpoint(agent_id, t_us, ref, yaw_rad=0.3)),
                codec.encode_state_estimate(est)]  # fmt: skip
    frames = _step_payloads(rng, agent_id, k, x)
    if case == "nan_estimate":  # the estimate is refused, the setpoint still flown
        bad = StateEstimate(agent_id, t_us, x[0, :3], x[0, 3:6], np.ones(3), np.ones(3))
        msg = codec.encode_state_estimate(bad)
        msg.x = float("nan")
        frames[2] = msg
    elif case == "no_estimate":
        frames = frames[:2]
    return frames


@pytest.mark.parametrize(
    "agent_id, nbrs, on_board, keyed",
    [(1, (), True, True), (5, (1, 4), True, True), (7, (2, 5, 6), True, True),
     (1, (), False, True), (6, (3, 4), False, True), (1, (), True, False),
     (5, (1, 4), True, False)],
)  # fmt: skip
def test_the_compiled_step_is_the_exact_path(tmp_path, agent_id, nbrs, on_board, keyed):
    from engine_scenarios import short_scenario

    sc = short_scenario()
    key = SigningKey.generate() if keyed else None
    rng = np.random.default_rng(20261218 + agent_id)
    boards = [create_board_file(N_AGENTS, tmp_path) for _ in range(2)] if on_board else [None] * 2
    readers = [TruthBoard(b, N_AGENTS) for b in boards] if on_board else []
    # without the board, in-neighbours send MQS_TRUTH datagrams (the same bytes to both)
    peers = {j: Link(UdpEndpoint(), j, 1, key, link_id=1) for j in nbrs if not on_board}
    with Link(UdpEndpoint(), GCS_SYSID, 190, key) as fc:
        vs = [_vehicle(sc, agent_id, nbrs, fc.endpoint.address, b, key, 0.05) for b in boards]
        fast_steps = []  # each compiled step of the parsed batch ends here
        orig = vs[1]._after_advance
        vs[1]._after_advance = lambda *a, **kw: fast_steps.append(True) or orig(*a, **kw)
        try:
            x = hover_state(np.array([START]), sc.quad)
            expect_fast = 0
            for k in range(7 * len(ODD_CASES) + 10):
                case = k // 7 - 1  # each case once, from step 7 on, then common steps
                odd = ODD_CASES[case] if k % 7 == 0 and 0 <= case < len(ODD_CASES) else None
                if k == 0:
                    frames = []
                elif odd in ("yaw", "nan_estimate", "no_estimate"):
                    frames = _odd_step(rng, odd, agent_id, k - 1, x)
                else:
                    frames = _step_payloads(rng, agent_id, k - 1, x)
                target = agent_id + 1 if odd == "other_target" else agent_id
                tick = codec.encode_tick_payload(Tick(k, k * DT_US, DT_US, target))
                if odd in MUTATIONS:
                    *frames, tick = _mutated([*frames, tick], odd)
                truths = rng.normal(0.0, 1.0, (N_AGENTS, 4, 3))
                truths[:, 0] += x[0, :3]
                for j in nbrs:
                    if not (odd == "missing_neighbour" and j == nbrs[0]):
                        for b in readers:
                            b.write(j, k, truths[j - 1])
                        if j in peers:
                            msg = codec.encode_truth(Truth(j, k * DT_US, truths[j - 1]))
                            peers[j].send_many([msg], [v.truth_link.endpoint.address for v in vs])
                if odd == "foreign":  # another station's frames in the same wake-up
                    with Link(UdpEndpoint(), 9, 190, key) as other:
                        foreign = other.pack([codec.encode_tick(Tick(k, k * DT_US, DT_US, 0))])
                        for v in vs:  # the same bytes to both (a link adopts newer stamps)
                            other.endpoint.send(foreign, v.link.endpoint.address)
                prev_step = vs[0].st.step
                data = fc.pack([*frames, tick])
                for v in vs:
                    fc.endpoint.send(data, v.link.endpoint.address)
                _deliver(vs[0], exact=True)
                _deliver(vs[1], exact=False)
                if odd == "resend":  # the same tick again, packed anew: a bare ack, once
                    data = fc.pack([*frames, tick])
                    for v in vs:
                        fc.endpoint.send(data, v.link.endpoint.address)
                    _deliver(vs[0], exact=True)
                    _deliver(vs[1], exact=False)
                # the fusion center's common datagram for the next step: compiled
                common = odd in (None, "resend", "missing_neighbour") and prev_step == k - 1
                expect_fast += k > 0 and common
                a, b = _answers(fc, vs)
                assert a == b, f"step {k} ({odd}): the answers differ"
                assert a or odd in ("other_target", "tick_dt", "tick_time")
                sa, sb = vs[0].st, vs[1].st
                assert sa.step == sb.step
                for name in ("x", "ref", "fb_pos_m", "fb_vel_m_s", "rotor_speed_sq"):
                    va, vb = getattr(sa, name), getattr(sb, name)
                    assert (va is None and vb is None) or np.array_equal(va, vb), (k, odd, name)
                assert (sa.rotor_t_us, sa.silent) == (sb.rotor_t_us, sb.silent)
                assert vs[0].rng.bit_generator.state == vs[1].rng.bit_generator.state
                if on_board:
                    ra, rb = (r.rows(sa.step) for r in readers)
                    for u, w in zip(ra, rb, strict=True):
                        assert np.array_equal(u[agent_id - 1], w[agent_id - 1], equal_nan=True)
                x = sa.x.copy()
            assert sum(fast_steps) == expect_fast > 30
            # the links booked the same: counters per sender, replay window, signing clocks
            la, lb = (v.link for v in vs)
            assert la.peer_addresses == lb.peer_addresses and la._peers == lb._peers
            _assert_booked_alike(la, lb)
        finally:
            _close(vs, readers, peers.values())


def _assert_booked_alike(la: Link, lb: Link) -> None:
    """Two vehicles' links booked the same: counters per sender (in order), replay record,
    signing counters and clock, sequence number, refused sends."""
    assert list(la.peer_addresses.values()) == list(lb.peer_addresses.values())
    ga, gb = la._mav.guard, lb._mav.guard
    assert ga._newest == gb._newest
    assert {s: sorted(w) for s, w in ga._seen.items()} == {
        s: sorted(w) for s, w in gb._seen.items()
    }
    sa, sb = la._mav.signing, lb._mav.signing
    assert (sa.sig_count, sa.goodsig_count, sa.badsig_count, sa.timestamp) == (
        sb.sig_count, sb.goodsig_count, sb.badsig_count, sb.timestamp,
    )  # fmt: skip
    assert (la._mav.seq, la.endpoint.send_errors) == (lb._mav.seq, lb.endpoint.send_errors)


def _close(vs, readers, links) -> None:
    """The vehicles' sockets and boards, the board readers, the other links."""
    for v in vs:
        v.close()
    for r in readers:
        r.close()
    for link in links:
        link.close()


def test_a_step_whose_truth_leaves_the_wires_reach_ends_both_ways_alike(tmp_path):
    """Setpoints the codec still carries (900 km away, absurd feed-forward) drive the true
    outputs beyond what MQS_TRUTH can carry: both paths raise Diverged at the same step with
    the same values, after the same generator draws."""
    from engine_scenarios import short_scenario

    from vehicle_sim.process import Diverged

    sc = short_scenario()
    key = SigningKey.generate()
    boards = [create_board_file(N_AGENTS, tmp_path) for _ in range(2)]
    with Link(UdpEndpoint(), GCS_SYSID, 190, key) as fc:
        vs = [_vehicle(sc, 2, (), fc.endpoint.address, b, key, 0.05) for b in boards]
        try:
            for v, exact in zip(vs, (True, False), strict=True):
                fc.endpoint.send(fc.pack([codec.encode_tick_payload(Tick(0, 0, DT_US, 2))]),
                                 v.link.endpoint.address)  # fmt: skip
                _deliver(v, exact)
            ref = np.zeros((1, 5, 3))
            ref[0, :, 0] = [9e5, 9e3, 9e4, 9e5, 9e6]  # within the codec's limits, absurd
            for k in range(1, 200):
                x = vs[0].st.x
                frames = codec.encode_swarm_step_payloads(
                    (k - 1) * DT_US, [2], ref, x[:, :3], x[:, 3:6], np.ones((1, 3)),
                    np.ones((1, 3)),
                )[0]  # fmt: skip
                tick = codec.encode_tick_payload(Tick(k, k * DT_US, DT_US, 2))
                data = fc.pack([*frames, tick])
                errors = []
                for v, exact in zip(vs, (True, False), strict=True):
                    fc.endpoint.send(data, v.link.endpoint.address)
                    try:
                        _deliver(v, exact)
                    except Diverged as e:
                        errors.append(str(e))
                _answers(fc, vs)
                assert np.array_equal(vs[0].st.x, vs[1].st.x)
                assert vs[0].rng.bit_generator.state == vs[1].rng.bit_generator.state
                if errors:
                    break
            assert len(errors) == 2 and errors[0] == errors[1], errors
            assert f"diverged at step {k}" in errors[0] and k > 1, (k, errors)
        finally:
            for v in vs:
                v.close()


@pytest.mark.parametrize("keyed", [True, False])
def test_inbound_of_batch_gives_the_frames_receive_gives(keyed):
    """The exact path after parse_batch gets what Link.receive() delivers: same messages
    (bytes), senders and addresses, for a clean datagram and for a damaged one."""
    from mavwire.inbox import inbound_of_batch

    key = SigningKey.generate() if keyed else None
    rng = np.random.default_rng(5)
    with (
        Link(UdpEndpoint(), GCS_SYSID, 190, key) as fc,
        Link(UdpEndpoint(), 3, 1, key) as a,
        Link(UdpEndpoint(), 3, 1, key) as b,
    ):
        x = np.zeros((1, 14))
        frames = [
            *_step_payloads(rng, 3, 4, x),
            codec.encode_tick_payload(Tick(5, 50_000, DT_US, 3)),
        ]
        clean = fc.pack(frames)
        damaged = bytearray(fc.pack(frames))  # packed anew: not a replay of the clean one
        damaged[-15 if keyed else -2] ^= 0xFF  # the last frame's CRC
        damaged = bytes(damaged)
        for data in (clean, damaged):
            for v in (a, b):
                fc.endpoint.send(data, v.endpoint.address)
            time.sleep(0.01)
            want = a.receive()
            got = b.parse_batch(b.endpoint.recv_all())
            got = inbound_of_batch(got, data, keyed)
            assert [(f.msg.get_msgbuf(), f.sysid, f.compid, f.addr) for f in got] == [
                (f.msg.get_msgbuf(), f.sysid, f.compid, f.addr) for f in want
            ]
            assert len(want) == (4 if data is clean else 3)
            assert vars(a.stats()) == vars(b.stats())


def _answers_of(fc: Link) -> list:
    time.sleep(0.005)
    return fc.endpoint.recv_all()
