"""A MAVLink 2 link: one local identity (sysid, compid) over one UDP endpoint.

``send`` packs several messages into one datagram (frames concatenated); ``receive`` drains the
socket and parses every frame of every datagram with pymavlink's parser in robust mode, so
garbage, bad CRCs and truncated frames are counted per peer and never raise. With a signing
key every outgoing frame is signed and every incoming frame must carry a valid signature with
a fresh timestamp: unsigned, wrongly signed and replayed frames are dropped and counted.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, fields
from types import TracebackType
from typing import NamedTuple

import numpy as np

from mavwire import frame_kernels as fk
from mavwire.endpoint import Address, UdpEndpoint
from mavwire.errors import WireError
from mavwire.framing import (
    RawPayload,
    build_message,
    pack_frame,
    pack_payload,
    parse_frames,
    signature_ok,
)
from mavwire.generated import mqs as mav
from mavwire.signing import DUPLICATE, REORDERED, REPLAYED, ReplayGuard, SigningKey

# MAVLink 2 signing timestamps count 10 µs units since 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX_S = 1420070400
# An observer of traffic (e.g. the MCAP logbook): (direction "in" | "out", datagram, peer);
# "in" holds the frames the link admitted, what it refused goes to a RejectObserver.
DatagramObserver = Callable[[str, bytes, "Address"], None]
# Of each datagram the link refused frames of: (datagram as received, sender, the counters it
# moved, e.g. {"replayed": 2}; an empty datagram moves none and is given as {"empty": 1}).
RejectObserver = Callable[[bytes, "Address", dict[str, int]], None]

# What Link.pack frames: a message object, or a message's id, crc_extra and payload.
Outgoing = mav.MAVLink_message | RawPayload

# pymavlink accepts a new signed stream at most one minute behind its own timestamp.
NEW_STREAM_WINDOW = 6000 * 1000


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing timestamp (10 µs units since 2015-01-01) of a UNIX time in seconds."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


@dataclass
class PeerStats:
    """Frame counters of one peer (source address). ``received`` counts accepted frames;
    those of :data:`REJECTIONS` the frames (or runs of bytes) refused, by reason."""

    datagrams: int = 0
    received: int = 0
    bad_crc: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    duplicate: int = 0  # signed: a byte-identical copy of a frame just accepted (dropped)
    reordered: int = 0  # signed: accepted from behind the stream's newest (delivered)
    garbage: int = 0
    truncated: int = 0
    foreign: int = 0  # a frame from a system id outside the link's ``accept_sysids``
    malformed: int = 0
    unknown: int = 0

    @property
    def dropped(self) -> int:
        """Every frame (or run of garbage bytes) received but not delivered."""
        return sum(getattr(self, name) for name in REJECTIONS)

    def copy(self) -> PeerStats:
        return PeerStats(**{f.name: getattr(self, f.name) for f in fields(self)})

    def rejections_since(self, before: PeerStats) -> dict[str, int]:
        """The rejection counters that moved since ``before`` (a copy of these): by how much."""
        out = {}
        for name in REJECTIONS:
            n = getattr(self, name) - getattr(before, name)
            if n:
                out[name] = n
        return out

    def __iadd__(self, other: PeerStats) -> PeerStats:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))
        return self


# PeerStats counters of refused frames (the others count datagrams, deliveries, reordering)
REJECTIONS = tuple(
    f.name for f in fields(PeerStats) if f.name not in ("datagrams", "received", "reordered")
)


@dataclass(frozen=True)
class Inbound:
    """One accepted frame: the parsed message, the sender's (sysid, compid) and address."""

    msg: mav.MAVLink_message
    sysid: int
    compid: int
    addr: Address


def foreign(accept_sysids: frozenset[int] | None, sysid: int) -> bool:
    """The rule of ``Link(accept_sysids=...)``, for every path: a frame of ``sysid`` is refused
    (counted as ``foreign``) when the link names the system ids it accepts and not this one."""
    return accept_sysids is not None and sysid not in accept_sysids


class _SigningMAVLink(mav.MAVLink):
    """pymavlink's MAVLink with a stricter signature check that records why it failed.

    pymavlink stores a stream's timestamp before comparing the signature, so one forged frame
    with a far-future timestamp would lock the genuine sender out; here the signature is
    verified first and the timestamp rules apply only to authentic frames: a new stream at most
    one minute old; then `ReplayGuard`'s window (a network's duplicates and reordering are
    told from replays).
    """

    last_reject: str = ""  # why the last frame was refused
    reordered = 0  # authentic frames accepted from behind the stream's newest (ReplayGuard)

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.guard = ReplayGuard(new_stream_window=NEW_STREAM_WINDOW)
        #: the system ids whose frames may be delivered (None: any); see `Link`
        self.accept_sysids: frozenset[int] | None = None
        #: why each frame of the datagram being parsed was refused, by its bytes: pymavlink's parser
        #: hands back only "Invalid signature", and a datagram may mix replays and forgeries
        self.rejects: dict[bytes, str] = {}

    def _refuse(self, msgbuf: bytes | bytearray, reason: str) -> bool:
        self.last_reject = reason
        self.rejects[bytes(msgbuf)] = reason
        return False

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        secret = self.signing.secret_key
        assert secret is not None
        if not signature_ok(secret, msgbuf):
            return self._refuse(msgbuf, "bad_signature")
        return self.admit(msgbuf, srcSystem, srcComponent)

    def admit(self, msgbuf: bytes | bytearray, srcSystem: int, srcComponent: int) -> bool:
        """The timestamp rules for an authentic frame (its signature checked): False (and
        ``last_reject`` says why) for a frame of a system id not accepted, a duplicate or a
        replay. A refused sender's frames are never recorded: they cannot move a stream on."""
        if foreign(self.accept_sysids, srcSystem):
            return self._refuse(msgbuf, "foreign")
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream_key = (msgbuf[-13], srcSystem, srcComponent)
        verdict = self.guard.check(
            stream_key, timestamp, bytes(msgbuf[-6:]), self.signing.timestamp
        )
        if verdict in (DUPLICATE, REPLAYED):
            return self._refuse(msgbuf, verdict)
        self.reordered += verdict == REORDERED
        self.signing.timestamp = max(self.signing.timestamp, timestamp)
        return True


class RawBatch(NamedTuple):
    """What ``Link.receive_batch`` took: the accepted frames of clean datagrams as arrays, no
    object per frame, and the frames of the other datagrams as the exact path parses them."""

    table: np.ndarray  # int64 (n, frame_kernels.N_COLUMNS), arrival order; ADDR indexes addrs
    payloads: np.ndarray  # uint8: frame r's full payload starts at table[r, PAYLOAD_AT]
    addrs: list[Address]
    slow: list[tuple[int, Inbound]]  # (table rows that arrived before it, frame)

    def records(self, cls: type) -> tuple[np.ndarray, np.ndarray]:
        """(table rows, records) of the frames of message class ``cls``, see
        :func:`frame_kernels.records`."""
        return fk.records(self.table, self.payloads, cls)


_NO_ROWS = np.zeros((0, fk.N_COLUMNS), dtype=np.int64)
_NO_BYTES = np.zeros(0, dtype=np.uint8)


class HotFrame(NamedTuple):
    """An accepted frame of a message id the receiver asked for raw (``Link.receive(hot)``):
    no message object, its full payload for the class's generated ``unpacker``, and the frame
    itself (``message_of`` makes the object the exact path would have)."""

    msgid: int
    sysid: int
    compid: int
    addr: Address
    payload: bytes
    frame: bytes


def message_of(hot: HotFrame) -> mav.MAVLink_message:
    """The message object ``Link.receive()`` would have delivered for ``hot``."""
    frame = bytearray(hot.frame)
    signed = bool(frame[2] & mav.MAVLINK_IFLAG_SIGNED)
    end = len(frame) - (mav.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0) - 2
    crc = frame[end] | frame[end + 1] << 8
    return build_message(mav.mavlink_map[hot.msgid], frame, end, crc, signed)


class Link:
    """MAVLink 2 over one :class:`UdpEndpoint` as (``sysid``, ``compid``).

    ``key=None`` disables signing (for tools that cannot sign): frames go out unsigned and any
    frame is accepted. ``time_fn`` (UNIX seconds) seeds the signing timestamp. Give each Link
    that talks to the same receiver its own ``link_id`` (signing streams are per link id).
    ``observer`` (optional) sees every datagram sent, and of every datagram received the frames
    the link admitted (the datagram itself when it admitted all); ``on_reject`` (optional)
    sees each received datagram it refused any frame of, with the counters that moved: the
    link does not know what they do with them (log them, count them). ``accept_sysids``
    (optional) are the system ids whose frames the link delivers: a frame from any other, even
    validly signed, is refused and counted as ``foreign`` under its sender's address.
    """

    def __init__(
        self,
        endpoint: UdpEndpoint,
        sysid: int,
        compid: int,
        key: SigningKey | None,
        *,
        link_id: int = 0,
        time_fn: Callable[[], float] = time.time,
        observer: DatagramObserver | None = None,
        on_reject: RejectObserver | None = None,
        accept_sysids: Iterable[int] | None = None,
    ) -> None:
        for name, v in (("sysid", sysid), ("compid", compid)):
            if not 1 <= v <= 255:
                raise WireError(f"Link {name}={v} must be in 1..255")
        if not 0 <= link_id <= 255:
            raise WireError(f"Link link_id={link_id} must be in 0..255")
        self.endpoint = endpoint
        self.sysid = sysid
        self.compid = compid
        self.key = key
        self._mav = _SigningMAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._mav.robust_parsing = True
        self.accept_only(accept_sysids)
        if key is not None:
            self._mav.signing.secret_key = key.secret
            self._mav.signing.sign_outgoing = True
            self._mav.signing.link_id = link_id
            self._mav.signing.timestamp = signing_timestamp(time_fn())
        self._stats: dict[Address, PeerStats] = {}
        self._peers: dict[int, Address] = {}
        self._observer = observer
        self._on_reject = on_reject

    # --- sending ---------------------------------------------------------------------------

    def accept_only(self, sysids: Iterable[int] | None) -> None:
        """Hear only these system ids from now on (None: every one); others are "foreign"."""
        self.accept_sysids = None if sysids is None else frozenset(sysids)
        self._mav.accept_sysids = self.accept_sysids

    def pack(self, msgs: Iterable[Outgoing]) -> bytes:
        """Frames of ``msgs`` (signed if keyed), concatenated in order; each frame takes the
        next sequence number, as pymavlink's own ``send`` does (receivers count drops by it).
        A :class:`RawPayload` is framed as its message would be."""
        mv = self._mav
        sysid, compid, signing = self.sysid, self.compid, mv.signing
        out = []
        for m in msgs:
            if type(m) is RawPayload:
                out.append(pack_payload(*m, mv.seq, sysid, compid, signing))
            else:
                out.append(pack_frame(m, mv.seq, sysid, compid, signing))
            mv.seq = (mv.seq + 1) % 256
        return b"".join(out)

    def pack_unsent(self, msgs: Iterable[Outgoing]) -> bytes:
        """The bytes `pack` gives, for a datagram that will not be sent (a warm-up): the
        sequence number is left where it was, so receivers count no drop for it."""
        seq = self._mav.seq
        try:
            return self.pack(msgs)
        finally:
            self._mav.seq = seq

    def send(self, msgs: Iterable[Outgoing], addr: Address) -> bool:
        """Send ``msgs`` to ``addr`` as one datagram; False if the OS dropped it."""
        return self._send(self.pack(msgs), addr)

    def send_many(self, msgs: Iterable[Outgoing], addrs: Iterable[Address]) -> int:
        """Send the same datagram of ``msgs`` (packed and signed once) to every address in
        ``addrs``; the number the OS accepted."""
        data = self.pack(msgs)
        return sum(self._send(data, addr) for addr in addrs)

    def pack_payloads(self, msgids: np.ndarray, payloads: np.ndarray, offsets: np.ndarray) -> bytes:
        """The frames ``pack`` gives for messages ``msgids[j]`` (int64) with full payloads
        ``payloads[offsets[j]:offsets[j + 1]]`` (uint8; offsets int64, k + 1 of them), built in
        one compiled call (``frame_kernels.build``; the signatures hashlib's), no message object."""
        mv = self._mav
        sign = mv.signing
        signed = sign.secret_key is not None and sign.sign_outgoing
        data = fk.build(
            payloads,
            offsets,
            msgids,
            mv.seq,
            self.sysid,
            self.compid,
            sign.secret_key if signed else None,
            sign.link_id,
            sign.timestamp,
        )
        self.framed(len(msgids))
        return data

    def pack_rows(
        self, msgids: np.ndarray, rows: np.ndarray, offsets: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pack_payloads` of each row of ``rows`` in turn (the same bytes, sequence
        numbers and signing timestamps), framed in one compiled call: (bytes, ends), datagram r
        being ``bytes[ends[r - 1]:ends[r]]`` (from 0)."""
        mv = self._mav
        sign = mv.signing
        signed = sign.secret_key is not None and sign.sign_outgoing
        data, ends = fk.build_rows(
            rows, offsets, msgids, mv.seq, self.sysid, self.compid,
            sign.secret_key if signed else None, sign.link_id, sign.timestamp,
        )  # fmt: skip
        self.framed(len(msgids) * len(rows))
        return data, ends

    def framed(self, n_frames: int) -> None:
        """``n_frames`` frames were framed under this link's sequence numbers and signing
        clock (by the framing kernels given them): move both on past those frames."""
        mv = self._mav
        sign = mv.signing
        mv.seq = (mv.seq + n_frames) % 256
        if sign.secret_key is not None and sign.sign_outgoing:
            sign.timestamp += n_frames

    def send_rows(self, data: np.ndarray, ends: np.ndarray, addrs: list[Address]) -> int:
        """Send each datagram of a :meth:`pack_rows` result (datagram r to ``addrs[r]``; the
        observer sees each); how many the OS accepted."""
        raw, a, ok = data.tobytes(), 0, 0
        for addr, b in zip(addrs, ends.tolist(), strict=True):
            ok += self._send(raw[a:b], addr)
            a = b
        return ok

    def send_payloads(
        self, msgids: np.ndarray, payloads: np.ndarray, offsets: np.ndarray, addr: Address
    ) -> bool:
        """Send :meth:`pack_payloads` as one datagram to ``addr``; False if the OS dropped it."""
        return self._send(self.pack_payloads(msgids, payloads, offsets), addr)

    def _send(self, data: bytes, addr: Address) -> bool:
        if self._observer is not None:
            self._observer("out", data, addr)
        return self.endpoint.send(data, addr)

    def send_to(self, sysid: int, msgs: Iterable[Outgoing]) -> bool:
        """Send ``msgs`` as one datagram to where ``sysid``'s frames come from (routing by
        sysid on a shared port); WireError if no frame from ``sysid`` was accepted yet."""
        addr = self._peers.get(sysid)
        if addr is None:
            raise WireError(
                f"no accepted frame from sysid {sysid} yet; known sysids: {sorted(self._peers)}"
            )
        return self._send(self.pack(msgs), addr)

    # --- receiving -------------------------------------------------------------------------

    def receive(self, hot: frozenset[int] = frozenset()) -> list[Inbound | HotFrame]:
        """Every accepted frame of every datagram queued now, in arrival order (message ids in
        ``hot`` as a :class:`HotFrame` where the datagram is clean, see ``parse_datagram``)."""
        out: list[Inbound | HotFrame] = []
        for data, addr in self.endpoint.recv_all():
            out.extend(self.parse_datagram(data, addr, hot))
        return out

    def receive_batch(self, wait_s: float = 0.0) -> RawBatch:
        """Every datagram queued now, as :meth:`receive` takes them (same checks, same counts),
        with the accepted frames of clean datagrams as one table and one payload buffer;
        with ``wait_s`` > 0, after waiting that long at most for one to arrive (nothing, if
        none did)."""
        if wait_s > 0 and not self.endpoint.wait(wait_s):
            return RawBatch(_NO_ROWS, _NO_BYTES, [], [])
        return self.parse_batch(self.endpoint.recv_all())

    def parse_batch(self, datagrams: Iterable[tuple[bytes, Address]]) -> RawBatch:
        """:meth:`receive_batch` of these (datagram, sender) pairs, in order. Several are cut
        and checked in one compiled call (``frame_kernels.scan_many``), then each passes the
        link's counters and timestamp rules in turn, as one alone would."""
        if not isinstance(datagrams, list):
            datagrams = list(datagrams)
        table_all, payloads, first, clean, runs = self._scan_all(datagrams)
        tables, addrs, slow = [], [], []
        where: dict[Address, int] = {}
        n_rows = 0
        for i, (data, addr) in enumerate(datagrams):
            st = self._note_datagram(addr)
            if not clean[i]:
                slow.extend((n_rows, item) for item in self._parse_exact(data, addr, st))
                continue
            a, b = first[i], first[i + 1]
            if a == b:
                self._seen(data, addr, b"", {"empty": 1})
                continue
            table, refused = self._admit_clean(data, (table_all[a:b], None, runs[i]), st)
            self._seen_clean(data, addr, table, refused)
            if not len(table):
                continue
            self._deliver(table, runs[i], addr, st)
            ai = where.get(addr)
            if ai is None:
                ai = where[addr] = len(addrs)
                addrs.append(addr)
            table[:, fk.ADDR] = ai
            tables.append(table)
            n_rows += len(table)
        if not tables:
            return RawBatch(_NO_ROWS, _NO_BYTES, addrs, slow)
        if n_rows == len(table_all):  # every frame admitted: the views fill the whole table
            return RawBatch(table_all, payloads, addrs, slow)
        return RawBatch(np.concatenate(tables), payloads, addrs, slow)

    def _scan_all(self, datagrams: list[tuple[bytes, Address]]) -> tuple:
        """``frame_kernels.scan_many``'s (table, payloads, first rows, clean, one run) of the
        datagrams under this link's key: one alone through :meth:`_scan`, and none clean under
        a custom signing policy (the parser then decides each)."""
        n = len(datagrams)
        if n == 0:
            return _NO_ROWS, _NO_BYTES, [0], [], []
        if n == 1:
            got = self._scan(datagrams[0][0])
            if got is None:
                return _NO_ROWS, _NO_BYTES, [0, 0], [False], [False]
            table, payloads, one_run = got
            return table, payloads, [0, len(table)], [True], [one_run]
        sign = self._mav.signing
        got = None
        if sign.allow_unsigned_callback is None:
            got = fk.scan_many([d for d, _ in datagrams], sign.secret_key)
        if got is None:
            return _NO_ROWS, _NO_BYTES, [0] * (n + 1), [False] * n, [False] * n
        return got

    def wait(self, timeout_s: float) -> bool:
        """Block at most ``timeout_s`` until a datagram is readable."""
        return self.endpoint.wait(timeout_s)

    def parse_datagram(
        self, data: bytes, addr: Address, hot: frozenset[int] = frozenset()
    ) -> list[Inbound | HotFrame]:
        """Parse one datagram from ``addr``; count what is rejected; never raises on content.

        A datagram of clean frames (``frame_kernels.scan``: the common case) is taken in one
        pass: the timestamp rules (for a run of one stream at once), then each frame's message
        object, or for a message id in ``hot`` a :class:`HotFrame` (no object: the caller
        decodes the payloads as arrays). Anything else goes through ``framing.parse_frames``
        frame by frame (hot ids too)."""
        st = self._note_datagram(addr)
        got = self._scan(data)
        if got is None:
            return self._parse_exact(data, addr, st)
        table, refused = self._admit_clean(data, got, st)
        if not len(got[0]):
            self._seen(data, addr, b"", {"empty": 1})
            return []
        payloads = got[1]
        keyed = self._mav.signing.secret_key is not None
        out: list[Inbound | HotFrame] = []
        malformed: list[int] = []  # rows whose message could not be built: refused too
        for r, (start, end, msgid, crc, at) in enumerate(
            table[:, [fk.START, fk.END, fk.MSGID, fk.CRC, fk.PAYLOAD_AT]].tolist()
        ):
            frame = data[start:end]
            cls = mav.mavlink_map[msgid]
            if msgid in hot:
                payload = payloads[at : at + cls.unpacker.size].tobytes()
                item: Inbound | HotFrame = HotFrame(msgid, frame[5], frame[6], addr, payload, frame)
            else:
                crc_at = end - start - (mav.MAVLINK_SIGNATURE_BLOCK_LEN if keyed else 0) - 2
                try:
                    msg = build_message(cls, bytearray(frame), crc_at, crc, keyed)
                except mav.MAVError:
                    self._mav.total_receive_errors += 1
                    st.malformed += 1
                    malformed.append(r)
                    continue
                item = Inbound(msg, frame[5], frame[6], addr)
            st.received += 1
            self._peers[frame[5]] = addr
            out.append(item)
        if malformed:
            refused = dict(refused or {})
            refused["malformed"] = refused.get("malformed", 0) + len(malformed)
            table = np.delete(table, malformed, axis=0)
        self._seen_clean(data, addr, table, refused)
        return out

    def _note_datagram(self, addr: Address) -> PeerStats:
        """A datagram came from ``addr``: its peer's counter goes up."""
        self._mav.rejects.clear()
        st = self._stats.get(addr)
        if st is None:
            st = self._stats[addr] = PeerStats()
        st.datagrams += 1
        return st

    def _seen(self, data: bytes, addr: Address, kept: bytes, refused: dict[str, int]) -> None:
        """The observers of a received datagram: the frames admitted (``kept``), and what was
        refused (``refused``, the counters it moved) with the datagram as it came."""
        if kept and self._observer is not None:
            self._observer("in", kept, addr)
        if refused and self._on_reject is not None:
            self._on_reject(data, addr, refused)

    def _seen_clean(
        self, data: bytes, addr: Address, table: np.ndarray, refused: dict[str, int] | None
    ) -> None:
        """:meth:`_seen` of a scanned datagram whose admitted rows are ``table``."""
        if not refused:
            if self._observer is not None:
                self._observer("in", data, addr)
            return
        kept = b"".join(data[a:b] for a, b in table[:, :2].tolist())
        self._seen(data, addr, kept, refused)

    def _scan(self, data: bytes) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """``frame_kernels.scan`` under this link's key; None for a custom signing policy."""
        sign = self._mav.signing
        if sign.allow_unsigned_callback is not None:
            return None
        return fk.scan(data, sign.secret_key)

    def _parse_exact(self, data: bytes, addr: Address, st: PeerStats) -> list[Inbound]:
        """A datagram the scan did not pass, through pymavlink's decoder frame by frame, every
        rejection counted by its reason."""
        m = self._mav
        watched = self._on_reject is not None or self._observer is not None
        before = st.copy() if watched else None  # what moved decides what the observers see
        self._reset_parser()
        reordered_before = m.reordered
        try:
            msgs, cut_short = parse_frames(m, data)
        except Exception:  # generated code: hostile bytes must never take a process down
            st.malformed += 1
            self._reset_parser()
            self._seen(data, addr, b"", {"malformed": 1})
            return []
        if cut_short:  # a frame cut short by the datagram's end
            st.truncated += 1
            self._reset_parser()
        st.reordered += m.reordered - reordered_before
        out: list[Inbound] = []
        for msg in msgs:
            kind = self._classify(msg)
            if kind:
                setattr(st, kind, getattr(st, kind) + 1)
                continue
            st.received += 1
            sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
            self._peers[sysid] = addr
            out.append(Inbound(msg, sysid, compid, addr))
        refused = {} if before is None else st.rejections_since(before)
        if not data:
            refused = {"empty": 1}
        if refused:
            self._seen(data, addr, b"".join(bytes(i.msg.get_msgbuf()) for i in out), refused)
        elif self._observer is not None:
            self._observer("in", data, addr)
        return out

    def _admit_clean(
        self, data: bytes, scanned: tuple, st: PeerStats
    ) -> tuple[np.ndarray, dict[str, int] | None]:
        """The rows of a scanned datagram whose frames pass the timestamp rules, with the
        frame-by-frame path's signing counters, and the rejection counters that moved (None:
        none); a datagram of one run newer than its stream's newest frame (the common case) is
        admitted at once (``ReplayGuard.accept_run``)."""
        table, _, one_run = scanned
        m = self._mav
        sign = m.signing
        n = len(table)
        if not n:
            return table, None
        ok = self.accept_sysids
        if sign.secret_key is None:
            if ok is None:
                return table, None
            keep = [r for r, s in enumerate(table[:, fk.SYSID].tolist()) if not foreign(ok, s)]
            if len(keep) == n:
                return table, None
            st.foreign += n - len(keep)
            return table[keep], {"foreign": n - len(keep)}
        sign.sig_count += n
        if one_run and not foreign(ok, int(table[0, fk.SYSID])):
            first = table[0].tolist()
            stream = (first[fk.LINK_ID], first[fk.SYSID], first[fk.COMPID])  # as `admit` keys it
            stamps = table[:, fk.TIMESTAMP].tolist()
            sigs = [data[e - 6 : e] for e in table[:, fk.END].tolist()]
            if m.guard.accept_run(stream, stamps, sigs):
                sign.goodsig_count += n
                if stamps[-1] > sign.timestamp:
                    sign.timestamp = stamps[-1]
                return table, None
        reordered_before = m.reordered
        keep = []
        refused: dict[str, int] = {}
        for r, (start, end) in enumerate(table[:, :2].tolist()):
            frame = data[start:end]
            if m.admit(frame, frame[5], frame[6]):
                sign.goodsig_count += 1
                keep.append(r)
            else:  # a duplicate or a replay, counted as such
                sign.badsig_count += 1
                m.total_receive_errors += 1
                why = m.last_reject
                setattr(st, why, getattr(st, why) + 1)
                refused[why] = refused.get(why, 0) + 1
        st.reordered += m.reordered - reordered_before
        if len(keep) == n:
            return table, None
        return table[keep], refused

    def _deliver(self, table: np.ndarray, one_run: bool, addr: Address, st: PeerStats) -> None:
        """Admitted frames of one datagram: counted, and their senders routed to ``addr``."""
        st.received += len(table)
        if one_run:
            self._peers[int(table[0, fk.SYSID])] = addr
        else:
            for sysid in table[:, fk.SYSID].tolist():
                self._peers[sysid] = addr

    def _classify(self, msg: mav.MAVLink_message) -> str:
        """'' for a deliverable frame, else the PeerStats counter it belongs to."""
        if isinstance(msg, mav.MAVLink_bad_data):
            reason = str(msg.reason)
            if reason == "Bad prefix":
                return "garbage"
            if reason.startswith("invalid MAVLink CRC"):
                return "bad_crc"
            if reason == "Invalid signature":
                raw = bytes(msg.data)
                signed = raw[:1] == b"\xfd" and len(raw) > 2 and raw[2] & mav.MAVLINK_IFLAG_SIGNED
                return self._mav.rejects.get(raw, "bad_signature") if signed else "unsigned"
            return "malformed"
        if isinstance(msg, mav.MAVLink_unknown):
            return "unknown"
        if foreign(self.accept_sysids, msg.get_srcSystem()):
            return "foreign"  # unsigned links (a signed one refused it in `admit`)
        return ""

    def _reset_parser(self) -> None:
        # Datagrams are whole: bytes left over from one must never prefix the next.
        m = self._mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mav.HEADER_LEN_V1 + 2
        m.have_prefix_error = False

    # --- bookkeeping -----------------------------------------------------------------------

    def stats(self, addr: Address | None = None) -> PeerStats:
        """Counters of one peer address, or the sum over all peers (a copy)."""
        if addr is not None:
            return self._stats.get(addr, PeerStats()).copy()
        total = PeerStats()
        for s in self._stats.values():
            total += s
        return total

    @property
    def peer_addresses(self) -> dict[Address, PeerStats]:
        """Copies of the per-address counters."""
        return {a: s.copy() for a, s in self._stats.items()}

    def address_of(self, sysid: int) -> Address | None:
        """Address the last accepted frame from ``sysid`` came from (routing by sysid)."""
        return self._peers.get(sysid)

    def close(self) -> None:
        """Close the endpoint."""
        self.endpoint.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
