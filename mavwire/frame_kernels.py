"""MAVLink 2 framing of whole datagrams in compiled code: cut and check, or build, every frame
of a datagram in one call, so a step's traffic costs no Python per frame but its signatures.

What stays with the libraries: the message layouts (each class's generated ``unpacker``, read
as a numpy record by :func:`record_dtype`), the CRC_EXTRA seeds and ids (pymavlink's generated
``mavlink_map``) and SHA-256 (hashlib, through `framing.signature`, the one signing rule: the
scan checks each frame's signature with it, the build writes them with `framing.sign_frames`).
What is compiled is the frame arithmetic of the MAVLink 2 specification: the 10-byte header,
trailing-zero truncation of the payload, the X.25 CRC (CRC-16/MCRF4XX, the accumulate of
pymavlink's ``x25crc``, seeded 0xFFFF, the message's CRC_EXTRA last) and the 13-byte signature
block's link id and 48-bit timestamp.
``tests/test_wire_frame_kernels.py`` holds the bytes equal to pymavlink's ``pack`` and the cuts
equal to ``framing.parse_frames`` on clean, damaged and foreign datagrams.

Table columns of :func:`scan` (one row per frame, int64): START, END (one past the signature),
DATA_AT (start of its payload) and DATA_LEN (as sent: trailing zeros stripped), all in the
datagram; MSGID, SYSID, COMPID, SEQ, CRC, LINK_ID, TIMESTAMP (signing, 10 µs units); PAYLOAD_AT,
where its full payload (zeros put back, the class's ``unpacker.size`` bytes) starts in the
payload buffer :func:`scan` returns with the table; ADDR, free for the receiver (which sender).
"""

from __future__ import annotations

import re

import numpy as np
from numba import njit

from mavwire.framing import sign_frames, signature_ok
from mavwire.generated import mqs as mav

START, END, DATA_AT, DATA_LEN, MSGID, SYSID, COMPID, SEQ, CRC, LINK_ID, TIMESTAMP = range(11)
PAYLOAD_AT, ADDR = 11, 12
N_COLUMNS = 13

_V2 = mav.PROTOCOL_MARKER_V2
_SIGNED = mav.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mav.MAVLINK_SIGNATURE_BLOCK_LEN  # 13: link id, timestamp (6), signature (6)
_HEADER_LEN = mav.HEADER_LEN_V2  # 10, the magic byte included
_MIN_FRAME = _HEADER_LEN + 2

_IDS = np.array(sorted(mav.mavlink_map), dtype=np.int64)
#: per message id: its CRC_EXTRA, and its full payload size (0: an id this dialect lacks)
CRC_EXTRA = np.zeros(int(_IDS[-1]) + 1, dtype=np.int64)
FULL_SIZE = np.zeros(int(_IDS[-1]) + 1, dtype=np.int64)
for _id in _IDS:
    CRC_EXTRA[_id] = mav.mavlink_map[int(_id)].crc_extra
    FULL_SIZE[_id] = mav.mavlink_map[int(_id)].unpacker.size

_NUMPY_CODES = {"Q": "<u8", "q": "<i8", "I": "<u4", "i": "<i4", "H": "<u2", "h": "<i2",
                "B": "u1", "b": "i1", "c": "S1", "f": "<f4", "d": "<f8"}  # fmt: skip


_DTYPES: dict[int, np.dtype] = {}


def record_dtype(cls: type) -> np.dtype:
    """The message's full payload as a numpy record, from its own generated unpacker format."""
    dt = _DTYPES.get(cls.id)
    if dt is None:
        dt = _DTYPES[cls.id] = _record_dtype(cls)
    return dt


def _record_dtype(cls: type) -> np.dtype:
    tokens = re.findall(r"(\d*)([A-Za-z])", cls.unpacker.format.lstrip("<"))
    fields = []
    for name, (count, code) in zip(cls.ordered_fieldnames, tokens, strict=True):
        n = int(count or 1)
        if code == "s":  # a char[n] field: one fixed-length byte string
            fields.append((name, f"S{n}"))
        else:
            fields.append((name, _NUMPY_CODES[code], (n,)) if n > 1 else (name, _NUMPY_CODES[code]))
    dt = np.dtype(fields)
    if dt.itemsize != cls.unpacker.size:  # pragma: no cover - a dialect change would show here
        raise ValueError(f"{cls.msgname}: numpy layout {dt} does not match its unpacker")
    return dt


@njit(cache=True)
def _x25(buf, a, b, crc):  # pragma: no cover - compiled
    """CRC-16/MCRF4XX of buf[a:b] continued from ``crc`` (pymavlink's x25crc.accumulate)."""
    for i in range(a, b):
        tmp = (buf[i] ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@njit(cache=True)
def _crc_extra(crc, extra):  # pragma: no cover - compiled
    tmp = (extra ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


@njit(cache=True)
def _cut(buf, rows, k0, signed, crc_extra, full_size):  # pragma: no cover - compiled
    """Cut one datagram ``buf`` into ``rows`` from row k0 (positions within ``buf``; PAYLOAD_AT
    counted from 0 for this datagram): (clean, rows end, one run, full payload bytes). Clean
    False as soon as one frame is not a well-formed MAVLink 2 frame of a known id with the
    right CRC and flags (exactly the signed flag with a key, none without); one run: every
    frame from one sender (link id, sysid, compid) and, signed, each timestamp above the one
    before. Signatures are checked by the caller (`framing.signature_ok`: one rule)."""
    n = buf.size
    flags = _SIGNED if signed else 0
    tail = _SIG_LEN if signed else 0
    k = k0
    off = 0
    full_total = 0
    one_run = True
    while off < n:
        if n - off < _MIN_FRAME or buf[off] != _V2 or buf[off + 2] != flags:
            return False, k0, False, 0
        plen = np.int64(buf[off + 1])
        end = off + plen + _MIN_FRAME + tail
        if end > n:
            return False, k0, False, 0
        msgid = np.int64(buf[off + 7]) | np.int64(buf[off + 8]) << 8 | np.int64(buf[off + 9]) << 16
        if msgid >= full_size.size or full_size[msgid] == 0:
            return False, k0, False, 0
        at = off + _HEADER_LEN + plen
        crc = np.int64(buf[at]) | np.int64(buf[at + 1]) << 8
        if crc != _crc_extra(_x25(buf, off + 1, at, 0xFFFF), crc_extra[msgid]):
            return False, k0, False, 0
        r = rows[k]
        r[START], r[END], r[MSGID] = off, end, msgid
        r[SYSID], r[COMPID], r[SEQ] = buf[off + 5], buf[off + 6], buf[off + 4]
        r[DATA_AT], r[DATA_LEN], r[CRC] = off + _HEADER_LEN, plen, crc
        r[LINK_ID] = 0
        r[TIMESTAMP] = 0
        if signed:
            r[LINK_ID] = buf[at + 2]
            ts = np.int64(0)
            for b in range(6):
                ts |= np.int64(buf[at + 3 + b]) << (8 * b)
            r[TIMESTAMP] = ts
        r[PAYLOAD_AT] = full_total
        r[ADDR] = 0
        full_total += full_size[msgid]
        if k > k0:
            p = rows[k - 1]
            one_run = (
                one_run
                and (
                    r[SYSID] == p[SYSID]
                    and r[COMPID] == p[COMPID]
                    and r[LINK_ID] == p[LINK_ID]
                    and r[TIMESTAMP] > p[TIMESTAMP]
                )
                if signed
                else one_run and r[SYSID] == p[SYSID] and r[COMPID] == p[COMPID]
            )
        k += 1
        off = end
    return True, k, one_run, full_total


@njit(cache=True)
def _fill(buf, rows, full, base, full_size):  # pragma: no cover - compiled
    """The full payloads of ``rows`` (cut from ``buf``) into ``full``, from PAYLOAD_AT + base."""
    for j in range(rows.shape[0]):
        r = rows[j]
        m = min(r[DATA_LEN], full_size[r[MSGID]])  # a longer payload: extensions cut off
        at = base + r[PAYLOAD_AT]
        full[at : at + m] = buf[r[DATA_AT] : r[DATA_AT] + m]


@njit(cache=True)
def _scan(buf, signed, crc_extra, full_size):  # pragma: no cover - compiled
    """(clean, table, full payloads, one run) of one datagram: see :func:`_cut`."""
    rows = np.zeros((buf.size // _MIN_FRAME + 1, N_COLUMNS), dtype=np.int64)
    clean, k, one_run, full_total = _cut(buf, rows, 0, signed, crc_extra, full_size)
    if not clean:
        return False, rows[:0], np.zeros(0, dtype=np.uint8), False
    full = np.zeros(full_total, dtype=np.uint8)
    _fill(buf, rows[:k], full, 0, full_size)
    return True, rows[:k], full, one_run


@njit(cache=True)
def _scan_many(buf, bounds, signed, crc_extra, full_size):  # pragma: no cover - compiled
    """:func:`_scan` of each datagram buf[bounds[i]:bounds[i + 1]] in one call: (table of the
    clean ones' frames, datagram by datagram, PAYLOAD_AT into one payload buffer; that buffer;
    first row of each datagram (n + 1 of them: a datagram not clean has none); clean and one
    run per datagram)."""
    n = bounds.size - 1
    rows = np.zeros((buf.size // _MIN_FRAME + n, N_COLUMNS), dtype=np.int64)
    first = np.zeros(n + 1, dtype=np.int64)
    clean = np.zeros(n, dtype=np.bool_)
    runs = np.zeros(n, dtype=np.bool_)
    sizes = np.zeros(n, dtype=np.int64)
    k = 0
    for i in range(n):
        first[i] = k
        ok, k_end, one_run, full_total = _cut(
            buf[bounds[i] : bounds[i + 1]], rows, k, signed, crc_extra, full_size
        )
        if ok and k_end > k:
            clean[i], runs[i], sizes[i] = True, one_run, full_total
            k = k_end
        elif ok:
            clean[i] = True  # an empty datagram: clean, nothing in it
    first[n] = k
    full = np.zeros(sizes.sum(), dtype=np.uint8)
    base = 0
    for i in range(n):
        if clean[i] and first[i + 1] > first[i]:
            _fill(buf[bounds[i] : bounds[i + 1]], rows[first[i] : first[i + 1]], full, base,
                  full_size)  # fmt: skip
            rows[first[i] : first[i + 1], PAYLOAD_AT] += base
            base += sizes[i]
    return rows[:k], full, first, clean, runs


def scan(data: bytes, secret: bytes | None) -> tuple[np.ndarray, np.ndarray, bool] | None:
    """(table, payloads, one run) of a datagram made only of well-formed MAVLink 2 frames of
    known ids, each with the right CRC and, with ``secret``, a right signature (without:
    unsigned); None for anything else (the caller then parses it frame by frame, counting what
    fails). One run: one sender's frames, signed in increasing timestamps (what a sender's own
    datagram is). It only looks: the replay rules are the receiver's."""
    if mav.MAVLINK_IGNORE_CRC:
        return None
    clean, table, payloads, one_run = _scan(
        np.frombuffer(data, dtype=np.uint8), secret is not None, CRC_EXTRA, FULL_SIZE
    )
    if not clean or (secret is not None and not _signed_ok(data, 0, table, secret)):
        return None
    return table, payloads, one_run


def _signed_ok(data: bytes, base: int, table: np.ndarray, secret: bytes) -> bool:
    """Whether every frame of ``table`` (positions from ``base`` in ``data``) is signed right."""
    view = memoryview(data)
    return all(signature_ok(secret, view[base + a : base + b]) for a, b in table[:, :2].tolist())


def scan_many(
    datagrams: list[bytes], secret: bytes | None
) -> tuple[np.ndarray, np.ndarray, list[int], list[bool], list[bool]] | None:
    """:func:`scan` of each datagram in one call: (table of the clean ones' frames in order,
    positions within their own datagram, PAYLOAD_AT into the one payload buffer; that
    buffer; first row of each datagram, n + 1 of them; clean, one run, per datagram). None if
    the CRC is switched off (the parser then decides). A datagram with a frame signed wrong is
    not clean, and its rows are left out."""
    if mav.MAVLINK_IGNORE_CRC:
        return None
    bounds = np.zeros(len(datagrams) + 1, dtype=np.int64)
    np.cumsum([len(d) for d in datagrams], out=bounds[1:])
    table, payloads, first, clean, runs = _scan_many(
        np.frombuffer(b"".join(datagrams), dtype=np.uint8), bounds, secret is not None,
        CRC_EXTRA, FULL_SIZE,
    )  # fmt: skip
    first, clean, runs = first.tolist(), clean.tolist(), runs.tolist()
    if secret is None:
        return table, payloads, first, clean, runs
    bad = [
        i
        for i, d in enumerate(datagrams)
        if clean[i] and not _signed_ok(d, 0, table[first[i] : first[i + 1]], secret)
    ]
    if bad:  # drop the rows of each datagram signed wrong, and renumber the rest
        keep = np.ones(len(table), dtype=bool)
        for i in bad:
            keep[first[i] : first[i + 1]] = False
            clean[i] = runs[i] = False
        gone = np.zeros(len(first), dtype=np.int64)
        for i in bad:
            gone[i + 1 :] += first[i + 1] - first[i]
        first = (np.array(first) - gone).tolist()
        table = table[keep]
    return table, payloads, first, clean, runs


@njit(cache=True)
def _frames_into(
    out, at, payloads, offsets, msgids, crc_extra, seq0, sysid, compid, signed, link_id, ts0,
    ends,
):  # fmt: skip  # pragma: no cover - compiled
    """Write the frames of one datagram into ``out`` from ``at``, with their signature blocks'
    link id and timestamp if ``signed`` (the 6 signature bytes are the caller's: hashlib);
    each frame's end into ``ends``; returns where they end."""
    for j in range(msgids.size):
        a, b = offsets[j], offsets[j + 1]
        while b - a > 1 and payloads[b - 1] == 0:  # MAVLink 2 strips trailing zero bytes
            b -= 1
        plen = b - a
        msgid = msgids[j]
        out[at] = _V2
        out[at + 1] = plen
        out[at + 2] = _SIGNED if signed else 0
        out[at + 3] = 0
        out[at + 4] = (seq0 + j) & 0xFF
        out[at + 5] = sysid
        out[at + 6] = compid
        out[at + 7] = msgid & 0xFF
        out[at + 8] = (msgid >> 8) & 0xFF
        out[at + 9] = (msgid >> 16) & 0xFF
        body = at + _HEADER_LEN
        out[body : body + plen] = payloads[a:b]
        c = _crc_extra(_x25(out, at + 1, body + plen, 0xFFFF), crc_extra[msgid])
        out[body + plen] = c & 0xFF
        out[body + plen + 1] = c >> 8
        at = body + plen + 2
        if signed:
            out[at] = link_id
            ts = ts0 + j
            for i in range(6):
                out[at + 1 + i] = (ts >> (8 * i)) & 0xFF
            at += _SIG_LEN
        ends[j] = at
    return at


@njit(cache=True)
def _build_rows(
    rows, offsets, msgids, crc_extra, seq0, sysid, compid, signed, link_id, ts0
):  # pragma: no cover - compiled
    """One datagram per row of ``rows`` (each row the same messages' full payloads), in row
    order, sequence numbers and timestamps running on: (bytes, ends of the datagrams, ends of
    the frames)."""
    n, k = rows.shape[0], msgids.size
    tail = _SIG_LEN if signed else 0
    per = int(offsets[k] - offsets[0]) + k * (_MIN_FRAME + tail)
    out = np.zeros(n * per, dtype=np.uint8)
    ends = np.zeros(n, dtype=np.int64)
    frame_ends = np.zeros(n * k, dtype=np.int64)
    at = 0
    for r in range(n):
        at = _frames_into(
            out, at, rows[r], offsets, msgids, crc_extra, seq0 + r * k, sysid, compid, signed,
            link_id, ts0 + r * k, frame_ends[r * k : (r + 1) * k],
        )  # fmt: skip
        ends[r] = at
    return out[:at], ends, frame_ends


def build(
    payloads: np.ndarray,
    offsets: np.ndarray,
    msgids: np.ndarray,
    seq0: int,
    sysid: int,
    compid: int,
    secret: bytes | None,
    link_id: int = 0,
    timestamp0: int = 0,
) -> bytes:
    """One datagram of messages ``msgids[j]`` with full payloads
    ``payloads[offsets[j]:offsets[j+1]]``: sequence numbers from ``seq0``, signed with
    ``secret`` (None: unsigned) on ``link_id`` with timestamps ``timestamp0``, +1, …"""
    if payloads.dtype != np.uint8 or offsets.dtype != np.int64 or msgids.dtype != np.int64:
        raise TypeError(
            f"frame_kernels.build: payloads uint8, offsets and msgids int64; got "
            f"{payloads.dtype}, {offsets.dtype}, {msgids.dtype}"
        )
    if len(offsets) != len(msgids) + 1:
        raise ValueError(f"frame_kernels.build: {len(msgids)} messages need {len(msgids) + 1} "
                         f"offsets, got {len(offsets)}")  # fmt: skip
    data, _ = build_rows(
        payloads[None, offsets[0] :], offsets - offsets[0], msgids, seq0, sysid, compid, secret,
        link_id, timestamp0,
    )  # fmt: skip
    return data.tobytes()


def build_rows(
    rows: np.ndarray,
    offsets: np.ndarray,
    msgids: np.ndarray,
    seq0: int,
    sysid: int,
    compid: int,
    secret: bytes | None,
    link_id: int = 0,
    timestamp0: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`build` of each row of ``rows`` (uint8 (n, offsets[-1])) in turn, in one call,
    the sequence numbers and timestamps running on from row to row: (bytes, ends), datagram r
    being ``bytes[ends[r - 1]:ends[r]]`` (from 0 for r = 0)."""
    ok = rows.dtype == np.uint8 and rows.ndim == 2
    if not ok or offsets.dtype != np.int64 or msgids.dtype != np.int64:
        raise TypeError(
            f"frame_kernels.build_rows: rows 2-D uint8, offsets and msgids int64; got "
            f"{rows.ndim}-D {rows.dtype}, {offsets.dtype}, {msgids.dtype}"
        )
    if len(offsets) != len(msgids) + 1 or rows.shape[1] < offsets[-1]:
        raise ValueError(
            f"frame_kernels.build_rows: {len(msgids)} messages need {len(msgids) + 1} offsets "
            f"within a row of {rows.shape[1]} bytes"
        )
    if secret is not None and len(secret) != 32:
        raise ValueError(f"a MAVLink 2 signing key is 32 bytes, got {len(secret)}")
    out, ends, frame_ends = _build_rows(
        rows, offsets, msgids, CRC_EXTRA, seq0, sysid, compid, secret is not None, link_id,
        timestamp0,
    )  # fmt: skip
    if secret is not None:
        sign_frames(out, frame_ends.tolist(), secret)
    return out, ends


def records(table: np.ndarray, payloads: np.ndarray, cls: type) -> tuple[np.ndarray, np.ndarray]:
    """(rows, recs): the table rows of message class ``cls``, and their full payloads as
    records of its layout (:func:`record_dtype`), e.g. ``recs["x"]``."""
    rows = np.flatnonzero(table[:, MSGID] == cls.id)
    dt = record_dtype(cls)
    idx = table[rows, PAYLOAD_AT][:, None] + np.arange(dt.itemsize)
    return rows, payloads[idx].view(dt).reshape(-1)


def precompile() -> None:
    """Call every kernel once (unsigned and signed: the same types), so their compiled code is
    in numba's on-disk cache, or loaded into this process, before a run's first step needs it."""
    key = bytes(32)
    one = np.zeros((1, 9), dtype=np.uint8)
    offsets, ids = np.array([0, 9], dtype=np.int64), np.zeros(1, dtype=np.int64)
    for secret in (None, key):
        data = build(one[0], offsets, ids, 0, 1, 1, secret)
        scan(data, secret)
        scan_many([data, data], secret)
        build_rows(one, offsets, ids, 0, 1, 1, secret)
