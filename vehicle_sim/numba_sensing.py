"""Compiled swarm sensing: the draws of every vehicle's own generator in one call.

NumPy's per-call overhead (about 1.4 µs per ``standard_normal`` call here) makes a Python loop
over 1024 generators cost more than the whole physics step. Numba implements NumPy's
``Generator.standard_normal`` on the same bit-generator state, so drawing inside a compiled loop
gives the very same numbers and leaves every ``Generator`` advanced exactly as the per-vehicle
calls would (tests pin both). The generators are collected into a typed list once, at
construction (that costs ~16 µs per generator); the sensor keeps them for the run.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit, typed

from vehicle_sim.errors import SensorConfigError, ShapeError
from vehicle_sim.swarm_sensing import N_LEADERS, SensingPlan


@njit(cache=True)
def sense_kernel(
    rngs, offsets, rows_owner, rows_target, orders, meas_index, dist_index, truth, sig, sig_d, n_abs
):  # pragma: no cover - compiled
    buf = np.empty(offsets[-1])
    for i in range(len(rngs)):
        r = rngs[i]
        for j in range(offsets[i], offsets[i + 1]):
            buf[j] = r.standard_normal()
    no = orders.size
    m0 = rows_owner.size
    meas = np.empty((no, m0, 3))
    for k in range(no):
        o = orders[k]
        for row in range(m0):
            t = rows_target[row]
            w = rows_owner[row]
            for a in range(3):
                noise = sig * buf[meas_index[k, row, a]]
                if row < n_abs:
                    meas[k, row, a] = truth[t, o, a] + noise
                else:
                    meas[k, row, a] = (truth[t, o, a] - truth[w, o, a]) + noise
    n = dist_index.shape[0]
    dist = np.empty((n, 3))
    for i in range(n):
        for a in range(3):
            dist[i, a] = sig_d * buf[dist_index[i, a]]
    return meas, dist


class SwarmSensorFast:
    """Compiled twin of :func:`vehicle_sim.swarm_sensing.sense_swarm` bound to N generators.

    Args:
        plan: rows and buffer layout of the swarm.
        rngs: the N per-vehicle generators (kept, and advanced by every :meth:`sense`).
    """

    def __init__(self, plan: SensingPlan, rngs: Sequence[np.random.Generator]) -> None:
        if len(rngs) != plan.n_agents:
            raise SensorConfigError(
                f"need {plan.n_agents} generators, one per vehicle, got {len(rngs)}"
            )
        self.plan = plan
        self._rngs = typed.List(rngs)
        self._orders = np.array(plan.orders, dtype=np.int64)

    def sense(
        self, truth: np.ndarray, sigma: float, sigma_dist_m_s2: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """``meas (len(orders), m0, 3)`` and ``disturbance (N, 3)``, as ``sense_swarm``."""
        plan = self.plan
        tr = np.ascontiguousarray(truth, dtype=np.float64)
        if tr.shape != (plan.n_agents, 4, 3):
            raise ShapeError(f"truth must have shape ({plan.n_agents}, 4, 3), got {tr.shape}")
        for name, value in (("sigma", sigma), ("sigma_dist_m_s2", sigma_dist_m_s2)):
            if not (np.isfinite(value) and value >= 0.0):
                raise SensorConfigError(f"{name} must be finite and >= 0, got {value!r}")
        return sense_kernel(
            self._rngs,
            plan.offsets,
            plan.row_owner,
            plan.row_target,
            self._orders,
            plan.meas_index,
            plan.dist_index,
            tr,
            float(sigma),
            float(sigma_dist_m_s2),
            N_LEADERS,
        )
