"""MAVLink 2 frames without pymavlink's per-byte and per-object overhead, same bytes.

pymavlink's ``msg.pack(mav)`` builds a header object, strips the payload's trailing zeros one
byte at a time in Python and runs its CRC through a helper object; its ``parse_buffer`` feeds a
datagram through ``parse_char`` once per frame with buffer bookkeeping around every call.
Here, per frame: the payload comes from the message class's own generated ``pack`` (so every
field rule stays pymavlink's), then one header ``struct``, one CRC call (fastcrc's MCRF4XX,
what pymavlink itself uses) and one SHA-256 for the signature; and a datagram of well-formed
MAVLink 2 frames is cut at its length fields and each frame goes straight to pymavlink's
``MAVLink.decode`` (CRC, signature, payload). Anything else (garbage, MAVLink 1, a frame cut
short, odd flags) goes to pymavlink's own robust parser from that byte on, so every rejection is
counted exactly as before. ``tests/test_wire_framing.py`` holds the frames byte for byte equal to
pymavlink's and the parse results equal to ``parse_buffer``'s.
"""

from __future__ import annotations

import hashlib
import operator
import struct
from typing import NamedTuple

from mavwire.generated import mqs as mav

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIGN_TAIL = struct.Struct("<BQ")  # link id, 48-bit timestamp (the first 7 bytes are sent)
_SIGNED = mav.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mav.MAVLINK_SIGNATURE_BLOCK_LEN
_V2 = mav.PROTOCOL_MARKER_V2
_MIN_FRAME = mav.HEADER_LEN_V2 + 2
_EXTRA = [bytes((i,)) for i in range(256)]


def _mcrf4xx_fallback(data: bytes, crc: int) -> int:
    acc = mav.x25crc()
    acc.crc = crc
    acc.accumulate(data)
    return acc.crc


# pymavlink's generated module imports fastcrc when it is installed; without it, its own class
_crc16 = mav.mcrf4xx if mav.mcrf4xx is not None else _mcrf4xx_fallback


def _grab_payload(_mav: object, _crc_extra: int, payload: bytes, force_mavlink1: bool = False):
    return payload


def payload_of(msg: mav.MAVLink_message) -> bytes:
    """The message's full (unstripped) payload, as its generated ``pack`` builds it: the
    generated code hands the payload to ``self._pack``, shadowed here for one call."""
    msg._pack = _grab_payload  # type: ignore[method-assign]
    try:
        return msg.pack(None)  # type: ignore[arg-type]
    finally:
        del msg._pack


def pack_frame(
    msg: mav.MAVLink_message,
    seq: int,
    sysid: int,
    compid: int,
    signing: mav.MAVLinkSigning | None,
) -> bytes:
    """One MAVLink 2 frame of ``msg``, byte for byte what ``msg.pack(mav)`` gives for a MAVLink
    with that seq, identity and signing state (``signing`` None or not signing: unsigned).
    A signed frame advances ``signing.timestamp`` by one, as pymavlink does."""
    # msg._header.msgId, not msg.id: a field may be called "id" (STATUSTEXT)
    return pack_payload(
        msg._header.msgId, msg.crc_extra, payload_of(msg), seq, sysid, compid, signing
    )


class RawPayload(NamedTuple):
    """A message as its id, its class's crc_extra and its full payload: what ``Link.pack``
    frames without a message object (a hot path builds the payload with the class's own
    generated ``unpacker``, see :func:`payload_slots`)."""

    msgid: int
    crc_extra: int
    payload: bytes


def pack_payload(
    msgid: int,
    crc_extra: int,
    payload: bytes,
    seq: int,
    sysid: int,
    compid: int,
    signing: mav.MAVLinkSigning | None,
) -> bytes:
    """The frame :func:`pack_frame` gives, from a message's id, crc_extra and full payload."""
    # MAVLink 2 drops trailing zero bytes of the payload (at least one byte stays)
    stripped = payload.rstrip(b"\0") or payload[:1]
    signed = signing is not None and signing.sign_outgoing
    header = _HEADER.pack(
        _V2,
        len(stripped),
        _SIGNED if signed else 0,
        0,
        seq,
        sysid,
        compid,
        msgid & 0xFFFF,
        msgid >> 16,
    )
    body = header + stripped
    frame = body + _CRC.pack(_crc16(body[1:] + _EXTRA[crc_extra], 0xFFFF))
    if not signed:
        return frame
    tail = _SIGN_TAIL.pack(signing.link_id, signing.timestamp)[:7]
    signing.timestamp += 1
    return frame + tail + signature(signing.secret_key, frame + tail)


def payload_slots(cls: type) -> dict[str, tuple[int, int]]:
    """Where each field of ``cls`` sits among the arguments of its generated ``unpacker``
    (name -> (first argument, count)), from the generated field order and lengths: a hot
    path fills a template list there and calls ``cls.unpacker.pack(*args)``, the very call
    the generated ``pack`` makes."""
    out, at = {}, 0
    for name, n in zip(cls.ordered_fieldnames, cls.lengths, strict=True):
        out[name] = (at, n)
        at += n
    return out


def signature(secret: bytes, signed_part: bytes | bytearray | memoryview) -> bytes:
    """The 6-byte MAVLink 2 signature of a frame's bytes up to it (header … timestamp): the
    start of SHA-256(secret + those bytes). The one signing rule; every path calls it."""
    keyed = _KEYED.get(secret)
    if keyed is None:  # SHA-256 with the secret already absorbed, copied per frame
        if len(_KEYED) > 64:
            _KEYED.clear()
        keyed = _KEYED[secret] = hashlib.sha256(secret)
    h = keyed.copy()
    h.update(signed_part)
    return h.digest()[:6]


_KEYED: dict = {}  # secret -> a sha256 object that has absorbed it


def signature_ok(secret: bytes, frame: bytes | bytearray | memoryview) -> bool:
    """Whether a signed frame's 6-byte signature is :func:`signature`'s (the timestamp rules
    are the receiver's, apart)."""
    return signature(secret, frame[:-6]) == frame[-6:]


def sign_frames(buf, frame_ends: list[int], secret: bytes) -> None:
    """Write the signature of each frame of ``buf`` (writable bytes, frames back to back from
    0, frame j ending at ``frame_ends[j]``, its signature block's link id and timestamp
    already in place) into its last 6 bytes."""
    view = memoryview(buf).cast("B")
    start = 0
    for end in frame_ends:
        view[end - 6 : end] = signature(secret, view[start : end - 6])
        start = end


def parse_frames(parser: mav.MAVLink, data: bytes) -> tuple[list[mav.MAVLink_message], bool]:
    """Every message of one datagram, in order, as ``parser.parse_buffer(data)`` (robust mode,
    from a fresh parser state) returns them, and whether bytes of a cut-short frame are left
    in ``parser``'s buffer. Rejected frames come back as ``MAVLink_bad_data`` like there."""
    out: list[mav.MAVLink_message] = []
    n = len(data)
    off = 0
    while off < n:
        if n - off < 3 or data[off] != _V2 or data[off + 2] & ~_SIGNED:
            break  # not a plain MAVLink 2 frame: pymavlink's parser takes it from here
        end = off + data[off + 1] + _MIN_FRAME + (_SIG_LEN if data[off + 2] & _SIGNED else 0)
        if end > n:
            break
        frame = bytearray(data[off:end])
        off = end
        try:
            out.append(decode_frame(parser, frame))
        except mav.MAVError as e:  # what pymavlink's robust parser makes of a failed decode
            parser.total_receive_errors += 1
            out.append(mav.MAVLink_bad_data(frame, e.message))
    if off < n:
        out.extend(parser.parse_buffer(data[off:]) or [])
    return out, parser.buf_len() > 0


def _decode_plan(cls: type) -> tuple:
    """How ``MAVLink.decode`` turns a class's unpacked tuple into constructor arguments,
    worked out once: (struct, [(first item, item count)] in argument order, has char fields)."""
    lens = cls.lengths
    tips = [sum(lens[:o]) for o in range(len(lens))]
    fields = [(tips[o], lens[o]) for o in cls.orders]
    has_char = "char" in cls.fieldtypes
    # scalar fields only: the arguments are items of the tuple, picked in one call
    scalars = len(fields) > 1 and not has_char and all(n == 1 for _, n in fields)
    pick = operator.itemgetter(*(tip for tip, _ in fields)) if scalars else None
    return cls.unpacker, fields, has_char, pick


_PLANS: dict[int, tuple] = {}


def decode_frame(parser: mav.MAVLink, frame: bytearray) -> mav.MAVLink_message:
    """``parser.decode(frame)`` for one complete MAVLink 2 frame whose length field matches its
    size (as ``parse_frames`` cuts them), with the per-message work planned once per type:
    same checks in the same order (CRC, then signature), same errors, same message object."""
    sign = parser.signing
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    cls = mav.mavlink_map.get(msgid)
    if cls is None or sign.allow_unsigned_callback is not None:
        return parser.decode(frame)  # unknown ids and custom signing policies: pymavlink's
    sig_len = _SIG_LEN if frame[2] & _SIGNED else 0
    end = len(frame) - sig_len - 2
    crc = frame[end] | frame[end + 1] << 8
    want = _crc16(bytes(frame[1:end]) + _EXTRA[cls.crc_extra], 0xFFFF)
    if crc != want and not mav.MAVLINK_IGNORE_CRC:
        raise mav.MAVError(
            f"invalid MAVLink CRC in msgID {msgid} 0x{crc:04x} should be 0x{want:04x}"
        )
    src_system, src_component = frame[5], frame[6]
    sig_ok = False
    if sig_len:
        sign.sig_count += 1
    if sign.secret_key is not None:
        if not sig_len:
            raise mav.MAVError("Invalid signature")
        sig_ok = parser.check_signature(frame, src_system, src_component)
        if not sig_ok:
            sign.badsig_count += 1
            raise mav.MAVError("Invalid signature")
        sign.goodsig_count += 1
    return build_message(cls, frame, end, crc, sig_ok)


def build_message(
    cls: type, frame: bytearray, end: int, crc: int, sig_ok: bool
) -> mav.MAVLink_message:
    """The message object ``MAVLink.decode`` makes of a frame whose CRC and signature passed
    (``end``: where its CRC starts); MAVError("Unable to instantiate ...") as there."""
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    plan = _PLANS.get(msgid)
    if plan is None:
        plan = _PLANS[msgid] = _decode_plan(cls)
    unpacker, fields, has_char, pick = plan
    size = unpacker.size
    body = bytes(frame[10:end])
    if len(body) < size:
        body += bytes(size - len(body))  # MAVLink 2 strips trailing zeros: put them back
    t = unpacker.unpack(body[:size])
    if pick is not None:
        args = pick(t)
    else:
        args = [
            t[tip] if n == 1 or isinstance(t[tip], bytes) else list(t[tip : tip + n])
            for tip, n in fields
        ]
    if has_char:
        args = [a.rstrip(b"\x00") if isinstance(a, bytes) else a for a in args]
    try:
        m = cls(*args)
    except Exception as e:
        raise mav.MAVError(f"Unable to instantiate MAVLink message of type {cls} : {e}") from e
    m._signed = sig_ok
    if sig_ok:
        m._link_id = frame[-13]
    m._msgbuf = frame
    m._payload = frame[6:end]
    m._crc = crc
    m._header = mav.MAVLink_header(
        msgid, frame[2], frame[3], frame[1], frame[4], frame[5], frame[6]
    )
    return m
