"""Frame conversions between mqs's internal frames and MAVLink's.

Internal: world ENU (x east, y north, z up), body FLU (x forward, y left, z up), 3-2-1 Euler
angles (phi, theta, psi) with R_enu_flu = Rz(psi) Ry(theta) Rx(phi). Wire: world LOCAL_NED
(x north, y east, z down), body FRD, MAVLink roll, pitch, yaw with R_ned_frd = Rz(yaw) Ry(pitch)
Rx(roll). Both frame changes are the same signed permutation applied on both sides:
R_ned_frd = T R_enu_flu S with T (ENU -> NED) swapping x, y and negating z and S (FRD -> FLU)
negating y and z, which gives roll = phi, pitch = -theta, yaw = pi/2 - psi.

Only ``mavwire.codec`` should need this module; it is public so tests and tools can pin it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavwire.errors import WireError

# ENU -> NED: (x, y, z) -> (y, x, -z). Its own inverse.
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# FLU -> FRD: (x, y, z) -> (x, -y, -z). Its own inverse.
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])

# WGS-84 ellipsoid.
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def _vec3(v: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise WireError(f"expected a vector (or stack of vectors) of length 3, got shape {a.shape}")
    return a


# The same maps as an index and a sign (exact: a permutation and a multiplication by +-1).
_WORLD_PERM = np.array([1, 0, 2])
_WORLD_SIGN = np.array([1.0, 1.0, -1.0])
_BODY_SIGN = np.array([1.0, -1.0, -1.0])


def enu_to_ned(v_enu: ArrayLike) -> NDArray[np.float64]:
    """World vector(s) ENU -> NED, (..., 3): (e, n, u) -> (n, e, -u). Any unit."""
    return _vec3(v_enu)[..., _WORLD_PERM] * _WORLD_SIGN


def ned_to_enu(v_ned: ArrayLike) -> NDArray[np.float64]:
    """World vector(s) NED -> ENU, (..., 3): (n, e, d) -> (e, n, -d). Any unit."""
    return _vec3(v_ned)[..., _WORLD_PERM] * _WORLD_SIGN


def flu_to_frd(v_flu: ArrayLike) -> NDArray[np.float64]:
    """Body vector(s) or body rates FLU -> FRD, (..., 3): (x, y, z) -> (x, -y, -z)."""
    return _vec3(v_flu) * _BODY_SIGN


def frd_to_flu(v_frd: ArrayLike) -> NDArray[np.float64]:
    """Body vector(s) or body rates FRD -> FLU, (..., 3): (x, y, z) -> (x, -y, -z)."""
    return flu_to_frd(v_frd)


def wrap_angle_rad(a_rad: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return float((a_rad + np.pi) % (2.0 * np.pi) - np.pi)


def rotation_zyx(x_rad: float, y_rad: float, z_rad: float) -> NDArray[np.float64]:
    """Rz(z) Ry(y) Rx(x): body -> world rotation of 3-2-1 Euler angles (roll x, pitch y, yaw z)."""
    cx, sx = np.cos(x_rad), np.sin(x_rad)
    cy, sy = np.cos(y_rad), np.sin(y_rad)
    cz, sz = np.cos(z_rad), np.sin(z_rad)
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return rz @ ry @ rx


def euler_from_rotation(r: ArrayLike) -> tuple[float, float, float]:
    """3-2-1 angles (roll, pitch, yaw) in rad of a rotation matrix R = Rz Ry Rx; pitch in
    [-pi/2, pi/2], roll and yaw in [-pi, pi)."""
    m = np.asarray(r, dtype=np.float64)
    pitch = float(np.arcsin(np.clip(-m[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(m[2, 1], m[2, 2]))
    yaw = float(np.arctan2(m[1, 0], m[0, 0]))
    return wrap_angle_rad(roll), pitch, wrap_angle_rad(yaw)


def euler_enu_flu_to_ned_frd(
    phi_rad: float, theta_rad: float, psi_rad: float
) -> tuple[float, float, float]:
    """Internal ENU/FLU 3-2-1 angles (phi, theta, psi) -> MAVLink (roll, pitch, yaw) NED/FRD.

    roll = phi, pitch = -theta, yaw = pi/2 - psi (wrapped to [-pi, pi)); a test checks it
    against T R_enu_flu(phi, theta, psi) S.
    """
    return wrap_angle_rad(phi_rad), -theta_rad, wrap_angle_rad(np.pi / 2.0 - psi_rad)


def euler_ned_frd_to_enu_flu(
    roll_rad: float, pitch_rad: float, yaw_rad: float
) -> tuple[float, float, float]:
    """MAVLink (roll, pitch, yaw) NED/FRD -> internal ENU/FLU (phi, theta, psi); the inverse of
    :func:`euler_enu_flu_to_ned_frd` (psi wrapped to [-pi, pi))."""
    return wrap_angle_rad(roll_rad), -pitch_rad, wrap_angle_rad(np.pi / 2.0 - yaw_rad)


def yaw_enu_to_ned(psi_rad: float) -> float:
    """Heading: ENU yaw (from east, counter-clockwise) -> NED yaw (from north, clockwise)."""
    return wrap_angle_rad(np.pi / 2.0 - psi_rad)


def yaw_ned_to_enu(yaw_rad: float) -> float:
    """Heading: NED yaw (from north, clockwise) -> ENU yaw (from east, counter-clockwise)."""
    return wrap_angle_rad(np.pi / 2.0 - yaw_rad)


@dataclass(frozen=True)
class GeodeticOrigin:
    """WGS-84 geodetic point that the local ENU origin sits on (lat/lon deg, altitude m AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not -89.0 <= self.lat_deg <= 89.0:
            raise WireError(f"GeodeticOrigin.lat_deg={self.lat_deg} must be in [-89, 89]")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise WireError(f"GeodeticOrigin.lon_deg={self.lon_deg} must be in [-180, 180]")
        if not -1000.0 <= self.alt_m <= 10000.0:
            raise WireError(f"GeodeticOrigin.alt_m={self.alt_m} must be in [-1000, 10000]")

    def _radii_m(self) -> tuple[float, float]:
        """(meridian radius + h, (prime-vertical radius + h) cos lat) at the origin, metres."""
        lat = np.radians(self.lat_deg)
        w = 1.0 - WGS84_E2 * np.sin(lat) ** 2
        r_n = WGS84_A_M * (1.0 - WGS84_E2) / w**1.5
        r_e = WGS84_A_M / np.sqrt(w)
        return float(r_n + self.alt_m), float((r_e + self.alt_m) * np.cos(lat))


def geodetic_from_enu(origin: GeodeticOrigin, pos_enu_m: ArrayLike) -> tuple[float, float, float]:
    """Local ENU position (m) -> (lat_deg, lon_deg, alt_m AMSL), flat-earth tangent plane at
    ``origin`` with the WGS-84 radii of curvature there (good to ~1e-6 relative within a few km).
    """
    p = _vec3(pos_enu_m)
    k_north, k_east = origin._radii_m()
    lat = origin.lat_deg + float(np.degrees(p[1] / k_north))
    lon = origin.lon_deg + float(np.degrees(p[0] / k_east))
    return lat, lon, origin.alt_m + float(p[2])


def enu_from_geodetic(
    origin: GeodeticOrigin, lat_deg: float, lon_deg: float, alt_m: float
) -> NDArray[np.float64]:
    """(lat_deg, lon_deg, alt_m AMSL) -> local ENU position (m); inverse of geodetic_from_enu."""
    k_north, k_east = origin._radii_m()
    east = np.radians(lon_deg - origin.lon_deg) * k_east
    north = np.radians(lat_deg - origin.lat_deg) * k_north
    return np.array([east, north, alt_m - origin.alt_m], dtype=np.float64)
