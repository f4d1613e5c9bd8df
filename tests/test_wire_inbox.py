"""decode_inbound pairs companions by sender, keeps rejects and unhandled frames apart."""

import numpy as np

from mavwire import codec
from mavwire.domain import LeaderMeasurement, Setpoint, StateEstimate, VehiclePose
from mavwire.generated import mqs as mav
from mavwire.inbox import decode_inbound
from mavwire.link import Inbound

A, B = ("127.0.0.1", 1001), ("127.0.0.1", 1002)


def inbound(msg: mav.MAVLink_message, sysid: int, addr=A) -> Inbound:
    parsed = mav.MAVLink(None, 0, 0).decode(bytearray(msg.pack(mav.MAVLink(None, sysid, 1))))
    return Inbound(parsed, sysid, 1, addr)


def leader_frames(agent: int, x: float, addr) -> list[Inbound]:
    m = LeaderMeasurement(agent, 30_000, (0, 1), [[x, 0.0, 0.0], [0.0, 0.0, 0.0]])
    return [inbound(f, agent, addr) for f in codec.encode_leader_measurement(m)]


def test_interleaved_leaders_pair_by_sender() -> None:
    l1, l2 = leader_frames(1, 1.0, A), leader_frames(2, 2.0, B)
    batch = decode_inbound([l1[0], l2[0], l2[1], l1[1]])
    got = {m.agent_id: m.values[0, 0] for m in batch.of_type(LeaderMeasurement)}
    assert got == {1: 1.0, 2: 2.0} and not batch.rejected and not batch.unhandled


def test_rejects_and_unhandled_do_not_hide_good_frames() -> None:
    lone = leader_frames(1, 1.0, A)[0]  # a plain position report, no companion
    param = inbound(mav.MAVLink_param_request_list_message(4, 1), 255)
    bad = inbound(mav.MAVLink_mqs_tick_message(5, 1, 10, 0), 250)  # time != step * dt
    odom = inbound(
        codec.encode_state_estimate(
            StateEstimate(4, 0, np.ones(3), np.zeros(3), np.ones(3), np.ones(3))
        ),
        250,
    )
    batch = decode_inbound([lone, param, bad, odom], own_id=4)
    assert [f.msg.get_type() for f in batch.unhandled] == [
        "LOCAL_POSITION_NED",
        "PARAM_REQUEST_LIST",
    ]
    assert [(f.msg.get_type(), "step 1" in str(e)) for f, e in batch.rejected] == [
        ("MQS_TICK", True)
    ]
    assert len(batch.of_type(StateEstimate)) == 1
    # ODOMETRY names no target: without own_id it cannot be decoded
    assert [f.msg.get_type() for f in decode_inbound([odom]).unhandled] == ["ODOMETRY"]


def test_setpoint_without_companion_and_offset_frame_needs_pose() -> None:
    m = mav.MAVLink_set_position_target_local_ned_message(
        1, 3, 1, mav.MAV_FRAME_LOCAL_OFFSET_NED, 0, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    f = inbound(m, 255)
    batch = decode_inbound([f])
    assert len(batch.rejected) == 1 and "current pose" in str(batch.rejected[0][1])
    batch = decode_inbound([f], pose=VehiclePose(np.array([5.0, 0.0, 0.0]), 0.0))
    (sp,) = batch.of_type(Setpoint)
    np.testing.assert_allclose(sp.ref[0], [5.0, 1.0, 0.0])
    assert not sp.ref_valid[3:].any()
