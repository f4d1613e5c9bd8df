"""The paper's quintic blend β(τ) = 6τ⁵ − 15τ⁴ + 10τ³ and its time derivatives up to snap.

On a segment of duration T_j, τ = (t − t_j)/T_j; β rises from 0 to 1 with zero first and second
derivatives at both ends, so a point moved by β stops with zero velocity and acceleration at
each waypoint (jerk and snap do not vanish there).
"""

from __future__ import annotations

import numpy as np

N_ORDERS = 5  # position, velocity, acceleration, jerk, snap


def beta_derivatives(tau: np.ndarray, duration_s: np.ndarray | float) -> np.ndarray:
    """β and its time derivatives d^kβ/dt^k (k = 0..4, units 1/s^k) at normalised time τ.

    `tau` (K,) is clipped to [0, 1]; outside the segment β is held (derivatives zero).
    `duration_s` is T_j (> 0), scalar or (K,). Returns (5, K).
    """
    tau = np.atleast_1d(np.asarray(tau, dtype=float))
    duration = np.broadcast_to(np.asarray(duration_s, dtype=float), tau.shape)
    inside = (tau >= 0.0) & (tau <= 1.0)
    s = np.clip(tau, 0.0, 1.0)
    s2, s3 = s * s, s * s * s
    out = np.empty((N_ORDERS, tau.size))
    out[0] = s3 * (10.0 + s * (-15.0 + 6.0 * s))
    out[1] = 30.0 * s2 * (1.0 - s) ** 2 / duration
    out[2] = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / duration**2
    out[3] = (60.0 - 360.0 * s + 360.0 * s2) / duration**3
    out[4] = (-360.0 + 720.0 * s) / duration**4
    out[1:, ~inside] = 0.0
    return out


def beta_derivatives_scalar(tau: float, duration_s: float) -> np.ndarray:
    """`beta_derivatives` for one τ, in plain floats (a per-step call costs a few µs): (5,)."""
    if not 0.0 <= tau <= 1.0:
        return np.array([0.0 if tau < 0.0 else 1.0, 0.0, 0.0, 0.0, 0.0])
    s = tau
    d = duration_s
    return np.array(
        [
            s**3 * (10.0 + s * (-15.0 + 6.0 * s)),
            30.0 * s * s * (1.0 - s) ** 2 / d,
            60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / d**2,
            (60.0 - 360.0 * s + 360.0 * s * s) / d**3,
            (-360.0 + 720.0 * s) / d**4,
        ]
    )
