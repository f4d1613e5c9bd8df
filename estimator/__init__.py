"""The paper's mathematics: formation, measurement graph, network model, Kalman filter.

Pure numpy/scipy, no I/O. Modules, one concept each:

- ``gains``: :class:`OuterLoopGains` (K1..K4, Hurwitz-checked), shared with the controller.
- ``formation``: α weights (eq. 2), W, L, L0, H; :func:`desired_positions`.
- ``graph``: in-neighbour sets (explicit or proximity), C0, localizability.
- ``network``: A_SYS, B_SYS, C_SYS (eqs. 7–8), per axis and full; :func:`discretise`.
- ``error_model``: the tracking-error model of eq. (10).
- ``kalman`` / ``filters``: the fusion-center filter (per-axis default, full 12N, steady).
- ``riccati``: steady-state covariance (scipy DARE or doubling), cached.
- ``observability``: which agents cannot be localized, and why.
- ``layout``: the conventions' arrays ↔ the paper's stacked vectors.
"""

from estimator.error_model import ErrorModel, error_model
from estimator.errors import (
    EstimatorError,
    FilterError,
    FormationError,
    GainError,
    GraphError,
    ModelError,
    ObservabilityError,
)
from estimator.filters import make_filter
from estimator.formation import Formation, build_formation, desired_positions
from estimator.gains import OuterLoopGains
from estimator.graph import MeasurementGraph, build_graph, proximity_in_neighbours
from estimator.kalman import FilterSettings, predict, update
from estimator.network import DiscreteModel, NetworkModel, build_network, discretise
from estimator.observability import ObservabilityReport, check_observability, require_observable

__all__ = [
    "DiscreteModel",
    "ErrorModel",
    "EstimatorError",
    "FilterError",
    "FilterSettings",
    "Formation",
    "FormationError",
    "GainError",
    "GraphError",
    "MeasurementGraph",
    "ModelError",
    "NetworkModel",
    "ObservabilityError",
    "ObservabilityReport",
    "OuterLoopGains",
    "build_formation",
    "build_graph",
    "build_network",
    "check_observability",
    "desired_positions",
    "discretise",
    "error_model",
    "make_filter",
    "predict",
    "proximity_in_neighbours",
    "require_observable",
    "update",
]
