"""Typed errors of the estimator package.

Every error derives from :class:`EstimatorError`, itself a :class:`ValueError`, so callers can
catch bad input broadly or precisely. Messages name agents by their agent id (index + 1).
"""


class EstimatorError(ValueError):
    """Base class of every error raised by ``estimator``."""


class GainError(EstimatorError):
    """Outer-loop gains that are not finite, not positive, or not Hurwitz."""


class FormationError(EstimatorError):
    """A reference configuration that does not define valid α weights."""


class GraphError(EstimatorError):
    """An in-neighbour set that is malformed or leaves an agent unlocalizable."""


class ModelError(EstimatorError):
    """Bad network-model or discretisation inputs (orders, Δt, methods, shapes)."""


class FilterError(EstimatorError):
    """Bad filter settings or step inputs (shapes, masks, covariances)."""


class ObservabilityError(EstimatorError):
    """The pair (A_SYS, C_SYS) is not observable: some agents cannot be localized."""
