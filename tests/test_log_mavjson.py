"""The fast decoded JSON of a datagram equals pymavlink's decode + `to_dict` (nulls for NaN)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gcs.logbook import frame_batch as fb
from gcs.logbook.encoding import JsonPayloads
from gcs.logbook.mavjson import FrameJson, _Template
from mavwire.generated import mqs as mav


def _reference(data: bytes) -> list[tuple[str, dict]]:
    """pymavlink's robust parser over the datagram, as the log decoded it before."""
    m = mav.MAVLink(None)
    m.robust_parsing = True
    enc = JsonPayloads()
    out = []
    for msg in m.parse_buffer(data) or []:
        name = msg.get_type()
        if name in ("BAD_DATA", "UNKNOWN") or name.startswith("UNKNOWN_"):
            continue
        out.append((name, json.loads(enc.dumps(msg.to_dict(), name))))
    return out


def _fast(fj: FrameJson, data: bytes) -> list[tuple[str, dict]]:
    return [(name, json.loads(text)) for name, text in fj.datagram(data)]


def _frame(cls, payload: bytes, seq: int = 7, sysid: int = 3) -> bytes:
    return fb.frame(fb._Layout(cls), payload, seq, sysid, 1)


def _conforms(value, schema) -> bool:
    """`value` fits the (subset of) JSON schema the log writes."""
    kinds = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
    ok = {
        "integer": lambda v: type(v) is int,
        "number": lambda v: type(v) in (int, float),
        "null": lambda v: v is None,
        "string": lambda v: type(v) is str,
        "array": lambda v: type(v) is list and all(_conforms(x, schema["items"]) for x in v),
        "object": lambda v: (
            type(v) is dict and all(_conforms(v[k], sub) for k, sub in schema["properties"].items())
        ),
    }
    return any(ok[k](value) for k in kinds)


NUMERIC = [c for _, c in sorted(mav.mavlink_map.items()) if _Template.usable(c)]


def test_every_numeric_message_of_the_dialect_decodes_as_pymavlink_does():
    rng = np.random.default_rng(11)
    fj = FrameJson()
    assert len(NUMERIC) > 150
    for cls in NUMERIC:
        for _ in range(3):  # random bits: NaN, ±inf, denormals, huge integers, zero tails
            payload = rng.integers(0, 256, cls.unpacker.size, dtype=np.uint8).tobytes()
            if rng.random() < 0.5:
                cut = int(rng.integers(1, cls.unpacker.size + 1))
                payload = payload[:cut] + bytes(cls.unpacker.size - cut)
            data = _frame(cls, payload)
            got, want = _fast(fj, data), _reference(data)
            # equal values (an integral float may read back as an int: 2 == 2.0, same double)
            assert len(want) == 1 and got == want, cls.msgname
            schema = json.loads(fj.schema(cls.msgname, b""))
            assert set(schema["properties"]) == set(got[0][1]) and _conforms(got[0][1], schema)


def test_a_datagram_of_many_frames_and_the_awkward_ones():
    rng = np.random.default_rng(5)
    fj = FrameJson()
    good = [
        _frame(cls, rng.integers(0, 256, cls.unpacker.size, dtype=np.uint8).tobytes(), seq=s)
        for s, cls in enumerate(NUMERIC[:12])
    ]
    data = b"".join(good)
    assert [n for n, _ in _fast(fj, data)] == [c.msgname for c in NUMERIC[:12]]
    assert _fast(fj, data) == _reference(data)
    text = mav.MAVLink_statustext_message(6, b"hello")  # a text field: pymavlink's path
    link = mav.MAVLink(None, srcSystem=2, srcComponent=1)
    signed = mav.MAVLink(None, srcSystem=2, srcComponent=1)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    hb = mav.MAVLink_heartbeat_message(2, 3, 4, 5, 6, 3)
    v1 = mav.MAVLink(None, srcSystem=2, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    bad_crc = bytearray(good[0])
    bad_crc[-1] ^= 0xFF
    cases = {
        "text": bytes(text.pack(link)) + good[1],
        "signed": bytes(hb.pack(signed)) + good[2],
        "bad crc": bytes(bad_crc) + good[3],
        "garbage": b"\x00\x01garbage" + good[4],
        "truncated": good[5] + good[6][:-3],
        "unknown id": _frame(mav.MAVLink_heartbeat_message, b"\x01" * 9)[:7]
        + b"\xff\xff\x00"
        + good[7][10:],
    }
    for label, d in cases.items():
        assert _fast(fj, d) == _reference(d), label
    assert [n for n, _ in _fast(fj, cases["signed"])] == ["HEARTBEAT", NUMERIC[2].msgname]


def test_nonfinite_values_are_null_and_keys_keep_their_names():
    fj = FrameJson()
    link = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    nan, inf = float("nan"), float("inf")
    od = mav.MAVLink_odometry_message(
        5, 1, 1, 1.5, -inf, inf, [nan, 0, 0, -0.0], -0.0, 0, 0, nan, nan, nan, [nan] * 21,
        [0.0] * 21, 0, 0, 0,
    )  # fmt: skip
    [(name, text)] = fj.datagram(bytes(od.pack(link)))
    obj = json.loads(text)
    assert name == "ODOMETRY" and obj["x"] == 1.5 and obj["y"] is None and obj["z"] is None
    assert obj["q"] == [None, 0.0, 0.0, 0.0] and obj["pose_covariance"] == [None] * 21
    assert math.copysign(1.0, obj["vx"]) == -1.0 and math.copysign(1.0, obj["q"][3]) == -1.0
    assert b"nan" not in text and b"inf" not in text


def test_an_unknown_dialect_is_one_clear_error():
    from gcs.errors import LogError

    with pytest.raises(LogError, match="no_such_dialect"):
        FrameJson("no_such_dialect")


def test_records_of_a_batch_give_each_frame_s_own_json():
    """`records` (every record's text in one pass) equals `datagram` of each record framed
    alone, for every numeric message: random payload bytes (NaN, inf, subnormals, any int),
    and rows of the awkward floats (-0.0, integral, tiny, huge, non-finite), seeded."""
    rng = np.random.default_rng(5)
    fj = FrameJson()
    awkward = np.array([-0.0, 0.0, 2.0, -3.0, 1e-5, -3e38, 1e-45, np.nan, np.inf, -np.inf])
    for cls in NUMERIC:
        layout = fb._Layout(cls)
        k = 12
        recs = np.frombuffer(rng.bytes(k * layout.dtype.itemsize), layout.dtype).copy()
        for name in layout.dtype.names:
            if layout.dtype[name].base.kind == "f" and rng.random() < 0.7:
                col = recs[name]
                col[: k // 2] = rng.choice(awkward, size=col[: k // 2].shape)
        texts = fj.records(cls.id, recs)
        assert len(texts) == k
        for rec, text in zip(fb.split(recs), texts, strict=True):
            assert [(cls.msgname, text)] == fj.datagram(_frame(cls, rec)), cls.msgname
    assert fj.records(NUMERIC[0].id, fb._Layout(NUMERIC[0]).empty(0)) == []
