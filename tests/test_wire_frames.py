"""ENU <-> NED, FLU <-> FRD, Euler angles and geodetic conversions, both ways."""

import numpy as np
import pytest

from mavwire import frames
from mavwire.errors import WireError


def test_enu_ned_named_axes_both_ways() -> None:
    east, north, up = 1.0, 2.0, 3.0
    ned = frames.enu_to_ned([east, north, up])
    np.testing.assert_array_equal(ned, [north, east, -up])
    np.testing.assert_array_equal(frames.ned_to_enu(ned), [east, north, up])
    np.testing.assert_array_equal(frames.ENU_TO_NED @ [east, north, up], ned)


def test_enu_ned_and_flu_frd_are_exact_involutions_on_stacks() -> None:
    rng = np.random.default_rng(1)
    v = rng.normal(size=(7, 4, 3)) * 100.0
    assert np.array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    assert np.array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    np.testing.assert_array_equal(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


def test_body_rates_flu_frd_match_the_rotation_of_the_body_axes() -> None:
    # omega is a body vector: conjugating the rotation by the axis flip flips q and r
    rng = np.random.default_rng(2)
    w_flu = rng.normal(size=3)
    w_frd = frames.flu_to_frd(w_flu)
    s = frames.FLU_TO_FRD
    skew = lambda w: np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])  # noqa: E731
    np.testing.assert_allclose(s @ skew(w_flu) @ s.T, skew(w_frd), atol=1e-15)


def test_euler_conversion_equals_rotation_matrix_change_of_frames() -> None:
    rng = np.random.default_rng(3)
    t, s = frames.ENU_TO_NED, frames.FLU_TO_FRD
    for _ in range(200):
        phi, psi = rng.uniform(-np.pi, np.pi, size=2)
        theta = rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3)
        r_enu_flu = frames.rotation_zyx(phi, theta, psi)
        r_ned_frd = t @ r_enu_flu @ s  # S is its own inverse
        roll, pitch, yaw = frames.euler_enu_flu_to_ned_frd(phi, theta, psi)
        np.testing.assert_allclose(frames.rotation_zyx(roll, pitch, yaw), r_ned_frd, atol=1e-12)
        np.testing.assert_allclose(
            frames.euler_from_rotation(r_ned_frd), (roll, pitch, yaw), atol=1e-9
        )
        back = frames.euler_ned_frd_to_enu_flu(roll, pitch, yaw)
        diff = [frames.wrap_angle_rad(b - a) for a, b in zip((phi, theta, psi), back, strict=True)]
        np.testing.assert_allclose(diff, 0.0, atol=1e-12)


def test_headings_named_cases() -> None:
    # facing east in ENU (psi 0) is yaw 90 deg in NED; facing north (psi 90 deg) is yaw 0
    assert frames.yaw_enu_to_ned(0.0) == pytest.approx(np.pi / 2)
    assert frames.yaw_enu_to_ned(np.pi / 2) == pytest.approx(0.0)
    assert frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(2.5)) == pytest.approx(2.5)


def test_geodetic_round_trip_and_scale() -> None:
    origin = frames.GeodeticOrigin(47.397742, 8.545594, 488.0)
    rng = np.random.default_rng(4)
    for p in rng.uniform(-2000.0, 2000.0, size=(50, 3)):
        lat, lon, alt = frames.geodetic_from_enu(origin, p)
        np.testing.assert_allclose(frames.enu_from_geodetic(origin, lat, lon, alt), p, atol=1e-9)
    # 1 km north: WGS-84 meridian radius at 47.4 deg is 6.37006e6 m (+ 488 m altitude)
    lat, lon, _ = frames.geodetic_from_enu(origin, [0.0, 1000.0, 0.0])
    assert lat - origin.lat_deg == pytest.approx(np.degrees(1000.0 / 6.37055e6), rel=2e-5)
    assert lon == origin.lon_deg


def test_bad_inputs_raise_named_errors() -> None:
    with pytest.raises(WireError, match="length 3"):
        frames.enu_to_ned([1.0, 2.0])
    with pytest.raises(WireError, match="lat_deg"):
        frames.GeodeticOrigin(95.0, 0.0, 0.0)
