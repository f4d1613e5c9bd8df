"""Carrying what a vehicle was told forward to now, when it was told late.

A setpoint and the fusion center's estimate of the vehicle are stamped with the sim time they
are valid for (docs/wire.md). A link with latency hands them over some steps after that time,
and the vehicle flies on them *now*:

- the setpoint carries its own derivatives (orders 0..4): `taylor` moves it along them;
- the estimate of its own position and velocity is moved by dead reckoning on the vehicle's
  inertial data, the acceleration and jerk its controller feeds back anyway
  (`vehicle_sim.dynamics.output_derivatives`, no disturbance), one step at a time
  (`carry_estimate`). Followers still have no GPS: nothing is measured here.
"""

from __future__ import annotations

import numpy as np


def taylor(rows: np.ndarray, dt_s: float | np.ndarray) -> np.ndarray:
    """Derivative rows (..., orders 0..m, axes) carried ``dt_s`` forward along their own Taylor
    series: row o becomes Σ_{j≥o} rows[j] · dt^(j−o)/(j−o)!. ``dt_s`` is a scalar or one value
    per leading index (a batch of vehicles, each with its own age)."""
    rows = np.asarray(rows, dtype=np.float64)
    out = rows.copy()
    dt = np.asarray(dt_s, dtype=np.float64)[..., None]  # broadcast over the axes
    m = rows.shape[-2]
    for o in range(m):
        c = 1.0
        for j in range(o + 1, m):
            c = c * (dt / (j - o))
            out[..., o, :] += c * rows[..., j, :]
    return out


def carry_estimate(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    inertial: np.ndarray,
    age_steps: np.ndarray,
    dt_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Estimates (B, 3) of position and velocity valid ``age_steps`` (B,) steps ago, carried to
    now with the vehicle's own acceleration and jerk of each step in between.

    ``inertial`` (A, B, 2, 3): acceleration and jerk at the start of each of the last A steps,
    ``inertial[-1]`` the step just before now; every age must be at most A. Per step:
    r ← r + v Δt + a Δt²/2 + j Δt³/6, v ← v + a Δt + j Δt²/2 (exact for constant jerk)."""
    age = np.asarray(age_steps, dtype=np.int64)
    if age.size and (age.min() < 0 or age.max() > inertial.shape[0]):
        raise ValueError(
            f"ages {age.min()}…{age.max()} steps: must be within the {inertial.shape[0]} steps "
            "of inertial data kept"
        )
    pos = np.array(pos_m, dtype=np.float64)
    vel = np.array(vel_m_s, dtype=np.float64)
    h2, h3 = dt_s * dt_s / 2.0, dt_s * dt_s * dt_s / 6.0
    for back in range(int(age.max(initial=0)), 0, -1):  # oldest step first
        on = age >= back
        acc, jerk = inertial[-back, on, 0], inertial[-back, on, 1]
        pos[on] = pos[on] + vel[on] * dt_s + acc * h2 + jerk * h3
        vel[on] = vel[on] + acc * dt_s + jerk * h2
    return pos, vel


class InertialHistory:
    """The last `depth` steps of a batch's acceleration and jerk (B, 2, 3 each), for
    `carry_estimate`: `push` at the start of each step, `recent()` the ones kept."""

    def __init__(self, depth: int, n_vehicles: int) -> None:
        self.depth = max(int(depth), 1)
        self._rows = np.zeros((self.depth, n_vehicles, 2, 3))
        self._count = 0

    def push(self, acc_jerk: np.ndarray) -> None:
        self._rows[self._count % self.depth] = acc_jerk
        self._count += 1

    def recent(self) -> np.ndarray:
        """(min(pushed, depth), B, 2, 3), oldest first: row −1 is the latest push."""
        n = min(self._count, self.depth)
        idx = (np.arange(self._count - n, self._count)) % self.depth
        return self._rows[idx]
