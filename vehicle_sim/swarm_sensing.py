"""All vehicles' sensing of one step at once, draw for draw identical to the per-vehicle calls.

Each vehicle still draws from its own generator in the conventions' order (its measurement noise
``(len(orders), rows, 3)``, then its disturbance ``(3,)``); one ``standard_normal`` call per
vehicle fills both (the same numbers as the two calls) into a shared buffer, and the
measurement rows are then assembled vectorised. Rows follow docs/conventions.md: rows 0..2 are
the leaders' absolute rows, then one row per edge ``(i, j)`` (follower i measures
``r_j − r_i``), followers ascending, in-neighbours in their listed order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from estimator.formation import N_LEADERS
from vehicle_sim.errors import SensorConfigError, ShapeError
from vehicle_sim.sensors import check_orders


@dataclass(frozen=True)
class SensingPlan:
    """Which rows each vehicle senses, and where its draws go in the shared buffer.

    Args:
        n_agents: N (agents 0, 1, 2 are the leaders).
        edges: ``(i, j)`` index pairs, follower i measuring agent j, in row order.
        orders: measured derivative orders, a sorted tuple such as ``(0, 1, 2, 3)``.
    """

    n_agents: int
    edges: tuple[tuple[int, int], ...]
    orders: tuple[int, ...]
    offsets: np.ndarray = field(init=False, repr=False, compare=False)
    row_owner: np.ndarray = field(init=False, repr=False, compare=False)
    row_target: np.ndarray = field(init=False, repr=False, compare=False)
    meas_index: np.ndarray = field(init=False, repr=False, compare=False)
    dist_index: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = self.n_agents
        if isinstance(n, bool) or not isinstance(n, int) or n < N_LEADERS:
            raise SensorConfigError(f"n_agents must be an integer >= {N_LEADERS}, got {n!r}")
        orders = check_orders(self.orders)
        edges = tuple((int(i), int(j)) for i, j in self.edges)
        owners = [e[0] for e in edges]
        if owners != sorted(owners):
            raise SensorConfigError(f"edges must be grouped by ascending follower, got {edges}")
        for i, j in edges:
            if not (N_LEADERS <= i < n and 0 <= j < n and i != j):
                raise SensorConfigError(
                    f"edge (agent {i + 1} measures agent {j + 1}) is invalid: the measuring "
                    f"agent must be a follower (ids {N_LEADERS + 1}..{n}) and the other a "
                    f"different agent (ids 1..{n})"
                )
        rows_per = np.array(
            [1 if i < N_LEADERS else owners.count(i) for i in range(n)], dtype=np.int64
        )
        no = len(orders)
        sizes = no * rows_per * 3 + 3
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        row_owner = np.array(list(range(N_LEADERS)) + owners, dtype=np.int64)
        row_target = np.array(list(range(N_LEADERS)) + [e[1] for e in edges], dtype=np.int64)
        m0 = row_owner.size
        meas_index = np.empty((no, m0, 3), dtype=np.int64)
        first_row = np.concatenate([[0], np.cumsum(rows_per)])[:-1]
        # Leaders' rows are first, followers' rows follow in index order: the vehicle's local
        # row r is its global row first_row[i] + r.
        for r in range(m0):
            i = row_owner[r]
            local = r - first_row[i]
            for k in range(no):
                base = offsets[i] + (k * rows_per[i] + local) * 3
                meas_index[k, r] = base + np.arange(3)
        dist_index = offsets[:-1, None] + (sizes - 3)[:, None] + np.arange(3)[None, :]
        values = {
            "edges": edges,
            "orders": orders,
            "offsets": offsets,
            "row_owner": row_owner,
            "row_target": row_target,
            "meas_index": meas_index,
            "dist_index": dist_index,
        }
        for name, value in values.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)


def sense_swarm(
    plan: SensingPlan,
    truth: np.ndarray,
    sigma: float,
    sigma_dist_m_s2: float,
    rngs: Sequence[np.random.Generator],
) -> tuple[np.ndarray, np.ndarray]:
    """One step's noisy measurements of every row and every vehicle's disturbance.

    Args:
        plan: rows and buffer layout.
        truth: ``(N, 4, 3)`` true output derivatives of every vehicle (world ENU).
        sigma: measurement noise standard deviation (units of each order).
        sigma_dist_m_s2: disturbance standard deviation (m/s²).
        rngs: N generators, one per vehicle, each advanced by exactly its own draws.

    Returns:
        ``meas (len(orders), m0, 3)`` with ``meas[k, row]`` the row's order-``orders[k]``
        measurement, and ``disturbance (N, 3)`` (m/s²).
    """
    tr = np.asarray(truth, dtype=np.float64)
    if tr.shape != (plan.n_agents, 4, 3):
        raise ShapeError(f"truth must have shape ({plan.n_agents}, 4, 3), got {tr.shape}")
    if len(rngs) != plan.n_agents:
        raise SensorConfigError(
            f"need {plan.n_agents} generators, one per vehicle, got {len(rngs)}"
        )
    for name, value in (("sigma", sigma), ("sigma_dist_m_s2", sigma_dist_m_s2)):
        if not (np.isfinite(value) and value >= 0.0):
            raise SensorConfigError(f"{name} must be finite and >= 0, got {value!r}")
    buf = np.empty(int(plan.offsets[-1]))
    offs = plan.offsets.tolist()
    for i, rng in enumerate(rngs):
        rng.standard_normal(out=buf[offs[i] : offs[i + 1]])
    idx = list(plan.orders)
    target = tr[plan.row_target][:, idx, :]
    own = tr[plan.row_owner][:, idx, :]
    own[:N_LEADERS] = 0.0  # leaders' rows are absolute (x − 0 is exact)
    rel = (target - own).transpose(1, 0, 2)
    meas = rel + float(sigma) * buf[plan.meas_index]
    dist = float(sigma_dist_m_s2) * buf[plan.dist_index]
    return meas, dist
