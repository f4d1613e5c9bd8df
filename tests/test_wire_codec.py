"""Every message type round-trips codec -> signed bytes -> pymavlink parser -> codec."""

from collections.abc import Iterator, Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavwire import codec, frames
from mavwire.domain import (
    ArmCommand,
    Attitude,
    CommandAck,
    FlightMode,
    LandCommand,
    LeaderMeasurement,
    RelativeMeasurement,
    RepositionCommand,
    SetModeCommand,
    Setpoint,
    StateEstimate,
    TakeoffCommand,
    Tick,
    TickAck,
    Truth,
    VehicleStatus,
)
from mavwire.endpoint import UdpEndpoint
from mavwire.errors import DecodeError, EncodeError, UnsupportedError, WireError
from mavwire.frames import GeodeticOrigin
from mavwire.generated import mqs as mav
from mavwire.link import Link
from mavwire.signing import SigningKey

KEY = SigningKey.from_passphrase("test-codec")
FC_ID = 250


@pytest.fixture(scope="module")
def endpoints() -> Iterator[tuple[UdpEndpoint, UdpEndpoint]]:
    with UdpEndpoint() as a, UdpEndpoint() as b:
        yield a, b


def wire(endpoints, msgs: Sequence[mav.MAVLink_message], sender_id: int) -> list:
    """Pack ``msgs`` as ``sender_id`` in one signed datagram and parse it back."""
    tx = Link(endpoints[0], sender_id, 1, KEY)
    rx = Link(endpoints[1], FC_ID, 190, KEY)
    got = rx.parse_datagram(tx.pack(msgs), endpoints[0].address)
    assert [g.msg.get_type() for g in got] == [m.get_type() for m in msgs]
    assert all(g.sysid == sender_id for g in got)
    assert rx.stats().dropped == 0
    return [g.msg for g in got]


def bits_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


RNG = np.random.default_rng(20240601)


@pytest.mark.parametrize("orders", [(0, 1, 2, 3), (0,), (0, 1), (1, 3)])
def test_leader_measurement_round_trip_is_float32_rounding(endpoints, orders) -> None:
    values = RNG.normal(size=(len(orders), 3)) * 37.1
    m = LeaderMeasurement(2, 123_456_789, orders, values)
    lpn, hi = wire(endpoints, codec.encode_leader_measurement(m), sender_id=2)
    back = codec.decode_leader_measurement(lpn, hi)
    assert (back.agent_id, back.t_us, back.orders) == (2, 123_456_789, orders)
    assert bits_equal(back.values, codec.to_wire_precision(values))
    if 0 in orders:  # a common.xml station reads NED position straight from LOCAL_POSITION_NED
        p = values[orders.index(0)]
        assert (lpn.x, lpn.y, lpn.z) == pytest.approx((p[1], p[0], -p[2]), rel=1e-6)


@pytest.mark.parametrize("orders", [(0, 1, 2, 3), (0,), (0, 1)])
def test_relative_measurement_round_trip(endpoints, orders) -> None:
    values = RNG.normal(size=(len(orders), 3)) * 5.0
    m = RelativeMeasurement(4, 7, 10_000, orders, values)
    (msg,) = wire(endpoints, [codec.encode_relative_measurement(m)], sender_id=4)
    back = codec.decode_relative_measurement(msg)
    assert (back.agent_id, back.neighbour_id, back.t_us, back.orders) == (4, 7, 10_000, orders)
    assert bits_equal(back.values, codec.to_wire_precision(values))


finite32 = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, width=64)


@settings(max_examples=150, deadline=None)
@given(st.lists(finite32, min_size=12, max_size=12))
def test_decode_encode_equals_to_wire_precision_bit_for_bit(xs: list[float]) -> None:
    derivs = np.array(xs).reshape(4, 3)
    msg = codec.encode_truth(Truth(3, 0, derivs))
    parsed = mav.MAVLink(None, 3, 1).decode(bytearray(msg.pack(mav.MAVLink(None, 3, 1))))
    assert bits_equal(codec.decode_truth(parsed).derivs, codec.to_wire_precision(derivs))


def test_truth_round_trip(endpoints) -> None:
    derivs = RNG.normal(size=(4, 3))
    (msg,) = wire(endpoints, [codec.encode_truth(Truth(5, 990_000, derivs))], sender_id=5)
    back = codec.decode_truth(msg)
    assert (back.agent_id, back.t_us) == (5, 990_000)
    assert bits_equal(back.derivs, codec.to_wire_precision(derivs))


def test_tick_and_ack_round_trip(endpoints) -> None:
    tick = Tick(step=41, t_us=410_000, dt_us=10_000, target_id=0)
    (msg,) = wire(endpoints, [codec.encode_tick(tick)], sender_id=FC_ID)
    assert codec.decode_tick(msg) == tick
    ack = TickAck(agent_id=6, step=41, t_us=410_000)
    (msg,) = wire(endpoints, [codec.encode_tick_ack(ack)], sender_id=6)
    assert codec.decode_tick_ack(msg) == ack


def test_state_estimate_round_trip_as_odometry(endpoints) -> None:
    e = StateEstimate(
        3, 20_000, RNG.normal(size=3) * 50, RNG.normal(size=3), [1e-2, 2e-2, 3e-2], [1, 2, 3]
    )
    (msg,) = wire(endpoints, [codec.encode_state_estimate(e)], sender_id=FC_ID)
    assert msg.frame_id == mav.MAV_FRAME_LOCAL_NED and np.isnan(msg.q[0])
    back = codec.decode_state_estimate(msg, agent_id=3)
    assert back.t_us == 20_000
    for name in ("pos_m", "vel_m_s", "pos_var_m2", "vel_var_m2_s2"):
        assert bits_equal(getattr(back, name), codec.to_wire_precision(getattr(e, name))), name
    assert msg.pose_covariance[0] == pytest.approx(2e-2)  # NED x = north = ENU y


def test_setpoint_round_trip_all_orders(endpoints) -> None:
    ref = RNG.normal(size=(5, 3)) * 3.0
    sp = Setpoint(4, 1_230_000, ref, yaw_rad=2.9, yaw_rate_rad_s=-0.3)
    msgs = wire(endpoints, codec.encode_setpoint(sp), sender_id=FC_ID)
    assert msgs[0].type_mask == 0 and msgs[0].target_system == 4
    back = codec.decode_setpoint(*msgs)
    assert (back.agent_id, back.t_us) == (4, 1_230_000)
    assert bits_equal(back.ref, codec.to_wire_precision(ref))
    assert back.ref_valid.all()
    assert back.yaw_rad == codec.yaw_to_wire_precision(2.9)
    assert back.yaw_rate_rad_s == float(codec.to_wire_precision(-0.3))


def test_setpoint_partial_mask_round_trip(endpoints) -> None:
    valid = np.ones((5, 3), dtype=bool)
    valid[0, 2] = False  # keep current altitude
    valid[2] = False  # no acceleration feed-forward
    valid[4] = False  # no snap
    sp = Setpoint(8, 0, RNG.normal(size=(5, 3)), ref_valid=valid)
    msgs = wire(endpoints, codec.encode_setpoint(sp), sender_id=FC_ID)
    back = codec.decode_setpoint(*msgs)
    np.testing.assert_array_equal(back.ref_valid, valid)
    assert back.yaw_rad is None and back.yaw_rate_rad_s is None
    current = np.full((5, 3), 9.0)
    merged = back.merged_into(current)
    np.testing.assert_array_equal(merged[~valid], 9.0)
    assert bits_equal(merged[valid], codec.to_wire_precision(sp.ref[valid]))


def test_heartbeat_round_trip(endpoints) -> None:
    for armed in (False, True):
        for mode in FlightMode:
            s = VehicleStatus(2, armed, mode)
            (msg,) = wire(endpoints, [codec.encode_heartbeat(s)], sender_id=2)
            assert msg.type == mav.MAV_TYPE_QUADROTOR
            assert msg.autopilot == mav.MAV_AUTOPILOT_GENERIC
            assert bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED) == armed
            assert codec.decode_heartbeat(msg) == s


@pytest.mark.parametrize(
    "cmd",
    [
        ArmCommand(3, arm=True),
        ArmCommand(3, arm=False, force=True),
        TakeoffCommand(3, height_m=2.5),
        TakeoffCommand(3, height_m=10.0, yaw_rad=-1.25),
        SetModeCommand(3, FlightMode.GUIDED),
        SetModeCommand(3, FlightMode.HOLD),
        SetModeCommand(3, FlightMode.LAND),
        LandCommand(3),
    ],
)
def test_command_round_trip(endpoints, cmd) -> None:
    (msg,) = wire(endpoints, [codec.encode_command(cmd)], sender_id=FC_ID)
    back = codec.decode_command(msg)
    assert type(back) is type(cmd) and back.target_id == cmd.target_id
    if isinstance(cmd, TakeoffCommand):
        assert back.height_m == pytest.approx(cmd.height_m)
        assert (back.yaw_rad is None) == (cmd.yaw_rad is None)
        if cmd.yaw_rad is not None:
            assert back.yaw_rad == pytest.approx(cmd.yaw_rad, abs=1e-6)
    else:
        assert back == cmd


def test_set_mode_from_a_station_without_custom_modes() -> None:
    msg = mav.MAVLink_command_long_message(
        2, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_GUIDED_ARMED, 0, 0, 0, 0, 0, 0
    )
    assert codec.decode_command(msg) == SetModeCommand(2, FlightMode.GUIDED)


def test_the_plain_set_mode_message_follows_the_do_set_mode_rules() -> None:
    custom = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for base, mode, want in (
        (custom, int(FlightMode.GUIDED), FlightMode.GUIDED),
        (custom, int(FlightMode.HOLD), FlightMode.HOLD),
        (mav.MAV_MODE_GUIDED_ARMED, 0, FlightMode.GUIDED),
        (mav.MAV_MODE_FLAG_SAFETY_ARMED, 0, FlightMode.HOLD),
    ):
        msg = mav.MAVLink_set_mode_message(3, base, mode)
        assert codec.decode_set_mode(msg) == SetModeCommand(3, want)
    with pytest.raises(DecodeError, match="SET_MODE custom_mode=99"):
        codec.decode_set_mode(mav.MAVLink_set_mode_message(3, custom, 99))
    with pytest.raises(DecodeError, match="SET_MODE"):
        codec.decode_set_mode(mav.MAVLink_set_mode_message(0, custom, int(FlightMode.GUIDED)))


def test_nav_land_lands_where_it_is_and_refuses_a_landing_location() -> None:
    def land(*params: float) -> mav.MAVLink_message:
        p = list(params) + [0.0] * (7 - len(params))
        return mav.MAVLink_command_long_message(3, 1, mav.MAV_CMD_NAV_LAND, 0, *p)

    nan = float("nan")
    assert codec.decode_command(land(0, 0, 0, 0, 0, 0, 0)) == LandCommand(3)  # MAVProxy's `land`
    assert codec.decode_command(land(nan, nan, nan, nan, nan, nan, nan)) == LandCommand(3)  # MAVSDK
    for lat_lon in ((47.4, 0.0), (nan, 8.5)):
        with pytest.raises(UnsupportedError, match="landing at a location"):
            codec.decode_command(land(0, 0, 0, nan, *lat_lon))


ORIGIN = GeodeticOrigin(47.397742, 8.545594, 488.0)


def reposition(
    lat_deg: float, lon_deg: float, alt_m: float, frame: int = mav.MAV_FRAME_GLOBAL_INT, **kw
) -> mav.MAVLink_message:
    """COMMAND_INT DO_REPOSITION as MAVSDK's goto_location sends it (flags CHANGE_MODE)."""
    f = dict(param1=float("nan"), param2=1.0, param3=float("nan"), param4=0.0) | kw
    return mav.MAVLink_command_int_message(
        kw.get("target", 3), 1, frame, mav.MAV_CMD_DO_REPOSITION, 0, 0,
        f["param1"], f["param2"], f["param3"], f["param4"],
        int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), alt_m,
    )  # fmt: skip


def test_reposition_takes_a_global_position_to_the_local_frame() -> None:
    want = np.array([-2.0, 3.0, 4.0])  # ENU
    lat, lon, alt_amsl = frames.geodetic_from_enu(ORIGIN, want)
    for frame, alt in (
        (mav.MAV_FRAME_GLOBAL_INT, alt_amsl),
        (mav.MAV_FRAME_GLOBAL, alt_amsl),
        (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 4.0),
        (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, 4.0),
    ):
        cmd = codec.decode_command_int(reposition(lat, lon, alt, frame), ORIGIN)
        assert isinstance(cmd, RepositionCommand) and cmd.target_id == 3 and cmd.change_mode
        # 1e-7 deg of latitude is 1.1 cm, of longitude here 0.75 cm; altitude as float32
        np.testing.assert_allclose(cmd.pos_m, want, atol=6e-3)
    # 1 m north and east of the origin by the WGS-84 radii of curvature at 47.4 deg
    a, e2, phi = 6378137.0, 6.69437999014e-3, np.radians(ORIGIN.lat_deg)
    r_north = a * (1 - e2) / (1 - e2 * np.sin(phi) ** 2) ** 1.5 + ORIGIN.alt_m
    r_east = (a / np.sqrt(1 - e2 * np.sin(phi) ** 2) + ORIGIN.alt_m) * np.cos(phi)
    lat = ORIGIN.lat_deg + np.degrees(100.0 / r_north)
    lon = ORIGIN.lon_deg + np.degrees(100.0 / r_east)
    cmd = codec.decode_command_int(reposition(lat, lon, ORIGIN.alt_m), ORIGIN)
    np.testing.assert_allclose(cmd.pos_m, [100.0, 100.0, 0.0], atol=1e-2)
    for flags, change_mode in ((float("nan"), False), (0.0, False), (2.0, False), (3.0, True)):
        cmd = codec.decode_command_int(reposition(lat, lon, 500.0, param2=flags), ORIGIN)
        assert cmd.change_mode is change_mode


def test_reposition_refuses_what_it_cannot_fly_by_name() -> None:
    lat, lon = ORIGIN.lat_deg, ORIGIN.lon_deg
    for msg, err, match in (
        (reposition(lat, lon, float("nan")), DecodeError, "z \\(altitude, m\\)=nan"),
        (reposition(91.0, lon, 500.0), DecodeError, "not a latitude, longitude"),
        (reposition(lat, lon, 500.0, param2=4.0), DecodeError, "param2 \\(flags\\)=4.0"),
        (reposition(lat, lon, 500.0, param2=0.5), DecodeError, "param2 \\(flags\\)=0.5"),
        (reposition(lat, lon, 500.0, target=0), DecodeError, "target_id=0"),
        (reposition(lat, lon, 500.0, mav.MAV_FRAME_LOCAL_NED), UnsupportedError, "frame=1"),
    ):
        with pytest.raises(err, match=match):
            codec.decode_command_int(msg, ORIGIN)
    roi = mav.MAVLink_command_int_message(
        3, 1, mav.MAV_FRAME_GLOBAL_INT, mav.MAV_CMD_DO_SET_ROI_LOCATION, 0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    with pytest.raises(UnsupportedError, match="COMMAND_INT command=195 .* DO_REPOSITION only"):
        codec.decode_command_int(roi, ORIGIN)


def test_extended_sys_state_carries_the_landed_state(endpoints) -> None:
    for state in (mav.MAV_LANDED_STATE_ON_GROUND, mav.MAV_LANDED_STATE_LANDING):
        (msg,) = wire(endpoints, [codec.encode_extended_sys_state(state)], sender_id=2)
        assert (msg.landed_state, msg.vtol_state) == (state, mav.MAV_VTOL_STATE_UNDEFINED)
    with pytest.raises(EncodeError, match="landed_state=5"):
        codec.encode_extended_sys_state(mav.MAV_LANDED_STATE_ENUM_END)


def test_command_ack_round_trip(endpoints) -> None:
    ack = CommandAck(5, FC_ID, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_RESULT_ACCEPTED)
    (msg,) = wire(endpoints, [codec.encode_command_ack(ack)], sender_id=5)
    assert codec.decode_command_ack(msg) == ack


def test_global_position_round_trip_within_its_integer_resolution(endpoints) -> None:
    origin = GeodeticOrigin(-35.363261, 149.165230, 584.0)
    pos, vel = np.array([120.3, -45.6, 7.89]), np.array([1.23, -0.5, 0.25])
    msg = codec.encode_global_position(origin, 5_000_000, pos, vel, yaw_rad=0.3)
    (msg,) = wire(endpoints, [msg], sender_id=1)
    assert msg.relative_alt == 7890 and msg.alt == 591_890
    assert (msg.vx, msg.vy, msg.vz) == (-50, 123, -25)  # cm/s north, east, down
    back = codec.decode_global_position(msg, origin)
    assert back.t_us == 5_000_000
    np.testing.assert_allclose(back.pos_m[:2], pos[:2], atol=0.012)  # 1e-7 deg ~ 1.1 cm
    assert back.pos_m[2] == pytest.approx(pos[2], abs=5e-4)
    np.testing.assert_allclose(back.vel_m_s, vel, atol=5e-3)
    assert back.yaw_rad == pytest.approx(0.3, abs=1e-3)


def _lpn(**over: float) -> mav.MAVLink_message:
    f = dict(time_boot_ms=10, x=1.0, y=2.0, z=-3.0, vx=0.0, vy=0.0, vz=0.0) | over
    m = mav.MAVLink_local_position_ned_message(**f)
    return mav.MAVLink(None, 1, 1).decode(bytearray(m.pack(mav.MAVLink(None, 1, 1))))


def _hi(t_us: int = 10_000, valid: int = 0b11) -> mav.MAVLink_message:
    m = mav.MAVLink_mqs_leader_higher_order_message(t_us, valid, [0.0] * 3, [0.0] * 3)
    return mav.MAVLink(None, 1, 1).decode(bytearray(m.pack(mav.MAVLink(None, 1, 1))))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), 3e7])
def test_decode_rejects_non_finite_and_absurd_values(bad: float) -> None:
    with pytest.raises(DecodeError, match="leader 1: orders"):
        codec.decode_leader_measurement(_lpn(y=bad), _hi())


def test_decode_rejects_inconsistent_frames() -> None:
    with pytest.raises(DecodeError, match="time_boot_ms"):
        codec.decode_leader_measurement(_lpn(), _hi(t_us=20_000))
    with pytest.raises(DecodeError, match="valid_orders"):
        codec.decode_leader_measurement(_lpn(), _hi(valid=0))
    with pytest.raises(DecodeError, match="valid_orders"):
        codec.decode_leader_measurement(_lpn(), _hi(valid=0b10001))
    bad_tick = mav.MAVLink_mqs_tick_message(time_usec=5, step=1, dt_usec=10, target_system=0)
    with pytest.raises(DecodeError, match="step 1"):
        codec.decode_tick(bad_tick)
    with pytest.raises(WireError, match="expected a MQS_TICK"):
        codec.decode_tick(_lpn())
    cmd = mav.MAV_CMD_DO_REPOSITION  # a COMMAND_INT command: the error says so
    unsupported = mav.MAVLink_command_long_message(1, 1, cmd, 0, *[0.0] * 7)
    with pytest.raises(UnsupportedError, match=f"command={cmd} .* DO_REPOSITION as COMMAND_INT"):
        codec.decode_command(unsupported)


def test_relative_measurement_of_itself_is_rejected_on_decode(endpoints) -> None:
    msg = mav.MAVLink_mqs_relative_state_message(
        0, 4, 1, [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3
    )
    (parsed,) = wire(endpoints, [msg], sender_id=4)
    with pytest.raises(DecodeError, match="cannot measure itself"):
        codec.decode_relative_measurement(parsed)


def test_encode_refuses_what_the_wire_cannot_carry() -> None:
    with pytest.raises(EncodeError, match="Truth of agent 1.*exceed"):
        codec.encode_truth(Truth(1, 0, np.full((4, 3), 2e6)))
    with pytest.raises(EncodeError, match="time_boot_ms"):
        codec.encode_leader_measurement(LeaderMeasurement(1, 2**33 * 1000, (0,), np.zeros((1, 3))))
    valid = np.ones((5, 3), dtype=bool)
    valid[3, 0] = False
    with pytest.raises(EncodeError, match="all axes or none"):
        codec.encode_setpoint(Setpoint(1, 0, np.zeros((5, 3)), ref_valid=valid))


def test_domain_types_reject_bad_fields_by_name() -> None:
    with pytest.raises(WireError, match="agent_id=0"):
        LeaderMeasurement(0, 0, (0,), np.zeros((1, 3)))
    with pytest.raises(WireError, match="orders"):
        RelativeMeasurement(4, 1, 0, (1, 0), np.zeros((2, 3)))
    with pytest.raises(WireError, match=r"shape \(2, 3\)"):
        RelativeMeasurement(4, 1, 0, (0, 1), np.zeros((3, 3)))
    with pytest.raises(WireError, match="finite"):
        Truth(1, 0, np.full((4, 3), np.nan))
    with pytest.raises(WireError, match="t_us"):
        Tick(0, -1, 10)
    with pytest.raises(WireError, match="pos_var_m2"):
        StateEstimate(1, 0, np.zeros(3), np.zeros(3), [-1.0, 0, 0], np.zeros(3))
    with pytest.raises(ValueError):  # every wire error is a ValueError
        Tick(0, 0, 0)


def test_attitude_round_trip_and_frame_change(endpoints) -> None:
    rng = np.random.default_rng(11)
    for _ in range(20):
        euler = np.array(
            [rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)]
        )
        rates = rng.normal(size=3)
        a = Attitude(3, 40_000, euler, rates)
        (msg,) = wire(endpoints, [codec.encode_attitude(a)], sender_id=3)
        # the same attitude seen in NED/FRD: R_ned_frd = T R_enu_flu S
        r_ned = frames.ENU_TO_NED @ frames.rotation_zyx(*euler) @ frames.FLU_TO_FRD
        np.testing.assert_allclose(
            frames.rotation_zyx(msg.roll, msg.pitch, msg.yaw), r_ned, atol=1e-6
        )
        np.testing.assert_allclose(
            [msg.rollspeed, msg.pitchspeed, msg.yawspeed], rates * [1, -1, -1], rtol=1e-6
        )
        back = codec.decode_attitude(msg)
        assert back.t_us == 40_000 and back.agent_id == 3
        diff = [frames.wrap_angle_rad(x) for x in back.euler_rad - euler]
        np.testing.assert_allclose(diff, 0.0, atol=1e-6)
        assert bits_equal(back.rates_rad_s, codec.to_wire_precision(rates))


def test_odometry_from_other_sources_is_refused_by_name() -> None:
    e = StateEstimate(3, 0, np.zeros(3), np.zeros(3), np.ones(3), np.ones(3))
    unknown_cov = codec.encode_state_estimate(e)
    unknown_cov.pose_covariance = [float("nan")] + [0.0] * 20  # "unknown" per common.xml
    with pytest.raises(DecodeError, match="covariance"):
        codec.decode_state_estimate(unknown_cov, agent_id=3)
    body = codec.encode_state_estimate(e)
    body.child_frame_id = mav.MAV_FRAME_BODY_FRD
    with pytest.raises(UnsupportedError, match="child_frame_id=12"):
        codec.decode_state_estimate(body, agent_id=3)
    with pytest.raises(WireError, match="agent_id=0"):
        codec.decode_state_estimate(codec.encode_state_estimate(e), agent_id=0)


def test_commands_with_bad_parameters_are_refused_by_name() -> None:
    def long(command: int, *params: float, target: int = 2) -> mav.MAVLink_message:
        p = list(params) + [0.0] * (7 - len(params))
        return mav.MAVLink_command_long_message(target, 1, command, 0, *p)

    with pytest.raises(DecodeError, match="height_m=-1.0"):
        codec.decode_command(long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, -1.0))
    with pytest.raises(DecodeError, match="param1=0.5"):
        codec.decode_command(long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.5))
    with pytest.raises(DecodeError, match="param2=7"):
        codec.decode_command(long(mav.MAV_CMD_DO_SET_MODE, 1, 7))
    # MAVSDK's hold() on a non-ArduPilot autopilot: PX4's AUTO.LOITER (main 4, sub 3), not GUIDED
    with pytest.raises(DecodeError, match="param3 \\(custom sub-mode\\)=3;"):
        codec.decode_command(long(mav.MAV_CMD_DO_SET_MODE, 129, 4, 3))
    nan = float("nan")
    want = SetModeCommand(2, FlightMode.GUIDED)
    assert codec.decode_command(long(mav.MAV_CMD_DO_SET_MODE, 1, 4, nan, nan, nan, nan)) == want
    with pytest.raises(DecodeError, match="target_id=0"):  # broadcast arming is refused
        codec.decode_command(long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=0))


def test_frame_values_the_domain_types_refuse_are_decode_errors() -> None:
    m = mav.MAVLink_mqs_truth_message(2**64 - 1, [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3)
    parsed = mav.MAVLink(None, 0, 0).decode(bytearray(m.pack(mav.MAVLink(None, 2, 1))))
    with pytest.raises(DecodeError, match="decode_truth: Truth.t_us"):
        codec.decode_truth(parsed)
    anonymous = mav.MAVLink(None, 0, 0).decode(bytearray(m.pack(mav.MAVLink(None, 0, 1))))
    with pytest.raises(DecodeError, match="sender sysid 0"):
        codec.decode_truth(anonymous)
