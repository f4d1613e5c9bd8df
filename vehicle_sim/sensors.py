"""Onboard sensor models and the per-step random draws of one vehicle.

Leaders measure their own output derivatives (absolute, world ENU); followers measure
``r_j − r_i`` to each in-neighbour j for the scenario's derivative orders (0 = position … 3 =
jerk). Noise is Gaussian with standard deviation ``sigma`` (units of the order: m, m/s, m/s²,
m/s³), drawn from the vehicle's own generator in the order fixed by docs/conventions.md: first
the measurement noise ``rng.standard_normal((len(orders), rows, 3))``, then the disturbance
``rng.standard_normal(3)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vehicle_sim.errors import SensorConfigError, ShapeError

MAX_ORDER = 3


def check_orders(orders: Sequence[int]) -> tuple[int, ...]:
    """Validate a measured-order set: a non-empty sorted tuple of distinct ints in 0..3."""
    try:
        out = tuple(int(o) for o in orders)
    except TypeError as exc:
        raise SensorConfigError(f"orders must be a sequence of ints, got {orders!r}") from exc
    if not out or list(out) != sorted(set(out)) or out[0] < 0 or out[-1] > MAX_ORDER:
        raise SensorConfigError(
            f"orders must be a non-empty, sorted tuple of distinct orders in 0..{MAX_ORDER} "
            f"such as (0, 1, 2, 3) or (0,), got {orders!r}"
        )
    return out


def _check_sigma(sigma: float, name: str) -> float:
    if isinstance(sigma, bool) or not isinstance(sigma, int | float | np.floating):
        raise SensorConfigError(f"{name} must be a number, got {sigma!r}")
    if not (np.isfinite(sigma) and sigma >= 0.0):
        raise SensorConfigError(f"{name} must be finite and >= 0, got {sigma!r}")
    return float(sigma)


def _check_own(own: np.ndarray) -> np.ndarray:
    arr = np.asarray(own, dtype=np.float64)
    if arr.shape != (4, 3):
        raise ShapeError(f"own must have shape (4, 3) (orders 0..3 × xyz), got {arr.shape}")
    return arr


def measure_absolute(
    own: np.ndarray, orders: Sequence[int], sigma: float, rng: np.random.Generator
) -> np.ndarray:
    """A leader's noisy own derivatives, ``(len(orders), 1, 3)``.

    ``own`` is the vehicle's true ``(4, 3)`` output derivatives (see ``output_derivatives``).
    """
    o = check_orders(orders)
    sig = _check_sigma(sigma, "sigma")
    own_a = _check_own(own)
    noise = rng.standard_normal((len(o), 1, 3))
    return own_a[list(o)][:, None, :] + sig * noise


def measure_relative(
    own: np.ndarray,
    neighbours: np.ndarray,
    orders: Sequence[int],
    sigma: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """A follower's noisy relative derivatives ``r_j − r_i``, ``(len(orders), k, 3)``.

    ``neighbours`` is ``(k, 4, 3)``: the true derivatives of the k in-neighbours, in the
    graph's listed order.
    """
    o = check_orders(orders)
    sig = _check_sigma(sigma, "sigma")
    own_a = _check_own(own)
    nb = np.asarray(neighbours, dtype=np.float64)
    if nb.ndim != 3 or nb.shape[1:] != (4, 3) or nb.shape[0] < 1:
        raise ShapeError(f"neighbours must have shape (k >= 1, 4, 3), got {nb.shape}")
    idx = list(o)
    rel = nb[:, idx, :].transpose(1, 0, 2) - own_a[idx][:, None, :]
    noise = rng.standard_normal((len(o), nb.shape[0], 3))
    return rel + sig * noise


def draw_disturbance(sigma_m_s2: float, rng: np.random.Generator) -> np.ndarray:
    """One step's world-frame disturbance acceleration (m/s²), ``(3,)``, held over the step."""
    sig = _check_sigma(sigma_m_s2, "sigma_m_s2")
    return sig * rng.standard_normal(3)
