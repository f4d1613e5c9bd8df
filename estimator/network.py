"""Network model of eqs. (7)–(8): A_SYS, B_SYS, C_SYS, and its discretisation.

Continuous model d/dt x = A x + B u, y = C x, with the paper's state order
x = [X; Ẋ; Ẍ; X⃛], X = vec([r_1 … r_N]^T), and u = [S_L; Ṡ_L; S̈_L; S⃛_L]. The model is
block-diagonal by axis after a permutation, so every matrix also exists per axis:
the axis state is ``state[a].reshape(4N)`` (order-major, then agent), the axis input is
``lead[a, :4, :].reshape(12)``, the axis output is ``y[a].reshape(len(orders) * m0)``.
"""

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg

from estimator.errors import ModelError
from estimator.formation import N_LEADERS, Formation
from estimator.gains import OuterLoopGains
from estimator.graph import MeasurementGraph

N_ORDERS = 4  # position, velocity, acceleration, jerk
DISCRETISATIONS = ("euler", "exact")


@dataclass(frozen=True)
class NetworkModel:
    """The continuous network model, per axis and in the paper's full 12N form.

    Attributes:
        formation, graph, gains: the inputs.
        orders: measured derivative orders, a sorted tuple of distinct values in 0..3.
        a_axis: (4N, 4N); b_axis: (4N, 12); c_axis: (len(orders)·m0, 4N).
        a_sys: (12N, 12N); b_sys: (12N, 36); c_sys: (3·len(orders)·m0, 12N), equal to
            I_12 ⊗ C0 for the paper's default orders (0, 1, 2, 3). Built on first access
            (written directly from eqs. (7)–(8), not from the per-axis matrices), because at
            N = 1024 they take gigabytes and the per-axis forms are all a filter needs.
    """

    formation: Formation
    graph: MeasurementGraph
    gains: OuterLoopGains
    orders: tuple[int, ...]
    a_axis: np.ndarray
    b_axis: np.ndarray
    c_axis: np.ndarray

    @cached_property
    def _full(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mats = _full_matrices(self.formation, self.graph, self.gains, self.orders)
        for arr in mats:
            arr.setflags(write=False)
        return mats

    @property
    def a_sys(self) -> np.ndarray:
        """A_SYS (12N, 12N), eq. (7)."""
        return self._full[0]

    @property
    def b_sys(self) -> np.ndarray:
        """B_SYS (12N, 36), eq. (7)."""
        return self._full[1]

    @property
    def c_sys(self) -> np.ndarray:
        """C_SYS (3·len(orders)·m0, 12N), eq. (8)."""
        return self._full[2]

    @property
    def n_agents(self) -> int:
        """N."""
        return self.formation.n_agents

    @property
    def n_axis_states(self) -> int:
        """4N."""
        return N_ORDERS * self.formation.n_agents

    @property
    def n_axis_outputs(self) -> int:
        """len(orders) · m0."""
        return len(self.orders) * self.graph.n_rows


@dataclass(frozen=True)
class DiscreteModel:
    """x_{k+1} = F x_k + G u_k per axis (F: (4N, 4N), G: (4N, 12)), at step ``dt_s`` (s)."""

    model: NetworkModel
    dt_s: float
    method: str
    f_axis: np.ndarray
    g_axis: np.ndarray


def check_orders(measured_orders: object) -> tuple[int, ...]:
    """Validate a set of measured derivative orders; returns it as a sorted tuple."""
    try:
        orders = tuple(int(k) for k in measured_orders)  # type: ignore[union-attr]
    except TypeError as exc:
        raise ModelError(
            f"measured_orders must be a sequence of ints, got {measured_orders!r}"
        ) from exc
    if not orders:
        raise ModelError("measured_orders is empty; position (0) at least must be measured")
    if any(k not in range(N_ORDERS) for k in orders):
        raise ModelError(f"measured_orders {orders}: each order must be in 0..3")
    if len(set(orders)) != len(orders):
        raise ModelError(f"measured_orders {orders} repeats an order")
    if 0 not in orders:
        # Higher orders alone leave positions unobservable (integration constants).
        raise ModelError(f"measured_orders {orders} must include 0 (position)")
    return tuple(sorted(orders))


def _axis_matrices(
    formation: Formation, graph: MeasurementGraph, gains: OuterLoopGains, orders: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = formation.n_agents
    k = gains.as_array()  # [K4, K3, K2, K1] multiply position … jerk
    a = np.zeros((N_ORDERS * n, N_ORDERS * n))
    a[: 3 * n, n:] = np.eye(3 * n)  # chain of integrators r → ṙ → r̈ → r⃛
    b = np.zeros((N_ORDERS * n, N_ORDERS * N_LEADERS))
    for order in range(N_ORDERS):
        a[3 * n :, order * n : (order + 1) * n] = k[order] * formation.L
        b[3 * n :, order * N_LEADERS : (order + 1) * N_LEADERS] = k[order] * formation.L0
    m0 = graph.n_rows
    c = np.zeros((len(orders) * m0, N_ORDERS * n))
    for row_block, order in enumerate(orders):
        c[row_block * m0 : (row_block + 1) * m0, order * n : (order + 1) * n] = graph.c0
    return a, b, c


def _full_matrices(
    formation: Formation, graph: MeasurementGraph, gains: OuterLoopGains, orders: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's A_SYS, B_SYS, C_SYS written directly from eqs. (7)–(8)."""
    n = formation.n_agents
    k = gains.as_array()
    eye3 = np.eye(3)
    a = np.zeros((12 * n, 12 * n))
    a[: 9 * n, 3 * n :] = np.eye(9 * n)
    b = np.zeros((12 * n, 36))
    for order in range(N_ORDERS):
        a[9 * n :, order * 3 * n : (order + 1) * 3 * n] = k[order] * np.kron(eye3, formation.L)
        b[9 * n :, order * 9 : (order + 1) * 9] = k[order] * np.kron(eye3, formation.L0)
    select = np.zeros((len(orders), N_ORDERS))
    select[np.arange(len(orders)), list(orders)] = 1.0
    c = np.kron(np.kron(select, eye3), graph.c0)  # = I_12 ⊗ C0 for orders (0, 1, 2, 3)
    return a, b, c


def build_network(
    formation: Formation,
    graph: MeasurementGraph,
    gains: OuterLoopGains,
    measured_orders: tuple[int, ...] = (0, 1, 2, 3),
) -> NetworkModel:
    """Assemble the network model (per-axis and full matrices).

    Raises ModelError if the graph and formation disagree on N or the orders are invalid.
    """
    if not isinstance(formation, Formation):
        raise ModelError(f"formation must be a Formation, got {type(formation).__name__}")
    if not isinstance(graph, MeasurementGraph):
        raise ModelError(f"graph must be a MeasurementGraph, got {type(graph).__name__}")
    if not isinstance(gains, OuterLoopGains):
        raise ModelError(f"gains must be OuterLoopGains, got {type(gains).__name__}")
    if graph.n_agents != formation.n_agents:
        raise ModelError(
            f"graph has {graph.n_agents} agents but the formation has {formation.n_agents}"
        )
    orders = check_orders(measured_orders)
    a, b, c = _axis_matrices(formation, graph, gains, orders)
    for arr in (a, b, c):
        arr.setflags(write=False)
    return NetworkModel(formation, graph, gains, orders, a, b, c)


def check_dt(dt_s: object) -> float:
    """Validate a step (s): finite and > 0."""
    if isinstance(dt_s, bool) or not isinstance(dt_s, int | float | np.floating | np.integer):
        raise ModelError(f"dt_s must be a number of seconds, got {dt_s!r}")
    if not np.isfinite(dt_s) or dt_s <= 0.0:
        raise ModelError(f"dt_s must be finite and > 0 s, got {dt_s!r}")
    return float(dt_s)


def discretise_matrices(
    a: np.ndarray, b: np.ndarray, dt_s: float, method: str
) -> tuple[np.ndarray, np.ndarray]:
    """F, G of x_{k+1} = F x_k + G u_k for a constant input over the step.

    ``"euler"``: the paper's F = I + A Δt, G = B Δt. ``"exact"``: zero-order hold,
    F = e^{AΔt}, G = ∫_0^Δt e^{As} ds B (from one matrix exponential of the augmented pair).
    """
    if method == "euler":
        return np.eye(a.shape[0]) + a * dt_s, b * dt_s
    if method == "exact":
        n, m = b.shape
        aug = np.zeros((n + m, n + m))
        aug[:n, :n] = a
        aug[:n, n:] = b
        e = scipy.linalg.expm(aug * dt_s)
        return e[:n, :n], e[:n, n:]
    raise ModelError(f"discretisation method {method!r} is unknown; use one of {DISCRETISATIONS}")


def check_euler_step(gains: OuterLoopGains, dt_s: float) -> None:
    """Raise ModelError if a forward-Euler step of ``dt_s`` makes the stable per-axis model
    unstable (the scenario checks this at load time, `discretise` again when it builds F)."""
    dt = check_dt(dt_s)
    # L's eigenvalues are all −1, so A's are the gains' characteristic roots and F's 1 + λΔt.
    with np.errstate(over="ignore", invalid="ignore"):  # absurd gains: inf or NaN, refused
        radius = float(np.max(np.abs(1.0 + gains.characteristic_roots() * dt)))
    if not radius < 1.0:  # NaN too
        raise ModelError(
            f"dt_s={dt} is too large for forward Euler with these gains: the discrete "
            f"model's spectral radius is {radius:.4g} ≥ 1 (the continuous one is stable); "
            "use a smaller step or the 'exact' discretisation"
        )


def discretise(model: NetworkModel, dt_s: float, method: str = "euler") -> DiscreteModel:
    """Discretise the per-axis model at step ``dt_s`` (s).

    Raises ModelError for a bad Δt, an unknown method, or a forward-Euler step so large that
    the discrete model is unstable although the continuous one is stable.
    """
    dt = check_dt(dt_s)
    if method not in DISCRETISATIONS:
        raise ModelError(
            f"discretisation method {method!r} is unknown; use one of {DISCRETISATIONS}"
        )
    if method == "euler":
        check_euler_step(model.gains, dt)
    f, g = discretise_matrices(model.a_axis, model.b_axis, dt, method)
    f.setflags(write=False)
    g.setflags(write=False)
    return DiscreteModel(model=model, dt_s=dt, method=method, f_axis=f, g_axis=g)
