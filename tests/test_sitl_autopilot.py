"""The standalone vehicle's flight logic without sockets: ground, commands, setpoint semantics."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.scenario import load_scenario
from mavwire.domain import ArmCommand, FlightMode, SetModeCommand, Setpoint, TakeoffCommand
from mavwire.frames import GeodeticOrigin
from mavwire.generated import mqs as mav
from vehicle_sim.standalone import Autopilot, StandaloneConfig, StandaloneError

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
    assert p.command(ArmCommand(ID, True)) == mav.MAV_RESULT_ACCEPTED
    assert p.command(TakeoffCommand(ID, 2.5)) == mav.MAV_RESULT_ACCEPTED
    assert p.mode == FlightMode.HOLD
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
