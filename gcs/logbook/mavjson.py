"""The decoded-JSON topics of a log, fast: a datagram's frames as JSON text, one per frame.

What the log's `/decoded/<dir>/<sysid>/<MSG>` topics hold is each frame's fields as pymavlink
decodes them (`msg.to_dict()`, non-finite floats as null). pymavlink's decode, `to_dict` and a
JSON encoder cost ~40 µs a frame, ~2 ms a step for the ~60 frames of N = 8, so here a frame is
read with its message's own pymavlink unpacker (the payload zero-padded as MAVLink 2 truncates
it) and written through a `%` template of its fields. Floats are written `%.17g`, which parses
back to the very same double (`repr`'s shortest form costs 3× more: float formatting is most of
the time here); so an integral float may read back as an int (2 for 2.0), and the channel's JSON
schema comes from the message definition (`number` for every float field), not from the first
message. Messages with text fields, MAVLink 1 frames and anything that does not check out (bad
magic, length or CRC) take pymavlink's path. tests/test_log_mavjson.py holds the values equal
to pymavlink's decode for every message of the dialect.
"""

from __future__ import annotations

import importlib
import json
import re
from itertools import chain
from typing import Any

import numpy as np

from gcs.errors import LogError
from gcs.logbook.encoding import JsonPayloads, schema_bytes

DIALECT = "mavwire.generated.mqs"
_V2, _SIGNED = 0xFD, 0x01
_HEADER, _CRC, _SIGNATURE = 10, 2, 13
_INT_CODES = set("QqIiHhBb")
_FLOAT_CODES = set("fd")
# a non-finite float as `repr` writes it, in a value position (after ':', ',' or '['; keys
# are quoted, so never match); plain `str.replace` (10× faster) where no key holds these
_NONFINITE = re.compile(r"(?<=[:,\[])(?:-?inf|nan)(?=[,\]}])")


class _Template:
    """One message type: its unpacker and the `%` template of its JSON text (wire order)."""

    def __init__(self, cls: type) -> None:
        self.name = cls.msgname
        self.cls = cls
        self.unpack = cls.unpacker.unpack
        self.size = cls.unpacker.size
        self.extra = cls.crc_extra
        tokens = re.findall(r"(\d*)([A-Za-z])", cls.unpacker.format.lstrip("<"))
        parts = [f'"mavpackettype":"{self.name}"']
        for name, (count, code) in zip(cls.ordered_fieldnames, tokens, strict=True):
            one = "%d" if code in _INT_CODES else "%.17g"
            if count and int(count) > 1:
                parts.append(f'"{name}":[' + ",".join([one] * int(count)) + "]")
            else:
                parts.append(f'"{name}":{one}')
        self.text = "{" + ",".join(parts) + "}"
        self.line = self.text + "\n"
        keys = self.text.replace("%.17g", "").replace("%d", "")
        self.plain_nonfinite = "nan" not in keys and "inf" not in keys
        props: dict[str, Any] = {"mavpackettype": {"type": "string"}}
        for name, (count, code) in zip(cls.ordered_fieldnames, tokens, strict=True):
            one = {"type": "integer"} if code in _INT_CODES else {"type": ["number", "null"]}
            props[name] = {"type": "array", "items": one} if count and int(count) > 1 else one
        doc = {"$schema": "https://json-schema.org/draft/2020-12/schema",
               "title": f"mavlink.{self.name}", "type": "object", "properties": props}  # fmt: skip
        self.schema = json.dumps(doc, separators=(",", ":")).encode()

    def nulls(self, text: str) -> str:
        """`text` with its non-finite floats as JSON null (what `JsonPayloads` writes)."""
        if self.plain_nonfinite:
            return text.replace("-inf", "null").replace("inf", "null").replace("nan", "null")
        return _NONFINITE.sub("null", text)

    @staticmethod
    def usable(cls: type) -> bool:
        codes = set(re.findall(r"[A-Za-z]", cls.unpacker.format))
        return codes <= _INT_CODES | _FLOAT_CODES


def _flat_dtype(dt: np.dtype) -> np.dtype:
    """`dt` with each array field's elements as fields of their own (same offsets), so that
    `tolist()` gives one flat tuple a record, as the message's struct unpacker does."""
    names, formats, offsets = [], [], []
    for name in dt.names:
        sub, off = dt.fields[name][:2]
        base, shape = (sub.base, sub.shape) if sub.shape else (sub, ())
        for k in range(int(np.prod(shape)) if shape else 1):
            names.append(f"{name}_{k}" if shape else name)
            formats.append(base)
            offsets.append(off + k * base.itemsize)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": dt.itemsize})  # fmt: skip


class FrameJson:
    """`datagram(data)`: [(message name, JSON bytes)] of each frame of a datagram that decodes
    (frames that do not are left out, as pymavlink's parser skips them)."""

    def __init__(self, dialect_module: str = DIALECT) -> None:
        try:
            self._mod = importlib.import_module(dialect_module)
        except ImportError as exc:
            raise LogError(
                f"MAVLink dialect module {dialect_module!r} cannot be loaded: {exc}"
            ) from None
        self._crc = getattr(self._mod, "mcrf4xx", None)
        self._types: dict[int, _Template | None] = {}
        self._slow = None
        self._json = JsonPayloads()
        self._flat: dict[int, np.dtype] = {}

    def _type(self, msgid: int) -> _Template | None:
        try:
            return self._types[msgid]
        except KeyError:
            cls = self._mod.mavlink_map.get(msgid)
            t = _Template(cls) if cls is not None and _Template.usable(cls) else None
            self._types[msgid] = t
            return t

    def schema(self, name: str, text: bytes) -> bytes:
        """The JSON schema of message `name`'s channel: from its definition, or (a message
        with text fields) inferred from one decoded frame `text`."""
        cls = self._mod.mavlink_map.get(getattr(self._mod, f"MAVLINK_MSG_ID_{name}", -1))
        t = self._type(cls.id) if cls is not None else None
        if t is not None:
            return t.schema
        return schema_bytes(f"mavlink.{name}", json.loads(text))

    def records(self, msgid: int, records: np.ndarray) -> list[bytes]:
        """The JSON of each frame whose payload is one record of `records` (the message's
        numpy layout, `frame_kernels.record_dtype`), as `datagram` writes it for the framed bytes:
        the in-process engine's frames, decoded from the arrays they were framed from."""
        t = self._type(msgid)
        flat = self._flat.get(msgid)
        if flat is None:
            flat = self._flat[msgid] = _flat_dtype(records.dtype)
        rows = records.view(flat).tolist()  # wire order, arrays expanded: the template's
        if not rows:
            return []
        # every record's text at once, one a line (the text has no newline): one `%` and one
        # pass of each fix-up over the whole batch instead of one a record
        text = (t.line * len(rows)) % tuple(chain.from_iterable(rows))
        if "nan" in text or "inf" in text:
            text = t.nulls(text)
        if "-0" in text:
            text = text.replace("-0,", "-0.0,").replace("-0]", "-0.0]").replace("-0}", "-0.0}")
        return text.encode().split(b"\n")[:-1]

    def datagram(self, data: bytes) -> list[tuple[str, bytes]]:
        crc = self._crc
        out = []
        pos, n = 0, len(data)
        while pos < n:
            if data[pos] != _V2 or n - pos < _HEADER + _CRC or crc is None:
                return self._pymavlink(data)
            plen, flags = data[pos + 1], data[pos + 2]
            end = pos + _HEADER + plen
            stop = end + _CRC + (_SIGNATURE if flags & _SIGNED else 0)
            msgid = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
            t = self._type(msgid)
            if t is None or stop > n or plen > t.size:
                return self._pymavlink(data)
            if crc(bytes((t.extra,)), crc(data[pos + 1 : end], 0xFFFF)) != (
                data[end] | data[end + 1] << 8
            ):
                return self._pymavlink(data)
            payload = data[pos + _HEADER : end]
            values = t.unpack(payload + bytes(t.size - plen))
            text = t.text % values
            if "nan" in text or "inf" in text:
                text = t.nulls(text)
            if "-0" in text:  # %g writes -0.0 as -0, which JSON reads as the integer 0
                text = text.replace("-0,", "-0.0,").replace("-0]", "-0.0]").replace("-0}", "-0.0}")
            out.append((t.name, text.encode()))
            pos = stop
        return out

    def _pymavlink(self, data: bytes) -> list[tuple[str, bytes]]:
        """pymavlink's parser on the whole datagram (robust: bad bytes skipped)."""
        if self._slow is None:
            self._slow = self._mod.MAVLink(None)
            self._slow.robust_parsing = True
        m = self._slow
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = self._mod.HEADER_LEN_V1 + 2
        m.have_prefix_error = False
        try:
            msgs = m.parse_buffer(data) or []
        except Exception:  # a datagram that does not parse is still logged raw
            return []
        out = []
        for msg in msgs:
            name = msg.get_type()
            if name in ("BAD_DATA", "UNKNOWN") or name.startswith("UNKNOWN_"):
                continue
            out.append((name, self._json.dumps(msg.to_dict(), name)))
        return out
