"""JSON payloads of the log: exact float64 arrays, non-finite floats, JSON schemas by inference.

Arrays: a numpy array becomes `{"shape": [...], "data": [...]}` (a plain list of floats, which
Foxglove can plot) when it is small and finite, else `{"shape": [...], "dtype": "<f8", "b64":
"..."}` (little-endian IEEE 754 bytes, base64). Both round-trip float64 exactly: Python writes a
float as its shortest repr, which parses back to the same double, and base64 is bytes. Replay
compares estimates bit for bit, so nothing here may round.

Plain floats that are not finite (MAVLink uses NaN for "unused" fields) are written as `null`,
since JSON has no NaN; the raw frame beside the decoded one keeps the exact bits.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from gcs.errors import LogError

LIST_MAX_ELEMENTS = 16
"""Arrays up to this many elements are written as JSON lists; larger ones as base64."""

_ENCODER_STRICT = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=None)


def encode_array(a: np.ndarray, list_max: int = LIST_MAX_ELEMENTS) -> dict[str, Any]:
    """JSON-ready form of a numeric array; exact for float64 (and every narrower type)."""
    arr = np.asarray(a)
    if arr.dtype.kind not in "fiub":
        raise LogError(f"array of dtype {arr.dtype} cannot be logged; use a numeric array")
    shape = list(arr.shape)
    if arr.size <= list_max and (arr.dtype.kind != "f" or bool(np.isfinite(arr).all())):
        return {"shape": shape, "data": arr.ravel().tolist()}
    data = np.ascontiguousarray(arr, dtype="<f8").tobytes()
    return {"shape": shape, "dtype": "<f8", "b64": base64.b64encode(data).decode("ascii")}


def decode_array(obj: Mapping[str, Any]) -> np.ndarray:
    """Inverse of `encode_array`: a float64 array of the logged shape."""
    try:
        shape = tuple(int(s) for s in obj["shape"])
        if "b64" in obj:
            flat = np.frombuffer(base64.b64decode(obj["b64"]), dtype="<f8")
        else:
            flat = np.asarray(obj["data"], dtype=np.float64)
        return flat.astype(np.float64).reshape(shape)
    except (KeyError, TypeError, ValueError) as exc:
        raise LogError(f"logged array {str(obj)[:80]!r} is malformed: {exc}") from exc


def _default(list_max: int):
    def default(o: Any) -> Any:
        if isinstance(o, np.ndarray):
            return encode_array(o, list_max)
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, bytes | bytearray):
            return base64.b64encode(bytes(o)).decode("ascii")
        raise TypeError(f"{type(o).__name__} is not JSON serialisable")

    return default


def _nonfinite_to_none(o: Any) -> Any:
    t = type(o)
    if t is float:
        return o if math.isfinite(o) else None
    if t is dict:
        return {k: _nonfinite_to_none(v) for k, v in o.items()}
    if t is list or t is tuple:
        if all(type(v) is float for v in o):  # the common case: a MAVLink float array
            return [v if math.isfinite(v) else None for v in o]
        return [_nonfinite_to_none(v) for v in o]
    if isinstance(o, float):  # np.float64 and other float subclasses
        return float(o) if math.isfinite(o) else None
    return o


_F8 = np.dtype("<f8")
_float_repr = float.__repr__


def flat_arrays_json(obj: Mapping[str, Any], list_max: int = LIST_MAX_ELEMENTS) -> bytes | None:
    """`JsonPayloads(list_max).dumps(obj)` byte for byte, written directly, for a flat dict of
    ints, finite floats and float64 arrays (a step's record: ~3× faster); None for anything
    else (the caller takes `dumps`)."""
    parts = []
    for k, v in obj.items():
        t = type(v)
        if t is int:
            parts.append(f'"{k}":{v}')
        elif t is float and math.isfinite(v):
            parts.append(f'"{k}":{_float_repr(v)}')
        elif t is np.ndarray and v.dtype == _F8:
            shape = ",".join([str(d) for d in v.shape])
            if v.size <= list_max and np.isfinite(v).all():
                data = ",".join([_float_repr(x) for x in v.ravel().tolist()])
                parts.append(f'"{k}":{{"shape":[{shape}],"data":[{data}]}}')
            else:
                b64 = base64.b64encode(v.tobytes()).decode("ascii")
                parts.append(f'"{k}":{{"shape":[{shape}],"dtype":"<f8","b64":"{b64}"}}')
        else:
            return None
        if not (type(k) is str and k.isidentifier()):  # no escaping needed in the key
            return None
    return ("{" + ",".join(parts) + "}").encode()


class JsonPayloads:
    """Serialises log payloads to compact UTF-8 JSON; one instance per writer."""

    def __init__(self, list_max: int = LIST_MAX_ELEMENTS) -> None:
        self._encoder = json.JSONEncoder(
            allow_nan=False, separators=(",", ":"), default=_default(list_max)
        )
        self._nonfinite_keys: set[Any] = set()

    def dumps(self, obj: Any, key: Any = None) -> bytes:
        """UTF-8 JSON of `obj` (dicts, lists, numbers, strings, numpy arrays and scalars).

        `key` names the stream `obj` belongs to: once a stream has carried a non-finite float
        (MAVLink's NaN = unused), its payloads are cleaned first instead of failing twice.
        """
        try:
            if key is not None and key in self._nonfinite_keys:
                return self._encoder.encode(_nonfinite_to_none(obj)).encode()
            try:
                return self._encoder.encode(obj).encode()
            except ValueError:
                # Only non-finite plain floats fail here (arrays take the base64 path).
                if key is not None:
                    self._nonfinite_keys.add(key)
                return self._encoder.encode(_nonfinite_to_none(obj)).encode()
        except TypeError as exc:
            raise LogError(f"payload {str(obj)[:80]!r} cannot be logged as JSON: {exc}") from exc

    def plain(self, obj: Any) -> Any:
        """`obj` as the JSON parser will read it back (for schema inference)."""
        return _nonfinite_to_none(json.loads(self.dumps(obj)))


def infer_schema(value: Any) -> dict[str, Any]:
    """A JSON schema (draft 2020-12 subset) describing a plain JSON value's structure.

    Numbers are `["number", "null"]` because non-finite floats are logged as null; lists take
    the schema of their first element (logged lists are homogeneous).
    """
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float) or value is None:
        return {"type": ["number", "null"]}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, list):
        return {"type": "array", "items": infer_schema(value[0]) if value else {}}
    if isinstance(value, dict):
        return {
            "type": "object",
            "properties": {str(k): infer_schema(v) for k, v in value.items()},
        }
    raise LogError(f"value {value!r} of type {type(value).__name__} has no JSON schema")


def schema_bytes(title: str, value: Any) -> bytes:
    """The JSON schema document for a channel, titled, as bytes."""
    doc = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title}
    doc.update(infer_schema(value))
    return _ENCODER_STRICT.encode(doc).encode()
