"""SET_POSITION_TARGET_LOCAL_NED as a third-party station sends it: type_mask and each frame."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavwire import codec
from mavwire.domain import Setpoint, VehiclePose
from mavwire.errors import UnsupportedError, WireError
from mavwire.generated import mqs as mav

YAW_IGNORE = mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE
RATE_IGNORE = mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def sent(frame: int, mask: int, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), yaw=0.0, rate=0.0):
    """A SET_POSITION_TARGET_LOCAL_NED from sysid 255 to vehicle 2, through bytes."""
    m = mav.MAVLink_set_position_target_local_ned_message(
        7_000, 2, 1, frame, mask, *pos, *vel, *acc, yaw, rate
    )
    gcs = mav.MAVLink(None, 255, 190)
    return mav.MAVLink(None, 1, 1).decode(bytearray(m.pack(gcs)))


def test_local_ned_absolute_and_axis_mapping() -> None:
    sp = codec.decode_setpoint(
        sent(mav.MAV_FRAME_LOCAL_NED, 0, pos=(1, 2, -3), vel=(4, 5, 6), yaw=0.0, rate=0.25)
    )
    np.testing.assert_allclose(sp.ref[0], [2, 1, 3])  # east = y_ned, north = x_ned, up = -z
    np.testing.assert_allclose(sp.ref[1], [5, 4, -6])
    assert sp.yaw_rad == pytest.approx(np.pi / 2)  # NED yaw 0 = facing north = ENU psi 90 deg
    assert sp.yaw_rate_rad_s == pytest.approx(-0.25)  # clockwise in NED is negative in ENU
    assert sp.t_us == 7_000_000 and sp.agent_id == 2
    assert not sp.ref_valid[3:].any()  # no companion: jerk and snap keep current


def test_local_offset_ned_adds_the_current_position() -> None:
    here = VehiclePose(np.array([10.0, 20.0, 5.0]), yaw_rad=1.0)
    sp = codec.decode_setpoint(
        sent(mav.MAV_FRAME_LOCAL_OFFSET_NED, 0, pos=(1, 2, -3), vel=(1, 0, 0)), current=here
    )
    np.testing.assert_allclose(sp.ref[0], [12.0, 21.0, 8.0])
    np.testing.assert_allclose(sp.ref[1], [0.0, 1.0, 0.0])  # velocity stays in NED axes


def test_body_ned_rotates_rates_by_heading_but_not_position() -> None:
    facing_east = VehiclePose(np.array([3.0, 4.0, 5.0]), yaw_rad=0.0)
    sp = codec.decode_setpoint(
        sent(mav.MAV_FRAME_BODY_NED, 0, pos=(1, 2, -3), vel=(1, 0, 0), acc=(0, 1, 0)),
        current=facing_east,
    )
    np.testing.assert_allclose(sp.ref[0], [2, 1, 3])  # absolute, as LOCAL_NED
    np.testing.assert_allclose(sp.ref[1], [1, 0, 0], atol=1e-12)  # forward = east
    np.testing.assert_allclose(sp.ref[2], [0, -1, 0], atol=1e-12)  # right of east = south


def test_body_offset_ned_offsets_in_heading_axes_and_yaw_is_relative() -> None:
    facing_north = VehiclePose(np.array([10.0, 20.0, 5.0]), yaw_rad=np.pi / 2)
    sp = codec.decode_setpoint(
        sent(mav.MAV_FRAME_BODY_OFFSET_NED, RATE_IGNORE, pos=(2, 1, -1), yaw=0.5),
        current=facing_north,
    )
    np.testing.assert_allclose(sp.ref[0], [11.0, 22.0, 6.0], atol=1e-12)
    assert sp.yaw_rad == pytest.approx(np.pi / 2 - 0.5)  # turned 0.5 rad clockwise
    assert sp.yaw_rate_rad_s is None


def test_frames_agree_with_each_other_at_random_poses() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        here = VehiclePose(rng.normal(size=3) * 10, yaw_rad=rng.uniform(-np.pi, np.pi))
        off, vel = rng.normal(size=3), rng.normal(size=3)
        body = codec.decode_setpoint(
            sent(mav.MAV_FRAME_BODY_OFFSET_NED, 0, pos=off, vel=vel), current=here
        )
        yaw_ned = np.pi / 2 - here.yaw_rad
        c, s = np.cos(yaw_ned), np.sin(yaw_ned)
        r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        local = codec.decode_setpoint(
            sent(mav.MAV_FRAME_LOCAL_OFFSET_NED, 0, pos=r @ off, vel=r @ vel), current=here
        )
        np.testing.assert_allclose(body.ref, local.ref, atol=1e-5)
        absolute = here.pos_m + np.array([(r @ off)[1], (r @ off)[0], -(r @ off)[2]])
        np.testing.assert_allclose(local.ref[0], absolute, atol=1e-5)


@pytest.mark.parametrize(
    ("bit", "order", "enu_axis"),
    [
        (mav.POSITION_TARGET_TYPEMASK_X_IGNORE, 0, 1),
        (mav.POSITION_TARGET_TYPEMASK_Y_IGNORE, 0, 0),
        (mav.POSITION_TARGET_TYPEMASK_Z_IGNORE, 0, 2),
        (mav.POSITION_TARGET_TYPEMASK_VX_IGNORE, 1, 1),
        (mav.POSITION_TARGET_TYPEMASK_VY_IGNORE, 1, 0),
        (mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE, 1, 2),
        (mav.POSITION_TARGET_TYPEMASK_AX_IGNORE, 2, 1),
        (mav.POSITION_TARGET_TYPEMASK_AY_IGNORE, 2, 0),
        (mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE, 2, 2),
    ],
)
def test_each_ignore_bit_clears_exactly_its_component(bit: int, order: int, enu_axis: int) -> None:
    sp = codec.decode_setpoint(
        sent(mav.MAV_FRAME_LOCAL_NED, bit, pos=(1, 1, 1), vel=(1, 1, 1), acc=(1, 1, 1))
    )
    expected = np.zeros((5, 3), dtype=bool)
    expected[:3] = True
    expected[order, enu_axis] = False
    np.testing.assert_array_equal(sp.ref_valid, expected)
    assert sp.ref[order, enu_axis] == 0.0
    merged = sp.merged_into(np.full((5, 3), 42.0))
    assert merged[order, enu_axis] == 42.0


def test_position_only_mask_and_yaw_bits() -> None:
    # "go there facing yaw": velocity, acceleration and yaw rate ignored (0x9F8)
    mask = 0b1001_1111_1000
    sp = codec.decode_setpoint(sent(mav.MAV_FRAME_LOCAL_NED, mask, pos=(5, 6, -7), yaw=1.0))
    assert sp.ref_valid[0].all() and not sp.ref_valid[1:].any()
    assert sp.yaw_rad == pytest.approx(np.pi / 2 - 1.0) and sp.yaw_rate_rad_s is None
    sp = codec.decode_setpoint(sent(mav.MAV_FRAME_LOCAL_NED, YAW_IGNORE | RATE_IGNORE))
    assert sp.yaw_rad is None and sp.yaw_rate_rad_s is None


def test_unsupported_frames_bits_and_missing_pose_are_named() -> None:
    with pytest.raises(UnsupportedError, match="coordinate_frame=0.*LOCAL_NED"):
        codec.decode_setpoint(sent(mav.MAV_FRAME_GLOBAL, 0))
    with pytest.raises(UnsupportedError, match="FORCE_SET"):
        codec.decode_setpoint(sent(mav.MAV_FRAME_LOCAL_NED, mav.POSITION_TARGET_TYPEMASK_FORCE_SET))
    for frame in (
        mav.MAV_FRAME_LOCAL_OFFSET_NED,
        mav.MAV_FRAME_BODY_NED,
        mav.MAV_FRAME_BODY_OFFSET_NED,
    ):
        with pytest.raises(WireError, match="current pose"):
            codec.decode_setpoint(sent(frame, 0))
    here = VehiclePose(np.zeros(3), 0.0)
    with pytest.raises(UnsupportedError, match="horizontal axis"):
        codec.decode_setpoint(
            sent(mav.MAV_FRAME_BODY_NED, mav.POSITION_TARGET_TYPEMASK_VX_IGNORE), current=here
        )
    with pytest.raises(WireError, match="non-finite"):
        codec.decode_setpoint(sent(mav.MAV_FRAME_LOCAL_NED, 0, vel=(float("nan"), 0, 0)))


def test_companion_message_must_match() -> None:
    sp = sent(mav.MAV_FRAME_LOCAL_NED, 0)
    hi = mav.MAVLink_mqs_setpoint_higher_order_message(
        7_000_500, 3, 1, 0b11000, [0.0] * 3, [0.0] * 3
    )
    with pytest.raises(WireError, match="target 3"):
        codec.decode_setpoint(sp, hi)
    hi = mav.MAVLink_mqs_setpoint_higher_order_message(
        8_000_000, 2, 1, 0b11000, [0.0] * 3, [0.0] * 3
    )
    with pytest.raises(WireError, match="time_boot_ms"):
        codec.decode_setpoint(sp, hi)
    hi = mav.MAVLink_mqs_setpoint_higher_order_message(
        7_000_500, 2, 1, 0b11000, [1.0, 0, 0], [0.0] * 3
    )
    back = codec.decode_setpoint(sp, hi)
    assert back.t_us == 7_000_500 and back.ref_valid[3:].all()
    np.testing.assert_allclose(back.ref[3], [0.0, 1.0, 0.0])


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.booleans(), min_size=9, max_size=9),
    st.booleans(),
    st.booleans(),
    st.one_of(st.none(), st.floats(-3.0, 3.0)),
    st.integers(0, 2**31),
)
def test_random_masks_round_trip_through_encode_and_decode(
    low: list[bool], jerk: bool, snap: bool, yaw: float | None, seed: int
) -> None:
    valid = np.zeros((5, 3), dtype=bool)
    valid[:3] = np.array(low).reshape(3, 3)
    valid[3], valid[4] = jerk, snap
    ref = np.random.default_rng(seed).normal(size=(5, 3))
    sp = Setpoint(6, 90_000, ref, yaw_rad=yaw, ref_valid=valid)
    gcs = mav.MAVLink(None, 250, 190)
    parsed = [
        mav.MAVLink(None, 6, 1).decode(bytearray(m.pack(gcs))) for m in codec.encode_setpoint(sp)
    ]
    back = codec.decode_setpoint(*parsed)
    np.testing.assert_array_equal(back.ref_valid, valid)
    assert back.ref.tobytes() == codec.to_wire_precision(np.where(valid, ref, 0.0)).tobytes()
    assert back.yaw_rad == (None if yaw is None else codec.yaw_to_wire_precision(yaw))
