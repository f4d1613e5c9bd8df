"""MAVSDK flies a standalone `mqs vehicle`: arm, takeoff, goto, land, as its users write it.

The `mavsdk` package (≥ 4) is MAVSDK's C++ library in-process (ctypes; there is no
mavsdk_server since 4.0) with an asyncio API. It listens as a ground station, finds the vehicle
by its HEARTBEAT (autopilot GENERIC: MAVSDK's standard-MAVLink path, no PX4 or ArduPilot
custom modes) and flies it with Action: arm, takeoff (NAV_TAKEOFF, the vehicle in HOLD),
goto_location (DO_REPOSITION as COMMAND_INT, CHANGE_MODE) and land (NAV_LAND). MAVSDK's
Telemetry watches: GLOBAL_POSITION_INT (position), LOCAL_POSITION_NED (position_velocity_ned),
EXTENDED_SYS_STATE (in_air, landed_state), HEARTBEAT (armed). The goto target is computed
here from HOME_POSITION with the WGS-84 radii, not with mqs's own conversion. Every wait is
bounded; the vehicle process and MAVSDK's instance end whatever happens.
"""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys

import pytest
from test_third_party_station import start_vehicle, stop

from gcs.sitl.launcher import free_udp_ports

pytestmark = pytest.mark.requires("mavsdk")

SYSID = 6
TAKEOFF_M = 2.5
GOTO_NED_M = (3.0, -2.0, -4.0)  # north, east, down of home
TOL_M = 0.05


def wgs84_offset_deg(lat_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """(dlat, dlon) in degrees of a small north/east offset at ``lat_deg``: the meridian and
    prime-vertical radii of curvature of the WGS-84 ellipsoid."""
    a, f = 6378137.0, 1.0 / 298.257223563
    e2 = f * (2.0 - f)
    s2 = math.sin(math.radians(lat_deg)) ** 2
    r_meridian = a * (1.0 - e2) / (1.0 - e2 * s2) ** 1.5
    r_prime = a / math.sqrt(1.0 - e2 * s2)
    dlat = math.degrees(north_m / r_meridian)
    dlon = math.degrees(east_m / (r_prime * math.cos(math.radians(lat_deg))))
    return dlat, dlon


async def until(subscription, pred, seconds: float, what: str):
    """The first value of a MAVSDK subscription (an async generator) that ``pred`` accepts;
    AssertionError naming ``what`` and the last value seen after ``seconds``."""
    last = None
    try:
        async with asyncio.timeout(seconds):
            async for value in subscription:
                last = value
                if pred(value):
                    return value
    except TimeoutError:
        pass
    finally:
        await subscription.aclose()  # unsubscribes
    raise AssertionError(f"no {what} within {seconds} s; last: {last}")


@pytest.fixture
def vehicle():
    port = free_udp_ports(1)[0]
    proc = start_vehicle(port, "--no-signing", sysid=SYSID)
    try:
        yield port, proc
    finally:
        err = stop(proc)
        print(err, file=sys.stderr)  # shown by pytest when the test fails


async def fly(port: int, proc: subprocess.Popen) -> None:
    from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:  # destroyed on the way out, whatever happens
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        # a cold numba cache compiles the vehicle's controller before its first HEARTBEAT
        system = await mavsdk.first_autopilot(timeout_s=90.0)
        assert system is not None, "MAVSDK found no autopilot within 90 s"
        assert await system.get_system_id() == SYSID
        assert await system.autopilot_type() == Autopilot.GENERIC
        action, telemetry = ActionAsync(system), TelemetryAsync(system)

        home = await until(
            telemetry.subscribe_home(), lambda h: h.latitude_deg != 0.0, 15.0, "HOME_POSITION"
        )
        await until(telemetry.subscribe_in_air(), lambda a: not a, 10.0, "in_air False")
        await until(telemetry.subscribe_armed(), lambda a: not a, 10.0, "disarmed")

        await action.set_takeoff_altitude(TAKEOFF_M)
        await action.arm()
        await until(telemetry.subscribe_armed(), bool, 10.0, "armed")
        await action.takeoff()
        await until(telemetry.subscribe_in_air(), bool, 10.0, "in_air")
        at_height = await until(
            telemetry.subscribe_position(),
            lambda p: abs(p.relative_altitude_m - TAKEOFF_M) < TOL_M,
            30.0,
            f"relative altitude {TAKEOFF_M} m",
        )
        assert abs(at_height.latitude_deg - home.latitude_deg) < 1e-6  # straight up
        assert abs(at_height.longitude_deg - home.longitude_deg) < 1e-6

        north, east, down = GOTO_NED_M
        dlat, dlon = wgs84_offset_deg(home.latitude_deg, north, east)
        lat, lon = home.latitude_deg + dlat, home.longitude_deg + dlon
        await action.goto_location(lat, lon, home.absolute_altitude_m - down, float("nan"))
        there = await until(
            telemetry.subscribe_position_velocity_ned(),
            lambda pv: (
                abs(pv.position.north_m - north) < TOL_M
                and abs(pv.position.east_m - east) < TOL_M
                and abs(pv.position.down_m - down) < TOL_M
            ),
            40.0,
            f"LOCAL_POSITION_NED at {GOTO_NED_M}",
        )
        v = there.velocity
        assert math.hypot(v.north_m_s, v.east_m_s, v.down_m_s) < 0.5  # arrived, not passing
        pos = await telemetry.position()
        assert abs(pos.latitude_deg - lat) < 1e-6 and abs(pos.longitude_deg - lon) < 1e-6
        assert abs(pos.relative_altitude_m + down) < 2 * TOL_M

        await action.land()
        await until(
            telemetry.subscribe_landed_state(),
            lambda s: s == LandedState.LANDING,
            10.0,
            "landed_state LANDING",
        )
        await until(
            telemetry.subscribe_landed_state(),
            lambda s: s == LandedState.ON_GROUND,
            40.0,
            "landed_state ON_GROUND",
        )
        await until(telemetry.subscribe_armed(), lambda a: not a, 10.0, "disarmed after landing")
        assert not await telemetry.in_air()
        down_here = await until(
            telemetry.subscribe_position_velocity_ned(),
            lambda pv: pv.position.down_m == 0.0,
            5.0,
            "LOCAL_POSITION_NED on the ground",
        )
        assert abs(down_here.position.north_m - north) < TOL_M  # it landed below the goto
        assert abs(down_here.position.east_m - east) < TOL_M
        assert proc.poll() is None, "the vehicle process ended during the flight"


def test_mavsdk_arms_takes_off_goes_to_a_location_and_lands(vehicle) -> None:
    port, proc = vehicle
    asyncio.run(asyncio.wait_for(fly(port, proc), timeout=240.0))
