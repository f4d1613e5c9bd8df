"""Observability of the network pair (A_SYS, C_SYS), reported per agent.

The full pair is three identical per-axis pairs, so the check runs on (a_axis, c_axis). The
unobservable subspace is computed numerically as the largest A-invariant subspace inside ker C
(iterating V ← {v ∈ V : A v ∈ V} from V = ker C), and an agent is unobservable when that
subspace moves it. The reason comes from the graph: no chain of relative measurements links it
to a leader.
"""

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from estimator.errors import ObservabilityError
from estimator.graph import unanchored_agents
from estimator.network import N_ORDERS, NetworkModel

_RANK_TOL = 1e-9


@dataclass(frozen=True)
class ObservabilityReport:
    """Result of the observability check.

    Attributes:
        observable: True when the pair is observable.
        unobservable_dim: dimension of the unobservable subspace per axis.
        unobservable_agents: 0-based indices of agents the subspace moves.
        reasons: one sentence per unobservable agent, naming it by agent id.
    """

    observable: bool
    unobservable_dim: int
    unobservable_agents: tuple[int, ...]
    reasons: tuple[str, ...]


def _kernel_of_c(model: NetworkModel) -> np.ndarray:
    """Basis of ker c_axis, using its block structure (C0 in each measured order)."""
    n = model.n_agents
    ker_c0 = scipy.linalg.null_space(model.graph.c0, rcond=_RANK_TOL)
    blocks = []
    for order in range(N_ORDERS):
        basis = ker_c0 if order in model.orders else np.eye(n)
        if basis.shape[1] == 0:
            continue
        block = np.zeros((N_ORDERS * n, basis.shape[1]))
        block[order * n : (order + 1) * n] = basis
        blocks.append(block)
    return np.hstack(blocks) if blocks else np.zeros((N_ORDERS * n, 0))


def unobservable_subspace(model: NetworkModel) -> np.ndarray:
    """Orthonormal basis (4N, d) of the per-axis unobservable subspace of (A, C)."""
    a = np.asarray(model.a_axis)
    # Absolute tolerance: when V is already invariant the residual is all round-off, and a
    # tolerance relative to its own largest singular value would reject everything.
    tol = _RANK_TOL * max(1.0, float(np.abs(a).sum(axis=1).max()))
    v = _kernel_of_c(model)
    while v.shape[1] > 0:
        av = a @ v
        outside = av - v @ (v.T @ av)  # component of A v leaving span(V)
        _, sv, vt = np.linalg.svd(outside, full_matrices=True)
        rank = int(np.sum(sv > tol))
        if rank == 0:
            break
        keep = vt[rank:].T  # combinations of V's columns whose image stays in V
        v = scipy.linalg.orth(v @ keep) if keep.shape[1] else v[:, :0]
    return v


def check_observability(model: NetworkModel) -> ObservabilityReport:
    """Check (A_SYS, C_SYS) and name every agent that cannot be localized, with a reason."""
    n = model.n_agents
    v = unobservable_subspace(model)
    if v.shape[1] == 0:
        return ObservabilityReport(True, 0, (), ())
    weight = np.sum(v.reshape(N_ORDERS, n, -1) ** 2, axis=(0, 2))
    agents = tuple(int(i) for i in np.flatnonzero(weight > _RANK_TOL))
    lost = set(unanchored_agents(n, model.graph.edges))
    reasons = []
    for i in agents:
        if i in lost:
            group = [j + 1 for j in sorted(lost) if _same_component(model, i, j)]
            reasons.append(
                f"agent {i + 1}: no chain of relative measurements reaches a leader; the "
                f"agents {group} only measure one another, so a common shift of them is "
                "invisible to every measurement"
            )
        else:
            reasons.append(f"agent {i + 1}: its states lie in ker C0 (rank-deficient C0)")
    return ObservabilityReport(False, int(v.shape[1]), agents, tuple(reasons))


def _same_component(model: NetworkModel, a: int, b: int) -> bool:
    adj: dict[int, set[int]] = {}
    for i, j in model.graph.edges:
        adj.setdefault(i, set()).add(j)
        adj.setdefault(j, set()).add(i)
    seen, stack = {a}, [a]
    while stack:
        for w in adj.get(stack.pop(), ()):
            if w not in seen:
                seen.add(w)
                stack.append(w)
    return b in seen


def require_observable(model: NetworkModel) -> None:
    """Raise ObservabilityError naming the unobservable agents, if there are any."""
    report = check_observability(model)
    if not report.observable:
        ids = [i + 1 for i in report.unobservable_agents]
        raise ObservabilityError(
            f"(A_SYS, C_SYS) is not observable (unobservable dimension "
            f"{report.unobservable_dim} per axis); agents {ids} cannot be localized: "
            + "; ".join(report.reasons)
        )
