"""The standalone vehicle's flight logic without sockets: ground, commands, setpoint semantics."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.scenario import load_scenario
from mavwire.domain import (
    ArmCommand,
    FlightMode,
    LandCommand,
    RepositionCommand,
    SetModeCommand,
    Setpoint,
    TakeoffCommand,
)
from mavwire.frames import GeodeticOrigin
from mavwire.generated import mqs as mav
from vehicle_sim.standalone import LAND_SPEED_M_S, Autopilot, StandaloneConfig, StandaloneError

SC = load_scenario(None)
ID = 3


def config(**kw) -> StandaloneConfig:
    args = dict(
        agent_id=ID,
        params=SC.quad,
        gains=SC.gains,
        yaw_gains=SC.yaw_gains,
        dt_s=SC.dt_s,
        station_addr=("127.0.0.1", 1),
        origin=GeodeticOrigin(47.0, 8.0, 400.0),
        start_xy_m=(1.0, -2.0),
    )
    return StandaloneConfig(**(args | kw))


def fly(p: Autopilot, seconds: float) -> None:
    for _ in range(int(round(seconds / p.cfg.dt_s))):
        p.advance()


def airborne(height_m: float = 2.0) -> Autopilot:
    p = Autopilot(config())
    assert p.command(SetModeCommand(ID, FlightMode.GUIDED)) == mav.MAV_RESULT_ACCEPTED
    assert p.command(ArmCommand(ID, True)) == mav.MAV_RESULT_ACCEPTED
    assert p.command(TakeoffCommand(ID, height_m)) == mav.MAV_RESULT_ACCEPTED
    fly(p, 8.0)
    return p


def setpoint(ref, valid) -> Setpoint:
    return Setpoint(ID, 0, np.asarray(ref, float), None, None, np.asarray(valid, bool))


def test_a_landed_vehicle_sits_on_the_ground_armed_or_not() -> None:
    p = Autopilot(config())
    assert (p.armed, p.mode, p.landed) == (False, FlightMode.HOLD, True)
    fly(p, 1.0)
    assert p.command(ArmCommand(ID, True)) == mav.MAV_RESULT_ACCEPTED
    fly(p, 1.0)  # armed but no takeoff: rotors idle, nothing moves
    assert p.step == 200
    np.testing.assert_array_equal(p.x[0, :3], [1.0, -2.0, 0.0])
    assert p.x[0, 3:6].tolist() == [0.0, 0.0, 0.0] and p.x[0, 12] == 0.0
    assert np.array_equal(p.truth()[1:], np.zeros((3, 3)))  # the ground holds it: no -g


def test_takeoff_is_denied_unless_armed_and_landed() -> None:
    p = Autopilot(config())
    denied = mav.MAV_RESULT_DENIED
    assert p.command(TakeoffCommand(ID, 2.0)) == denied  # disarmed, HOLD
    p.command(SetModeCommand(ID, FlightMode.GUIDED))
    assert p.command(TakeoffCommand(ID, 2.0)) == denied  # disarmed, GUIDED
    p.command(ArmCommand(ID, True))
    assert p.command(TakeoffCommand(ID, 2.0)) == mav.MAV_RESULT_ACCEPTED
    assert p.command(TakeoffCommand(ID, 3.0)) == denied  # already flying


def test_takeoff_in_hold_climbs_and_holds_there_ignoring_setpoints() -> None:
    """ArduCopter takes a user takeoff in LOITER (our HOLD) as in GUIDED; a station with no
    custom modes (MAVSDK on a GENERIC autopilot) arms and takes off without a mode change."""
    p = Autopilot(config())
    assert p.landed_state() == mav.MAV_LANDED_STATE_ON_GROUND
    assert p.command(ArmCommand(ID, True)) == mav.MAV_RESULT_ACCEPTED
    assert p.command(TakeoffCommand(ID, 2.5)) == mav.MAV_RESULT_ACCEPTED
    assert p.mode == FlightMode.HOLD and p.landed_state() == mav.MAV_LANDED_STATE_IN_AIR
    fly(p, 2.0)
    assert not p.setpoint(setpoint([[9.0, 9.0, 9.0], *[[0.0] * 3] * 4], [[True] * 3] * 5))
    fly(p, 6.0)
    np.testing.assert_allclose(p.x[0, :3], [1.0, -2.0, 2.5], atol=5e-3)
    np.testing.assert_allclose(p.x[0, 3:6], 0.0, atol=5e-3)


def test_takeoff_climbs_to_the_height_above_its_ground_point() -> None:
    p = airborne(2.5)
    assert not p.landed
    np.testing.assert_allclose(p.x[0, :3], [1.0, -2.0, 2.5], atol=5e-3)
    np.testing.assert_allclose(p.x[0, 3:6], 0.0, atol=5e-3)


def test_disarming_in_the_air_needs_force_and_then_falls_to_the_ground() -> None:
    p = airborne(3.0)
    assert p.command(ArmCommand(ID, False)) == mav.MAV_RESULT_DENIED
    assert p.armed
    assert p.command(ArmCommand(ID, False, force=True)) == mav.MAV_RESULT_ACCEPTED
    fly(p, 0.5)
    # free fall for 0.5 s from 3 m: 1.23 m down (forward Euler, within one step's error)
    assert 3.0 - 0.5 * 9.81 * 0.25 - 0.06 < p.x[0, 2] < 3.0 - 0.5 * 9.81 * 0.25 + 0.06
    fly(p, 1.0)
    assert p.landed and p.x[0, 2] == 0.0 and p.x[0, 5] == 0.0
    fly(p, 1.0)
    assert p.x[0, 2] == 0.0  # no falling through the ground


def test_hold_ignores_setpoints_and_keeps_its_place() -> None:
    p = airborne()
    p.command(SetModeCommand(ID, FlightMode.HOLD))
    here = p.x[0, :3].copy()
    assert not p.setpoint(setpoint([[9.0, 9.0, 9.0], *[[0.0] * 3] * 4], [[True] * 3] * 5))
    fly(p, 2.0)
    np.testing.assert_allclose(p.x[0, :3], here, atol=1e-2)


def test_position_setpoint_is_reached_and_ignored_orders_get_no_feed_forward() -> None:
    p = airborne()
    p.ref[1] = [0.3, 0.0, 0.0]  # a stale velocity reference must not survive a position target
    valid = [[True] * 3, [False] * 3, [False] * 3, [False] * 3, [False] * 3]
    assert p.setpoint(setpoint([[4.0, 1.0, 3.0], *[[0.0] * 3] * 4], valid))
    assert np.array_equal(p.ref[1:], np.zeros((4, 3)))
    fly(p, 10.0)
    np.testing.assert_allclose(p.x[0, :3], [4.0, 1.0, 3.0], atol=1e-2)


def test_velocity_setpoint_moves_the_reference_from_where_the_vehicle_is() -> None:
    p = airborne()
    start = p.x[0, :3].copy()
    valid = [[False] * 3, [True, True, False], [False] * 3, [False] * 3, [False] * 3]
    assert p.setpoint(setpoint([[0.0] * 3, [0.5, -0.25, 0.0], *[[0.0] * 3] * 3], valid))
    fly(p, 6.0)
    # the reference integrates the velocity; the vehicle follows it (z untouched)
    np.testing.assert_allclose(p.ref[0, :2], start[:2] + 6.0 * np.array([0.5, -0.25]), atol=1e-9)
    np.testing.assert_allclose(p.x[0, 3:5], [0.5, -0.25], atol=1e-2)
    assert abs(p.x[0, 2] - start[2]) < 1e-2


def test_a_reference_on_the_ground_lands_and_idles_the_rotors() -> None:
    p = airborne()
    valid = [[False, False, True], *[[False] * 3] * 4]
    assert p.setpoint(setpoint([[0.0, 0.0, 0.0], *[[0.0] * 3] * 4], valid))
    fly(p, 10.0)
    assert p.landed and p.x[0, 2] == 0.0 and p.x[0, 12] == 0.0
    assert not p.setpoint(setpoint([[0.0, 0.0, 5.0], *[[0.0] * 3] * 4], [[True] * 3] * 5))


def test_land_descends_at_the_land_speed_and_disarms_back_in_hold_at_touchdown() -> None:
    p = airborne(3.0)
    valid = [[True] * 3, *[[False] * 3] * 4]
    assert p.setpoint(setpoint([[2.0, -1.0, 3.0], *[[0.0] * 3] * 4], valid))
    fly(p, 8.0)
    z0 = p.x[0, 2]
    assert abs(z0 - 3.0) < 1e-3
    assert p.command(LandCommand(ID)) == mav.MAV_RESULT_ACCEPTED
    assert p.mode == FlightMode.LAND and p.landed_state() == mav.MAV_LANDED_STATE_LANDING
    assert not p.setpoint(setpoint([[9.0, 9.0, 9.0], *[[0.0] * 3] * 4], [[True] * 3] * 5))
    fly(p, 3.0)
    # the reference went down LAND_SPEED_M_S for 3 s (to round-off); the vehicle follows it
    assert p.ref[0, 2] == pytest.approx(z0 - 3.0 * LAND_SPEED_M_S, abs=1e-9)
    assert abs(p.x[0, 2] - p.ref[0, 2]) < 0.05
    np.testing.assert_allclose(p.x[0, :2], [2.0, -1.0], atol=1e-2)
    assert p.command(LandCommand(ID)) == mav.MAV_RESULT_ACCEPTED  # again: the same descent
    assert p.ref[0, 2] == pytest.approx(z0 - 3.0 * LAND_SPEED_M_S, abs=1e-9)
    fly(p, 1.5)
    assert p.x[0, 5] == pytest.approx(-LAND_SPEED_M_S, abs=0.02)  # settled on the descent rate
    fly(p, 1.0)  # 3 m at 0.5 m/s: the reference reaches the ground at 6 s, not before
    assert not p.landed and p.armed and p.mode == FlightMode.LAND
    fly(p, 1.0)
    assert p.landed and not p.armed and p.mode == FlightMode.HOLD
    assert p.landed_state() == mav.MAV_LANDED_STATE_ON_GROUND
    assert p.x[0, 2] == 0.0 and p.x[0, 12] == 0.0  # on the ground, rotors idle
    np.testing.assert_allclose(p.x[0, :2], [2.0, -1.0], atol=1e-2)
    # back as it started: it arms and takes off again in HOLD
    assert p.command(ArmCommand(ID, True)) == mav.MAV_RESULT_ACCEPTED
    assert p.command(TakeoffCommand(ID, 1.0)) == mav.MAV_RESULT_ACCEPTED


def test_land_on_the_ground_disarms_and_another_mode_ends_a_landing() -> None:
    p = Autopilot(config())
    p.command(SetModeCommand(ID, FlightMode.GUIDED))
    p.command(ArmCommand(ID, True))
    assert p.command(SetModeCommand(ID, FlightMode.LAND)) == mav.MAV_RESULT_ACCEPTED
    assert (p.armed, p.mode, p.landed) == (False, FlightMode.HOLD, True)
    p = airborne(3.0)
    assert p.command(SetModeCommand(ID, FlightMode.LAND)) == mav.MAV_RESULT_ACCEPTED
    assert p.mode == FlightMode.LAND
    fly(p, 2.0)
    assert p.command(SetModeCommand(ID, FlightMode.GUIDED)) == mav.MAV_RESULT_ACCEPTED
    here = p.x[0, :3].copy()
    assert 1.5 < here[2] < 2.5 and (p.lowest == 0).all()
    np.testing.assert_array_equal(p.ref[0], here)
    np.testing.assert_array_equal(p.ref[1:], np.zeros((4, 3)))
    fly(p, 8.0)  # it stopped descending and holds where it was when LAND ended
    assert not p.landed and p.armed
    np.testing.assert_allclose(p.x[0, :3], here, atol=1e-2)


def test_reposition_needs_armed_airborne_and_guided_or_its_change_mode_flag() -> None:
    denied, accepted = mav.MAV_RESULT_DENIED, mav.MAV_RESULT_ACCEPTED
    p = Autopilot(config())
    p.command(SetModeCommand(ID, FlightMode.GUIDED))
    p.command(ArmCommand(ID, True))
    assert p.command(RepositionCommand(ID, [0.0, 0.0, 3.0], change_mode=True)) == denied  # landed
    p = airborne(2.0)
    assert p.command(RepositionCommand(ID, [3.0, 0.5, 4.0])) == accepted
    fly(p, 10.0)
    np.testing.assert_allclose(p.x[0, :3], [3.0, 0.5, 4.0], atol=1e-2)
    np.testing.assert_allclose(p.x[0, 3:6], 0.0, atol=1e-2)
    p.command(SetModeCommand(ID, FlightMode.HOLD))
    assert p.command(RepositionCommand(ID, [0.0, 0.0, 2.0])) == denied  # HOLD, no flag
    assert p.mode == FlightMode.HOLD
    assert p.command(RepositionCommand(ID, [0.0, 0.0, 2.0], change_mode=True)) == accepted
    assert p.mode == FlightMode.GUIDED
    fly(p, 10.0)
    np.testing.assert_allclose(p.x[0, :3], [0.0, 0.0, 2.0], atol=1e-2)
    p.command(ArmCommand(ID, False, force=True))
    assert p.command(RepositionCommand(ID, [0.0, 0.0, 2.0], change_mode=True)) == denied


def test_telemetry_reports_the_landed_state() -> None:
    p = Autopilot(config())
    states = []
    for step, seconds in (
        (lambda: None, 0.1),
        (lambda: (p.command(ArmCommand(ID, True)), p.command(TakeoffCommand(ID, 1.0))), 3.0),
        (lambda: p.command(LandCommand(ID)), 0.1),
    ):
        step()
        fly(p, seconds)
        (ess,) = [m for m in p.telemetry() if m.get_type() == "EXTENDED_SYS_STATE"]
        assert ess.vtol_state == mav.MAV_VTOL_STATE_UNDEFINED
        states.append(ess.landed_state)
    assert states == [
        mav.MAV_LANDED_STATE_ON_GROUND,
        mav.MAV_LANDED_STATE_IN_AIR,
        mav.MAV_LANDED_STATE_LANDING,
    ]


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"agent_id": 250}, "agent_id"),
        ({"agent_id": 0}, "agent_id"),
        ({"speedup": 0.0}, "speedup"),
        ({"speedup": float("inf")}, "speedup"),
        ({"telemetry_hz": -1.0}, "telemetry_hz"),
        ({"bind_port": 70000}, "bind_port"),
        ({"start_xy_m": (float("nan"), 0.0)}, "start_xy_m"),
    ],
)
def test_bad_settings_name_the_field(kw, field) -> None:
    with pytest.raises(StandaloneError, match=field):
        config(**kw)
    assert issubclass(StandaloneError, ValueError)
