"""JSON for scripts: standard JSON has no NaN or infinity (Python's `json` writes them as bare
`NaN`/`Infinity`, which jq and most parsers reject), so non-finite numbers print as null."""

from __future__ import annotations

import json
import math
from typing import Any


def finite(o: Any) -> Any:
    """A copy of `o` (dicts, lists, tuples, numbers) with every non-finite float as None."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [finite(v) for v in o]
    return o


def dumps(o: Any) -> str:
    """`o` as indented standard JSON (non-finite numbers as null)."""
    return json.dumps(finite(o), indent=2, allow_nan=False)
