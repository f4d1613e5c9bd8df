"""One lockstep exchange over loopback: FC tick -> truth exchange -> measurements -> setpoint
and estimate -> ack, with the codec, inbox pairing, signing and sysid routing together."""

from collections.abc import Callable

import numpy as np

from mavwire import codec
from mavwire.clock import LockstepClock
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
from mavwire.endpoint import UdpEndpoint
from mavwire.inbox import Decoded, decode_inbound
from mavwire.link import Inbound, Link
from mavwire.signing import SigningKey

LEADER, FOLLOWER, FC = 1, 4, 250


def collect(link: Link, done: Callable[[list[Inbound]], bool], timeout_s: float = 2.0) -> list:
    """Receive until ``done(frames)`` or the timeout (then the test fails on its asserts)."""
    frames: list[Inbound] = []
    waited = 0.0
    while not done(frames) and waited < timeout_s:
        if link.wait(0.05):
            frames += link.receive()
        else:
            waited += 0.05
    return frames


def truth_of(agent: int, t_us: int) -> np.ndarray:
    """A smooth made-up trajectory: position, velocity, acceleration, jerk (ENU)."""
    t = t_us * 1e-6
    w = 0.5 + 0.1 * agent
    c, s = np.cos(w * t), np.sin(w * t)
    r = 2.0 + agent
    return np.array(
        [
            [r * c, r * s, 1.0 + agent],
            [-r * w * s, r * w * c, 0.0],
            [-r * w**2 * c, -r * w**2 * s, 0.0],
            [r * w**3 * s, -r * w**3 * c, 0.0],
        ]
    )


def test_three_lockstep_steps_over_loopback() -> None:
    key = SigningKey.generate()
    clock = LockstepClock.from_dt_s(0.01)
    with (
        UdpEndpoint() as fc_ep,
        UdpEndpoint() as lead_ep,
        UdpEndpoint() as fol_ep,
        UdpEndpoint() as lead_truth_ep,
        UdpEndpoint() as fol_truth_ep,
    ):
        fc = Link(fc_ep, FC, 190, key)
        lead = Link(lead_ep, LEADER, 1, key)
        fol = Link(fol_ep, FOLLOWER, 1, key)
        lead_truth = Link(lead_truth_ep, LEADER, 1, key, link_id=1)
        fol_truth = Link(fol_truth_ep, FOLLOWER, 1, key, link_id=1)

        # vehicles announce themselves; the FC learns their addresses by sysid
        for link, agent in ((lead, LEADER), (fol, FOLLOWER)):
            link.send(
                [codec.encode_heartbeat(VehicleStatus(agent, False, FlightMode.HOLD))],
                fc_ep.address,
            )
        hello = collect(fc, lambda f: len(f) >= 2)
        assert {f.sysid for f in hello} == {LEADER, FOLLOWER}

        for k in range(3):
            t_us = clock.time_us(k)
            for agent in (LEADER, FOLLOWER):
                fc.send([codec.encode_tick(clock.tick(k, agent))], fc.address_of(agent))

            # leader: tick -> truth to its out-neighbour, absolute measurement to the FC
            (tick_in,) = collect(lead, lambda f: len(f) >= 1)
            tick = decode_inbound([tick_in]).of_type(Tick)[0]
            assert (tick.step, tick.t_us, tick.target_id) == (k, t_us, LEADER)
            truth_l = truth_of(LEADER, t_us)
            lead_truth.send(
                [codec.encode_truth(Truth(LEADER, t_us, truth_l))], fol_truth_ep.address
            )
            meas = LeaderMeasurement(LEADER, t_us, (0, 1, 2, 3), truth_l)
            lead.send(codec.encode_leader_measurement(meas), fc_ep.address)

            # follower: tick + in-neighbour truth -> relative measurement to the FC
            assert decode_inbound(collect(fol, lambda f: len(f) >= 1)).of_type(Tick)[0].step == k
            got = decode_inbound(collect(fol_truth, lambda f: len(f) >= 1)).of_type(Truth)
            assert [(g.agent_id, g.t_us) for g in got] == [(LEADER, t_us)]
            rel_values = got[0].derivs - truth_of(FOLLOWER, t_us)
            rel = RelativeMeasurement(FOLLOWER, LEADER, t_us, (0, 1, 2, 3), rel_values)
            fol.send([codec.encode_relative_measurement(rel)], fc_ep.address)

            # FC: both measurements, exactly as sent up to float32
            batch = decode_inbound(collect(fc, lambda f: len(f) >= 3))
            assert not batch.rejected and not batch.unhandled
            (lm,) = batch.of_type(LeaderMeasurement)
            (rm,) = batch.of_type(RelativeMeasurement)
            assert lm.t_us == rm.t_us == t_us
            np.testing.assert_array_equal(lm.values, codec.to_wire_precision(truth_l))
            np.testing.assert_array_equal(rm.values, codec.to_wire_precision(rel_values))
            # the follower saw float32 truth: its measurement is the float32 difference
            expected = codec.to_wire_precision(truth_l) - truth_of(FOLLOWER, t_us)
            np.testing.assert_array_equal(rm.values, codec.to_wire_precision(expected))

            # FC -> each vehicle: one datagram with setpoint pair and own estimate
            for agent, link in ((LEADER, lead), (FOLLOWER, fol)):
                ref = np.zeros((5, 3))
                ref[:4] = truth_of(agent, t_us + clock.dt_us)
                sp = Setpoint(agent, t_us, ref, yaw_rad=0.0)
                est = StateEstimate(agent, t_us, ref[0], ref[1], np.full(3, 0.01), np.ones(3))
                fc.send(
                    codec.encode_setpoint(sp) + [codec.encode_state_estimate(est)],
                    fc.address_of(agent),
                )
                batch: Decoded = decode_inbound(collect(link, lambda f: len(f) >= 3), own_id=agent)
                (sp_in,) = batch.of_type(Setpoint)
                (est_in,) = batch.of_type(StateEstimate)
                np.testing.assert_array_equal(sp_in.ref, codec.to_wire_precision(ref))
                np.testing.assert_array_equal(est_in.pos_m, codec.to_wire_precision(ref[0]))
                link.send([codec.encode_tick_ack(TickAck(agent, k, t_us))], fc_ep.address)

            acks = decode_inbound(collect(fc, lambda f: len(f) >= 2)).of_type(TickAck)
            assert sorted((a.agent_id, a.step) for a in acks) == [(LEADER, k), (FOLLOWER, k)]

        for link in (fc, lead, fol, lead_truth, fol_truth):
            assert link.stats().dropped == 0, link.stats()
        assert fc.stats(lead_ep.address).received == 1 + 3 * 3  # hello, then 2 + 1 per step
