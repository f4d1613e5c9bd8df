"""Continuous tracking-error model of eq. (10).

With E = X − Y_d (actual minus desired positions, Y_d = (I_3 ⊗ H) S_L), L H + L0 = 0 gives

    d/dt [E; Ė; Ë; E⃛] = A_SYS [E; Ė; Ë; E⃛] + [0; 0; 0; −(I_3 ⊗ H)] S⃜_L.

The paper writes the input block as I_3 ⊗ Hᵀ: Hᵀ is 3×N, so I_3 ⊗ Hᵀ is 9×3N and cannot map
the 9 leader snaps S⃜_L to the 3N agent rows. The right block is I_3 ⊗ H (3N×9), and its sign is
negative for E = X − Y_d (the controller has no snap feed-forward, so the desired snap is the
unmatched input). With leader snap feed-forward the leaders' rows vanish: −(I_3 ⊗ (H − L0)).
"""

from dataclasses import dataclass

import numpy as np

from estimator.network import N_ORDERS, NetworkModel


@dataclass(frozen=True)
class ErrorModel:
    """d/dt e = A e + B s with e = [E; Ė; Ë; E⃛] and s = S⃜_L (leader snaps, m/s⁴).

    ``a``/``b`` are the full forms (12N×12N, 12N×9, the paper's ordering: all x, y, z);
    ``a_axis``/``b_axis`` the per-axis forms (4N×4N, 4N×3) for one axis' leader snaps.
    """

    a: np.ndarray
    b: np.ndarray
    a_axis: np.ndarray
    b_axis: np.ndarray


def error_model(model: NetworkModel, *, leader_snap_feedforward: bool = False) -> ErrorModel:
    """The tracking-error model of eq. (10) for ``model`` (see the module docstring)."""
    n = model.n_agents
    h = np.array(model.formation.H)
    if leader_snap_feedforward:
        h = h - model.formation.L0
    b_axis = np.zeros((N_ORDERS * n, 3))
    b_axis[3 * n :] = -h
    b = np.zeros((12 * n, 9))
    b[9 * n :] = -np.kron(np.eye(3), h)
    return ErrorModel(a=np.array(model.a_sys), b=b, a_axis=np.array(model.a_axis), b_axis=b_axis)
