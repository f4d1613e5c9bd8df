"""Conversions between the named arrays of docs/conventions.md and the paper's vectors.

- network state ``state[axis, order, agent]`` (3, 4, N) ↔ the 12N vector [X; Ẋ; Ẍ; X⃛] with
  X = vec([r_1 … r_N]^T) (all x, then all y, then all z);
- leader input ``lead[axis, order, leader]`` (3, ≥4, 3) ↔ the 36-vector [S_L; Ṡ_L; S̈_L; S⃛_L];
- measurements ``y[axis, k, row]`` (3, len(orders), m0) ↔ the paper's Y = C_SYS x ordering
  (measured order, then axis, then C0 row).
"""

import numpy as np


def state_to_full(state: np.ndarray) -> np.ndarray:
    """(3, 4, N) network state → 12N paper vector."""
    s = np.asarray(state)
    return s.transpose(1, 0, 2).reshape(-1)


def full_to_state(vec: np.ndarray, n_agents: int) -> np.ndarray:
    """12N paper vector → (3, 4, N) network state."""
    return np.asarray(vec).reshape(4, 3, n_agents).transpose(1, 0, 2)


def lead_to_full(lead: np.ndarray) -> np.ndarray:
    """(3, ≥4, 3) leader orders → the paper's 36-vector (orders 0..3)."""
    return np.asarray(lead)[:, :4, :].transpose(1, 0, 2).reshape(-1)


def measurements_to_full(y: np.ndarray) -> np.ndarray:
    """(3, n_orders, m0) measurements → the paper's Y vector (order, axis, row)."""
    return np.asarray(y).transpose(1, 0, 2).reshape(-1)


def full_to_measurements(vec: np.ndarray, n_orders: int, m0: int) -> np.ndarray:
    """Paper Y vector → (3, n_orders, m0) measurements."""
    return np.asarray(vec).reshape(n_orders, 3, m0).transpose(1, 0, 2)
