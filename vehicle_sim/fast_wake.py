"""A vehicle's lockstep steps in one compiled call: wait for the fusion center's datagram
(``poll``), receive it, cut and check it (CRC, signature), step
(`vehicle_sim.fast_step.advance`), publish the truth on the board, a follower yield to its
in-neighbours until their truth is there and sense, then frame, sign and send the answer, and
wait for the next step's datagram (`wake_steps`); no Python between.

It takes only what the Python path would take the same way: a datagram alone in the socket,
clean, one run of the fusion center's known signing stream newer than its newest frame and
within the replay window, in the common form `advance` takes. Anything else is handed back
(the datagram in ``rx``, its sender in ``src``) to `VehicleProcess`'s Python path, which
parses it with whatever else is queued, as it always has. The steps answered in the call are
journaled; after it, the Python side books each as the link would have (counters, replay
window, routes, sequence numbers and signing timestamps: `FastWake.book_steps`, `book`), so
both paths leave the link in the same state (tests/test_vehicle_fast_step.py compares them
byte for byte, one step a call and many).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mavwire import frame_kernels as fk
from mavwire import native_socket as sock
from mavwire.endpoint import MAX_DATAGRAM, UdpEndpoint
from mavwire.ids import GCS_SYSID
from mavwire.truth_board import SLOTS, SPIN_S, _peek
from vehicle_sim.fast_step import IC_ON_BOARD, IC_OWN, LAYOUT, W_X, advance, sense_relative

NOTHING, HANDED_BACK, DONE = 0, 1, 2
MAX_STEPS = 64  # steps one call flies at most before the vehicle's Python looks round
_LOADED = False  # wake_steps loaded in this process (by `precompile`, on scratch arrays)


@njit(cache=True)
def wake(
    fd, pfd, timeout_ms, rx, src, src_len, peek, secret, crc_extra, full_size, stream, newest_ts,
    room, prev_step, x, rotor_t_us, hb, L, ic, fc, work, rngs, buf, rows, nbr, nbr_ids, present,
    try_sense, msgids, offsets, msgids_hb, offsets_hb, seq0, sysid, compid, link_id, ts0, dst,
    spin_ns, timespec,
):  # fmt: skip  # pragma: no cover - compiled
    """With ``timeout_ms`` > 0, first wait that long at most for a datagram (``pfd``: the
    socket's `native_socket.pollfd`). Then (code, bytes received, advance's status, step,
    t_us, with_hb, table, bytes sent or −1, frames sent). Code NOTHING: nothing came;
    HANDED_BACK: a datagram (rx[:n], sender src) for the Python path, nothing done; DONE:
    stepped (status as `advance`'s; with 1 the answer went to ``dst``)."""
    signed = secret.size > 0
    no_rows = np.zeros((0, fk.N_COLUMNS), dtype=np.int64)
    if timeout_ms > 0 and sock.poll(pfd.ctypes.data, 1, timeout_ms) <= 0:
        return NOTHING, 0, 0, 0, 0, False, no_rows, 0, 0
    src_len[0] = src.size
    n = sock.recvfrom(fd, rx.ctypes.data, rx.size, sock.MSG_DONTWAIT, src.ctypes.data,
                      src_len.ctypes.data)  # fmt: skip
    if n < 0:
        return NOTHING, 0, 0, 0, 0, False, no_rows, 0, 0
    # another datagram queued: the Python path takes them together, as it always has
    src_len[1] = peek.size
    more = sock.recvfrom(fd, peek.ctypes.data, 1, sock.MSG_DONTWAIT | sock.MSG_PEEK,
                         peek.ctypes.data, src_len[1:].ctypes.data)  # fmt: skip
    if more >= 0:
        return HANDED_BACK, n, 0, 0, 0, False, no_rows, 0, 0
    clean, table, payloads, one_run = fk._scan(rx[:n], signed, crc_extra, full_size, secret)
    k = table.shape[0]
    if not clean or not one_run or k == 0:
        return HANDED_BACK, n, 0, 0, 0, False, no_rows, 0, 0
    if signed:
        first = table[0]
        same = (
            first[fk.LINK_ID] == stream[0]
            and first[fk.SYSID] == stream[1]
            and first[fk.COMPID] == stream[2]
        )
        if not same or first[fk.TIMESTAMP] <= newest_ts or k > room:
            return HANDED_BACK, n, 0, 0, 0, False, no_rows, 0, 0
    status, step, t_us, with_hb = advance(
        table, payloads, prev_step, x, rotor_t_us, hb, L, ic, fc, work, rngs, buf, rows, nbr,
        nbr_ids, present, try_sense,
    )  # fmt: skip
    if status == 0:
        return HANDED_BACK, n, 0, 0, 0, False, no_rows, 0, 0
    if status != 2 and ic[IC_ON_BOARD]:
        rows[ic[IC_OWN] - 1, step % SLOTS, 0] = step  # publish: the fill is complete
    if status == 4 and try_sense and spin_ns > 0:
        # a follower's in-neighbours not all on the board yet: yield to them a moment, as
        # `TruthBoard.wait_truths_into` first does (the rest of that wait is Python's)
        t0 = sock.monotonic_ns(timespec)
        while _peek(rows, nbr_ids, step, nbr, present) < nbr_ids.size:
            if sock.monotonic_ns(timespec) - t0 > spin_ns:
                break
            sock.sched_yield()
        if present.all():
            ok = sense_relative(work, nbr, nbr_ids, rngs, L, ic, fc, buf, hb, with_hb, step, t_us)
            status = 1 if ok else 3
    sent, frames = 0, 0
    if status == 1:
        ids, offs = (msgids_hb, offsets_hb) if with_hb else (msgids, offsets)
        # the link's signing clock has taken the newest received timestamp by now
        ts = max(ts0, table[k - 1, fk.TIMESTAMP]) if signed else ts0
        out = fk._build(buf, offs, ids, crc_extra, seq0, sysid, compid, secret, link_id, ts)
        sent = sock.sendto(fd, out.ctypes.data, out.size, 0, dst.ctypes.data, dst.size)
        frames = ids.size
    return DONE, n, status, step, t_us, with_hb, table, sent, frames


@njit(cache=True)
def wake_steps(
    max_steps, dt_us, jdata, jbounds, jtable, jfirst, jsrc, jstep, jframes, jsent,
    fd, pfd, timeout_ms, rx, src, src_len, peek, secret, crc_extra, full_size, stream,
    newest_ts, room, prev_step, x, rotor_t_us, hb, L, ic, fc, work, rngs, buf, rows, nbr,
    nbr_ids, present, try_sense, msgids, offsets, msgids_hb, offsets_hb, seq0, sysid, compid,
    link_id, ts0, dst, spin_ns, timespec,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`wake` again and again, each step on the state the one before left (the step,
    the rotor time, the sequence number, the signing clock, the stream's newest timestamp
    and window room moved on as the link would move them), while each is a step answered
    (status 1) and at most ``max_steps``: those are journaled for the link's booking (their
    datagrams in ``jdata`` at ``jbounds``, frames in ``jtable`` from ``jfirst``, senders in
    ``jsrc``, steps, frames sent and bytes sent or −1). Returns (journaled steps, then the
    last wake's result, code −1 if none was made)."""
    signed = secret.size > 0
    m = 0
    while m < max_steps:
        code, n, status, step, t_us, with_hb, table, sent, frames = wake(
            fd, pfd, timeout_ms, rx, src, src_len, peek, secret, crc_extra, full_size, stream,
            newest_ts, room, prev_step, x, rotor_t_us, hb, L, ic, fc, work, rngs, buf, rows,
            nbr, nbr_ids, present, try_sense, msgids, offsets, msgids_hb, offsets_hb, seq0,
            sysid, compid, link_id, ts0, dst, spin_ns, timespec,
        )  # fmt: skip
        k = table.shape[0]
        a, r = jbounds[m], jfirst[m]
        if code != DONE or status != 1 or a + n > jdata.size or r + k > jtable.shape[0]:
            return m, code, n, status, step, t_us, with_hb, table, sent, frames
        jdata[a : a + n] = rx[:n]
        jbounds[m + 1] = a + n
        jtable[r : r + k] = table
        jfirst[m + 1] = r + k
        jsrc[m] = src
        jstep[m], jframes[m], jsent[m] = step, frames, sent
        m += 1
        if signed:  # the link's clock takes the newest received timestamp, then one a frame
            newest_ts = table[k - 1, fk.TIMESTAMP]
            room -= k
            ts0 = max(ts0, newest_ts) + frames
        seq0 = (seq0 + frames) % 256
        rotor_t_us = step * dt_us
        prev_step = step
        x = work[W_X : W_X + 14].reshape((1, 14))  # the state this step left (`advance`)
    no_rows = np.zeros((0, fk.N_COLUMNS), dtype=np.int64)
    return m, -1, 0, 0, 0, 0, False, no_rows, 0, 0


def _journal() -> tuple[np.ndarray, ...]:
    """:func:`wake_steps`' journal of the steps answered in one call: datagrams and their
    bounds, frames (table rows) and each step's first, senders, steps, frames and bytes sent."""
    return (
        np.zeros(MAX_STEPS * 1024, dtype=np.uint8),
        np.zeros(MAX_STEPS + 1, dtype=np.int64),
        np.zeros((MAX_STEPS * 8, fk.N_COLUMNS), dtype=np.int64),
        np.zeros(MAX_STEPS + 1, dtype=np.int64),
        np.zeros((MAX_STEPS, sock.SOCKADDR_IN_BYTES), dtype=np.uint8),
        np.zeros(MAX_STEPS, dtype=np.int64),
        np.zeros(MAX_STEPS, dtype=np.int64),
        np.zeros(MAX_STEPS, dtype=np.int64),
    )


class FastWake:
    """One vehicle's buffers and bound arguments for :func:`wake`, and the link bookkeeping
    that follows it. ``for_vehicle`` gives None where the Python path must run every time
    (no truth board, a faulty or observed link, a custom signing policy, or an address that
    is not IPv4)."""

    NOTHING, HANDED_BACK, DONE = NOTHING, HANDED_BACK, DONE

    def __init__(self, vehicle, dst: np.ndarray) -> None:
        self.v = vehicle
        self.link = vehicle.link
        self.fast = vehicle.fast
        self.fd = self.link.endpoint.fileno()
        self.pfd = sock.pollfd(self.fd)
        self.spin_ns = int(SPIN_S * 1e9)  # a follower's first wait for its in-neighbours
        self.timespec = np.zeros(2, dtype=np.int64)
        self.rx = np.zeros(MAX_DATAGRAM, dtype=np.uint8)
        self.src = np.zeros(sock.SOCKADDR_IN_BYTES, dtype=np.uint8)
        self.src_len = np.zeros(2, dtype=np.uint32)
        self.peek = np.zeros(sock.SOCKADDR_IN_BYTES, dtype=np.uint8)
        self.dst = dst
        key = self.link._mav.signing.secret_key
        self.secret = fk._NO_SECRET if key is None else fk._secret_array(key)
        self.stream = np.zeros(3, dtype=np.int64)
        self.known_stream: tuple | None = None
        self._addrs: dict[bytes, tuple[str, int]] = {}
        # the journal of :func:`wake_steps`: the steps answered in one call
        self.journal = _journal()
        self.jdata, self.jbounds, self.jtable, self.jfirst = self.journal[:4]
        self.jsrc, self.jstep, self.jframes, self.jsent = self.journal[4:]

    @classmethod
    def for_vehicle(cls, vehicle) -> FastWake | None:
        link = vehicle.link
        if vehicle.fast is None or vehicle.board is None or link._observer is not None:
            return None
        if type(link.endpoint) is not UdpEndpoint:  # a faulty link delays and drops in Python
            return None
        if link._mav.signing.allow_unsigned_callback is not None:
            return None
        try:
            dst = sock.sockaddr_in(*vehicle.cfg.gcs_addr)
        except OSError:
            return None
        return cls(vehicle, dst)

    def sender(self) -> tuple[str, int]:
        raw = self.src.tobytes()
        addr = self._addrs.get(raw)
        if addr is None:
            addr = self._addrs[raw] = sock.address_of(raw)
        return addr

    def _stream_window(self) -> tuple[int, int]:
        """(newest timestamp, frames the replay window still takes) of the fusion center's
        signing stream; (2**62, 0) while the link has not seen it (the Python path takes it)."""
        window = self.link.run_window(GCS_SYSID)
        if window is None:
            return 2**62, 0
        stream, newest, room = window
        if stream != self.known_stream:
            self.known_stream = stream
            self.stream[:] = stream
        return newest, room

    def run(
        self, prev_step: int, x, hb, rotor_t_us: int, try_sense: bool, wait_s: float = 0.0,
        fd=None, max_steps: int = MAX_STEPS,
    ) -> tuple:  # fmt: skip
        """:func:`wake_steps` with the bound arguments, each step after waiting at most
        ``wait_s`` for its datagram (``fd`` −1: a call that receives nothing, to load the
        compiled code): (steps journaled, then the last wake's result)."""
        if not _LOADED:
            precompile()  # on scratch first: see warm_up
        f, m = self.fast, self.link._mav
        sign = m.signing
        newest, room = self._stream_window() if self.secret.size else (0, 0)
        with_hb_ids, with_hb_offs = f.msgids[True], f.offsets[True]
        fd = self.fd if fd is None else fd
        timeout_ms = max(1, int(math.ceil(wait_s * 1000.0))) if wait_s > 0 else 0
        return wake_steps(
            max_steps, self.v.dt_us, *self.journal, fd, self.pfd, timeout_ms, self.rx, self.src,
            self.src_len, self.peek, self.secret, fk.CRC_EXTRA, fk.FULL_SIZE, self.stream, newest,
            room, prev_step, x, rotor_t_us, hb, LAYOUT, f.ic, f.fc, f.work, f.rngs, f.buf, f.rows,
            f.nbr, f.nbr_ids, f.present, try_sense, f.msgids[False], f.offsets[False],
            with_hb_ids, with_hb_offs, m.seq, self.link.sysid, self.link.compid, sign.link_id,
            sign.timestamp, self.dst, self.spin_ns, self.timespec,
        )  # fmt: skip

    def book_steps(self, m: int, prev_step: int) -> tuple[int, int]:
        """Book the ``m`` journaled steps on the link in turn, as :meth:`book` would have after
        each: (the last one's step, the step before it; the first's was ``prev_step``)."""
        link = self.link
        b = self.jbounds[: m + 1].tolist()
        data = self.jdata[: b[m]].tobytes()
        rows = self.jtable[: self.jfirst[m]].tolist()
        first = self.jfirst[: m + 1].tolist()
        steps = self.jstep[:m].tolist()
        addrs = self._addrs
        for i, (frames, sent) in enumerate(zip(self.jframes[:m].tolist(),
                                               self.jsent[:m].tolist(), strict=True)):  # fmt: skip
            raw = self.jsrc[i].tobytes()
            addr = addrs.get(raw)
            if addr is None:
                addr = addrs[raw] = sock.address_of(raw)
            link.book_datagram(data, b[i], b[i + 1], addr, rows[first[i] : first[i + 1]])
            link.framed(frames)
            if sent < 0:
                link.endpoint.send_errors += 1
        return steps[-1], steps[-2] if m > 1 else prev_step

    def warm_up(self) -> None:
        """Load :func:`wake_steps`' compiled code (a call on no socket: nothing received),
        first on scratch arrays: a compile keeps its arguments referenced a while, and a
        reference into the mapped truth board would stop it from closing."""
        st, f = self.v.st, self.fast
        hb = f.heartbeat(st.armed, st.mode)
        self.run(-1, st.x.copy(), hb, 0, False, fd=-1)

    def book(self, n: int, table: np.ndarray, frames_sent: int, sent: int) -> None:
        """What the link books for this datagram (`Link.book_datagram`) and for the answer the
        kernel framed and sent (`Link.framed`, a refused send counted)."""
        link = self.link
        link.book_datagram(self.rx[:n].tobytes(), 0, n, self.sender(), table.tolist())
        if frames_sent:
            link.framed(frames_sent)
            if sent < 0:
                link.endpoint.send_errors += 1

    def datagram(self, n: int) -> tuple[bytes, tuple[str, int]]:
        """The datagram handed back, and its sender."""
        return self.rx[:n].tobytes(), self.sender()


def precompile() -> None:
    """Compile :func:`wake_steps` (and :func:`wake` in it) into numba's on-disk cache with the
    types a vehicle calls it with (signed and not), on no socket (the SITL launcher does,
    before the vehicles start, and each vehicle's warm-up)."""
    from estimator.gains import OuterLoopGains
    from mavwire.domain import FlightMode
    from vehicle_sim.controller import YawGains
    from vehicle_sim.fast_step import VehicleKernels
    from vehicle_sim.params import QuadParams
    from vehicle_sim.state import hover_state

    global _LOADED
    params = QuadParams()
    f = VehicleKernels(
        4, (1, 2), False, params, OuterLoopGains(), YawGains(), False, 0.01, (0, 1, 2, 3), 0.1,
        0.1, np.random.default_rng(0), 100,
    )  # fmt: skip
    x = hover_state(np.zeros((1, 3)), params)
    hb = f.heartbeat(True, FlightMode.GUIDED)
    u8 = np.zeros(sock.SOCKADDR_IN_BYTES, dtype=np.uint8)
    for secret in (fk._NO_SECRET, fk._secret_array(bytes(32))):
        wake_steps(
            MAX_STEPS, 10_000, *_journal(), -1, sock.pollfd(-1), 0, np.zeros(64, dtype=np.uint8),
            u8, np.zeros(2, dtype=np.uint32), u8.copy(), secret, fk.CRC_EXTRA, fk.FULL_SIZE,
            np.zeros(3, dtype=np.int64), 0, 0, -1, x, 0, hb, LAYOUT, f.ic, f.fc, f.work, f.rngs,
            f.buf, f.rows, f.nbr, f.nbr_ids, f.present, False, f.msgids[False], f.offsets[False],
            f.msgids[True], f.offsets[True], 0, 1, 1, 0, 0, u8, 0, np.zeros(2, dtype=np.int64),
        )  # fmt: skip
    _LOADED = True
