"""The vehicle state layout, named once: a flat ``(B, 14)`` float64 array per batch.

Frames: position and velocity in the world frame ENU (z up); Euler angles 3-2-1 (roll φ,
pitch θ, yaw ψ) of the body frame forward-left-up; rates ω are the body-frame angular velocity.
The last two entries are the dynamic extension: collective thrust p (N) and its rate ṗ (N/s).
"""

from __future__ import annotations

import numpy as np

from vehicle_sim.errors import ShapeError
from vehicle_sim.params import QuadParams

POS = slice(0, 3)  # r, m, world ENU
VEL = slice(3, 6)  # ṙ, m/s, world ENU
EULER = slice(6, 9)  # (φ, θ, ψ), rad
RATES = slice(9, 12)  # body ω, rad/s
THRUST = 12  # p, N
THRUST_RATE = 13  # ṗ, N/s
STATE_DIM = 14

# Scalar indices, for the elementwise kernels.
X, Y, Z = 0, 1, 2
VX, VY, VZ = 3, 4, 5
PHI, THETA, PSI = 6, 7, 8
WX, WY, WZ = 9, 10, 11


def check_state(x: np.ndarray, name: str = "x") -> np.ndarray:
    """Return ``x`` as a float64 ``(B, 14)`` array, or raise ``ShapeError`` naming ``name``."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != STATE_DIM:
        raise ShapeError(f"{name} must have shape (B, {STATE_DIM}), got {arr.shape}")
    return arr


def check_batch(arr: np.ndarray, batch: int, tail: tuple[int, ...], name: str) -> np.ndarray:
    """Return ``arr`` as float64 with shape ``(batch, *tail)``, or raise ``ShapeError``."""
    out = np.asarray(arr, dtype=np.float64)
    if out.shape != (batch, *tail):
        raise ShapeError(f"{name} must have shape {(batch, *tail)}, got {out.shape}")
    return out


def hover_state(pos_m: np.ndarray, params: QuadParams) -> np.ndarray:
    """Hover at ``pos_m`` (``(B, 3)``, world ENU, m): level, at rest, thrust = m g, ``(B, 14)``."""
    pos = np.asarray(pos_m, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ShapeError(f"pos_m must have shape (B, 3), got {pos.shape}")
    x = np.zeros((pos.shape[0], STATE_DIM), dtype=np.float64)
    x[:, POS] = pos
    x[:, THRUST] = params.hover_thrust_n
    return x
