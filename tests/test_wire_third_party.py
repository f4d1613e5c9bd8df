"""A station that knows only common.xml (pymavlink's shipped bindings) sees and flies a vehicle."""

import numpy as np
import pytest
from pymavlink.dialects.v20 import common

from mavwire import codec
from mavwire.domain import (
    ArmCommand,
    CommandAck,
    FlightMode,
    LeaderMeasurement,
    Setpoint,
    VehicleStatus,
)
from mavwire.endpoint import UdpEndpoint
from mavwire.frames import GeodeticOrigin
from mavwire.inbox import decode_inbound
from mavwire.link import Link, signing_timestamp
from mavwire.signing import SigningKey

GCS = ("127.0.0.1", 14550)


def station(key: SigningKey | None) -> common.MAVLink:
    """A plain pymavlink common.xml MAVLink as sysid 255, signing like mavutil.setup_signing."""
    m = common.MAVLink(None, 255, 190)
    m.robust_parsing = True
    if key is not None:
        m.signing.secret_key = key.secret
        m.signing.sign_outgoing = True
        m.signing.timestamp = signing_timestamp(1_765_000_000.0)
    return m


def test_common_station_parses_vehicle_frames_and_skips_mqs_ones() -> None:
    key = SigningKey.from_passphrase("third-party")
    with UdpEndpoint() as ep:
        vehicle = Link(ep, 2, 1, key, time_fn=lambda: 1_765_000_000.0)
        meas = LeaderMeasurement(2, 50_000, (0, 1, 2, 3), np.arange(12.0).reshape(4, 3))
        origin = GeodeticOrigin(47.0, 8.0, 400.0)
        data = vehicle.pack(
            [codec.encode_heartbeat(VehicleStatus(2, True, FlightMode.GUIDED))]
            + codec.encode_leader_measurement(meas)
            + [codec.encode_global_position(origin, 50_000, [0.0, 0.0, 5.0], [0.0, 0.0, 0.0])]
        )
    msgs = station(key).parse_buffer(data)
    kinds = [m.get_type() for m in msgs]
    assert kinds[0] == "HEARTBEAT" and kinds[1] == "LOCAL_POSITION_NED"
    assert kinds[2].startswith("UNKNOWN") and kinds[3] == "GLOBAL_POSITION_INT"
    hb, lpn, gpi = msgs[0], msgs[1], msgs[3]
    assert hb.type == common.MAV_TYPE_QUADROTOR and hb.get_srcSystem() == 2
    assert hb.base_mode & common.MAV_MODE_FLAG_SAFETY_ARMED
    assert (lpn.x, lpn.y, lpn.z) == (1.0, 0.0, -2.0)  # north = ENU y, down = -ENU z
    assert gpi.lat == 470_000_000 and gpi.relative_alt == 5000


def test_common_station_commands_a_vehicle_with_its_own_signing() -> None:
    key = SigningKey.from_passphrase("third-party")
    gcs = station(key)
    with UdpEndpoint() as ep:
        vehicle = Link(ep, 2, 1, key, time_fn=lambda: 1_765_000_000.0)
        arm = common.MAVLink_command_long_message(
            2, 1, common.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        )
        goto = common.MAVLink_set_position_target_local_ned_message(
            1234,
            2,
            1,
            common.MAV_FRAME_LOCAL_NED,
            0b1001_1111_1000,
            10,
            20,
            -5,
            0,
            0,
            0,
            0,
            0,
            0,
            0.0,
            0.0,
        )
        got = vehicle.parse_datagram(arm.pack(gcs) + goto.pack(gcs), GCS)
        assert vehicle.stats(GCS).received == 2 and vehicle.stats(GCS).dropped == 0
        batch = decode_inbound(got)
        assert batch.of_type(ArmCommand) == [ArmCommand(2, True, False)]
        (sp,) = batch.of_type(Setpoint)
        np.testing.assert_allclose(sp.ref[0], [20.0, 10.0, 5.0])
        assert sp.ref_valid[0].all() and not sp.ref_valid[1:].any()
        assert sp.yaw_rad == pytest.approx(np.pi / 2)  # NED yaw 0 (north)
        # the reply is a plain COMMAND_ACK the station reads
        ack = codec.encode_command_ack(
            CommandAck(2, 255, common.MAV_CMD_COMPONENT_ARM_DISARM, common.MAV_RESULT_ACCEPTED)
        )
        (back,) = gcs.parse_buffer(vehicle.pack([ack]))
        assert back.get_type() == "COMMAND_ACK" and back.result == common.MAV_RESULT_ACCEPTED
        assert gcs.signing.goodsig_count == 1
        # without the key the vehicle drops the station's frames
        stranger = station(SigningKey.from_passphrase("wrong"))
        assert vehicle.parse_datagram(arm.pack(stranger), GCS) == []
        assert vehicle.stats(GCS).bad_signature == 1
        assert vehicle.parse_datagram(arm.pack(station(None)), GCS) == []
        assert vehicle.stats(GCS).unsigned == 1
