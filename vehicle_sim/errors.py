"""Typed errors of the vehicle simulator; every one is a ``ValueError``."""


class VehicleError(ValueError):
    """Base of every error raised by ``vehicle_sim`` (bad parameters, shapes, settings)."""


class ParameterError(VehicleError):
    """A physical parameter or gain is out of its valid range."""


class ShapeError(VehicleError):
    """An array argument has the wrong shape or is not finite."""


class SensorConfigError(VehicleError):
    """A sensor setting (derivative orders, noise level) is not valid."""
