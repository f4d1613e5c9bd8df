"""The error the visualisation raises for bad input."""

from pathlib import Path

from gcs.errors import MqsError


class VizError(MqsError, ValueError):
    """Inputs to a view, figure or report are invalid; the message names the field and value."""


def check_rrd_path(path: str | Path, what: str = "--rrd") -> Path:
    """A `.rrd` path whose folder exists, checked before a run flies (not after it)."""
    out = Path(path)
    if out.suffix != ".rrd":
        raise VizError(f"{what} {str(out)!r} must end in .rrd")
    if not out.parent.is_dir():
        raise VizError(f"{what} {str(out)!r}: folder {str(out.parent)!r} does not exist")
    return out
