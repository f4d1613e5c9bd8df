"""Every datagram queued on a link's socket received, cut, checked and admitted in one compiled
call (`Link.receive_batch`): the C library's ``recvfrom`` in a loop, `frame_kernels._scan_many`
(CRC, signature), then the replay rules of the common case, on an array mirror of the link's
`ReplayGuard`: each datagram one run of a known stream, newer than the stream's newest frame,
within its window's room. What the Python path would take the same way is taken here; any
datagram that is not (damaged, foreign, replayed, reordered, a new stream, a full window)
hands the whole batch back, received, to `Link.parse_batch`, which decides it as it always has.
The link then books what was admitted (`Link._book_received`): counters, the guard's record,
routes, signing clock, so both paths leave it in the same state
(tests/test_wire_native_receive.py compares them over hostile traffic).
"""

from __future__ import annotations

import errno as _errno
import math

import numpy as np
from numba import njit

from mavwire import frame_kernels as fk
from mavwire import native_socket as sock
from mavwire.endpoint import MAX_DATAGRAM

NOTHING, TAKEN, HANDED_BACK, FAILED = 0, 1, 2, 3
#: a call stops receiving at this many datagrams, or when its buffer has no room for one more
#: of the largest size; the rest stay queued for the next call
MAX_BATCH = 1024
BUFFER_BYTES = 1 << 19
_EAGAIN, _ECONNREFUSED, _EINTR = _errno.EAGAIN, _errno.ECONNREFUSED, _errno.EINTR


@njit(cache=True)
def _recv_queued(fd, rx, bounds, srcs, src_len, n, used):  # pragma: no cover - compiled
    """Receive every datagram queued now after the ``n`` already in ``rx`` (``used`` bytes):
    datagram i into rx[bounds[i]:bounds[i + 1]], its sender's ``struct sockaddr_in`` into
    srcs[i]; (recvfrom did not fail, datagrams, bytes). Stops early at the buffers' room."""
    while n < bounds.size - 1 and rx.size - used >= MAX_DATAGRAM:
        src_len[0] = sock.SOCKADDR_IN_BYTES
        got = sock.recvfrom(fd, rx.ctypes.data + used, MAX_DATAGRAM, sock.MSG_DONTWAIT,
                            srcs.ctypes.data + n * sock.SOCKADDR_IN_BYTES,
                            src_len.ctypes.data)  # fmt: skip
        if got < 0:
            e = sock.errno()
            if e == _ECONNREFUSED or e == _EINTR:  # an earlier send's ICMP error: go on
                continue
            return e == _EAGAIN, n, used
        used += got
        n += 1
        bounds[n] = used
    return True, n, used


@njit(cache=True)
def _admit(table, first, clean, runs, signed, streams, newest, room):  # pragma: no cover
    """True if every datagram (frames table[first[i]:first[i + 1]]) is one the link admits
    at once: clean and, signed, one run of a known stream (``streams`` rows: link id, sysid,
    compid) newer than its ``newest`` within its window's ``room``; each admitted moves its
    stream's ``newest`` and ``room`` on (also when a later one is not)."""
    for i in range(clean.size):
        a, b = first[i], first[i + 1]
        if not clean[i]:
            return False
        if a == b or not signed:
            continue
        if not runs[i]:
            return False
        s = -1
        for j in range(streams.shape[0]):
            if (
                streams[j, 0] == table[a, fk.LINK_ID]
                and streams[j, 1] == table[a, fk.SYSID]
                and streams[j, 2] == table[a, fk.COMPID]
            ):
                s = j
                break
        if s < 0 or table[a, fk.TIMESTAMP] <= newest[s] or b - a > room[s]:
            return False
        newest[s] = table[b - 1, fk.TIMESTAMP]
        room[s] -= b - a
    return True


@njit(cache=True)
def _number_senders(table, first, srcs, slot, slot_src):  # pragma: no cover - compiled
    """Each datagram's sender slot (−1: no frames), distinct ``srcs`` rows numbered in order
    of their first frames as `Link.parse_batch` numbers addresses, into the table's ADDR
    column; ``slot_src[j]``: the datagram slot j first came in. Returns the slots."""
    n_slots = 0
    for i in range(slot.size):
        slot[i] = -1
        a, b = first[i], first[i + 1]
        if a == b:
            continue
        for j in range(n_slots):  # the sender's slot: its address seen before?
            d = slot_src[j]
            same = True
            for c in range(sock.SOCKADDR_IN_BYTES):
                if srcs[d, c] != srcs[i, c]:
                    same = False
                    break
            if same:
                slot[i] = j
                break
        if slot[i] < 0:
            slot[i] = n_slots
            slot_src[n_slots] = i
            n_slots += 1
        table[a:b, fk.ADDR] = slot[i]
    return n_slots


@njit(cache=True)
def _receive(
    fd, pfd, timeout_ms, rx, bounds, srcs, src_len, signed, crc_extra, full_size, secret,
    streams, newest, room,
):  # fmt: skip  # pragma: no cover - compiled
    """With ``timeout_ms`` > 0, first wait that long at most for a datagram (``pfd``: the
    socket's `native_socket.pollfd`; NOTHING on the timeout or a signal). Then (code,
    datagrams, bytes, table, payloads, first row per datagram, address slot per datagram (−1:
    no frames), the datagram each slot first came in, slots): `_recv_queued`, cut and checked
    (`frame_kernels._scan_many`), `_admit`, `_number_senders`. TAKEN: every datagram
    admitted, ``newest`` and ``room`` moved on; HANDED_BACK: some datagram is not, nothing
    booked (``newest`` and ``room`` may have moved: the caller rebuilds them); FAILED:
    recvfrom failed (the caller asks the socket itself, which raises)."""
    no_rows = np.zeros((0, fk.N_COLUMNS), dtype=np.int64)
    no_bytes = np.zeros(0, dtype=np.uint8)
    no_ints = np.zeros(0, dtype=np.int64)
    if timeout_ms > 0 and sock.poll(pfd.ctypes.data, 1, timeout_ms) <= 0:
        return NOTHING, 0, 0, no_rows, no_bytes, no_ints, no_ints, no_ints, 0
    ok, n, used = _recv_queued(fd, rx, bounds, srcs, src_len, 0, 0)
    code = TAKEN if ok else FAILED
    if n == 0:
        return code if code == FAILED else NOTHING, 0, 0, no_rows, no_bytes, no_ints, no_ints, \
            no_ints, 0  # fmt: skip
    table, full, first, clean, runs = fk._scan_many(
        rx[:used], bounds[: n + 1], signed, crc_extra, full_size, secret
    )
    slot = np.full(n, -1, dtype=np.int64)
    slot_src = np.zeros(n, dtype=np.int64)
    if not _admit(table, first, clean, runs, signed, streams, newest, room):
        return HANDED_BACK, n, used, table, full, first, slot, slot_src, 0
    n_slots = _number_senders(table, first, srcs, slot, slot_src)
    return code, n, used, table, full, first, slot, slot_src, n_slots


class NativeReceiver:
    """One socket's receive buffers and the array mirror of its link's replay guard
    (rebuilt whenever the guard changed outside this path: its ``version``)."""

    def __init__(self, fd: int, guard, secret: bytes | None) -> None:
        self.fd = fd
        self.pfd = sock.pollfd(fd)
        self.guard = guard
        self.signed = secret is not None
        self.secret = fk._NO_SECRET if secret is None else fk._secret_array(secret)
        self.rx = np.zeros(BUFFER_BYTES, dtype=np.uint8)
        self.bounds = np.zeros(MAX_BATCH + 1, dtype=np.int64)
        self.srcs = np.zeros((MAX_BATCH, sock.SOCKADDR_IN_BYTES), dtype=np.uint8)
        self.src_len = np.zeros(1, dtype=np.uint32)
        self.version = -1
        self.stream_keys: list[tuple] = []
        self.streams = np.zeros((0, 3), dtype=np.int64)
        self.newest = np.zeros(0, dtype=np.int64)
        self.room = np.zeros(0, dtype=np.int64)
        self._addrs: dict[bytes, tuple[str, int]] = {}

    def mirror(self) -> None:
        """Bring the streams' newest timestamps and room up to the guard's (if it changed)."""
        g = self.guard
        if g.version == self.version:
            return
        self.stream_keys = list(g._newest)
        self.streams = np.array(self.stream_keys, dtype=np.int64).reshape(-1, 3)
        self.newest = np.array([g._newest[s] for s in self.stream_keys], dtype=np.int64)
        self.room = np.array([g.room(s) for s in self.stream_keys], dtype=np.int64)
        self.version = g.version

    def receive(self, wait_s: float = 0.0) -> tuple:
        """:func:`_receive` on this socket (after waiting at most ``wait_s`` for a datagram),
        the mirror brought up to date first."""
        if self.signed:
            self.mirror()
        timeout_ms = min(int(math.ceil(wait_s * 1000.0)), 2**31 - 1) if wait_s > 0 else 0
        out = _receive(
            self.fd, self.pfd, timeout_ms, self.rx, self.bounds, self.srcs, self.src_len,
            self.signed, fk.CRC_EXTRA, fk.FULL_SIZE, self.secret, self.streams, self.newest,
            self.room,
        )  # fmt: skip
        if out[0] == HANDED_BACK:
            self.version = -1  # the kernel may have moved the mirror on: rebuild it
        return out

    def address(self, i: int) -> tuple[str, int]:
        """The sender of datagram i of the last call."""
        raw = self.srcs[i].tobytes()
        addr = self._addrs.get(raw)
        if addr is None:
            addr = self._addrs[raw] = sock.address_of(raw)
        return addr


def precompile() -> None:
    """Load :func:`_receive` (signed and not) on no socket: nothing received; and the batch
    send beside it (`native_socket.send_each`), of nothing."""
    none = np.zeros(0, dtype=np.int64)
    sock.send_each(-1, np.zeros(1, dtype=np.uint8), none, np.zeros((0, 16), np.uint8), 1)
    for secret in (None, bytes(32)):
        r = NativeReceiver(-1, None, secret)
        r.rx = np.zeros(MAX_DATAGRAM, dtype=np.uint8)
        _receive(
            -1, r.pfd, 0, r.rx, r.bounds, r.srcs, r.src_len, r.signed, fk.CRC_EXTRA, fk.FULL_SIZE,
            r.secret, r.streams, r.newest, r.room,
        )  # fmt: skip
