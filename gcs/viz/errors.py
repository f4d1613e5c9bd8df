"""The error the visualisation raises for bad input."""

from gcs.errors import MqsError


class VizError(MqsError, ValueError):
    """Inputs to a view, figure or report are invalid; the message names the field and value."""
