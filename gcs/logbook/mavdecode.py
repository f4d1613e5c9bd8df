"""Decode raw MAVLink 2 frames to field dicts for the log's JSON topics (no signing key needed).

Used by `LogbookProcess` to decode in its child process, off the fusion center's step. The
dialect is a pymavlink dialect module by dotted name (pymavlink's common.xml by default; pass
the project's generated dialect so its private messages decode too).
"""

from __future__ import annotations

import importlib
from typing import Any

from gcs.errors import LogError

DEFAULT_DIALECT = "pymavlink.dialects.v20.common"


class FrameDecoder:
    """`fields(raw)`: the decoded fields of one complete frame, or None if it does not decode."""

    def __init__(self, dialect_module: str = DEFAULT_DIALECT) -> None:
        try:
            mod = importlib.import_module(dialect_module)
            self._mav = mod.MAVLink(None)
        except (ImportError, AttributeError) as exc:
            raise LogError(
                f"MAVLink dialect module {dialect_module!r} cannot be loaded ({exc}); give a "
                "pymavlink dialect module such as 'pymavlink.dialects.v20.common'"
            ) from None
        self._error = mod.MAVError

    def fields(self, raw: bytes) -> dict[str, Any] | None:
        try:
            msg = self._mav.decode(bytearray(raw))
        except (self._error, ValueError, KeyError, IndexError):
            return None  # a frame that does not decode is still logged raw
        return msg.to_dict()
