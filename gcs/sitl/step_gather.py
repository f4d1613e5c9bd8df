"""The lockstep fusion center's gather of a step in one compiled call: wait, receive, cut and
check, admit (`mavwire.native_receive`'s pieces), then count, acknowledge and decode
(`step_kernels._take_batch`), wake-up after wake-up, until every vehicle it waits for has
acknowledged the step; no Python between the datagrams of a step.

Each wake-up's datagrams are taken only if the Python path would take them the same way
(every datagram admitted at once; the batch plain, no STATUSTEXT, every measurement row
passing the batch rules, room in the inbox). Otherwise that wake-up's datagrams are handed
back, received, and go through `Link.parse_batch` and the fusion center's `_take`, as they
always have. What was taken is booked afterwards in one pass: the link's counters, replay
record, routes and signing clock (`Link.book_datagram`, the booking `receive_batch` does),
each vehicle's frames heard and acknowledgement. tests/test_sitl.py holds the lockstep run
equal to the in-process engine through this path.
"""

from __future__ import annotations

import time

import numpy as np
from numba import njit

from gcs.sitl.step_kernels import ACKED, FRAMES, HEARD, _take_batch
from mavwire import frame_kernels as fk
from mavwire import native_receive as nr
from mavwire import native_socket as sock

DONE, TIMEOUT, INTERRUPTED, HANDED_BACK, FAILED, FULL = range(6)
# state words: datagrams and bytes taken (journal), journal rows, the inbox's measurements
# and keys, datagrams and bytes received (taken + handed back)
N, USED, ROWS, INBOX_N, KEYS, N_ALL, USED_ALL = range(7)


@njit(cache=True)
def _gather(
    fd, pfd, deadline_ns, timespec, rx, bounds, srcs, src_len, signed, crc_extra, full_size,
    secret, streams, newest, room, journal, jfirst, state, n_agents, k, edge_lut, bits, orders,
    decodable, ints, times, values, scratch, waiting, acked, heard,
):  # fmt: skip  # pragma: no cover - compiled
    """Wake-ups of step k until every agent id with ``waiting`` has ``acked`` (DONE), the
    deadline (monotonic ns) passed (TIMEOUT), a signal came (INTERRUPTED), a wake-up's
    datagrams are not the common case (HANDED_BACK: datagrams state[N]:state[N_ALL]), recvfrom
    failed (FAILED) or the buffers are full (FULL). Taken frames go to ``journal`` (their
    table rows; datagram i's from jfirst[i]), ``heard`` (frames per agent id) and ``acked``,
    measurements to the inbox's buffers (``ints``, ``times``, ``values``)."""
    while True:
        left = 0
        for i in range(1, n_agents + 1):
            if waiting[i] and not acked[i]:
                left += 1
        if left == 0:
            return DONE
        now = sock.monotonic_ns(timespec)
        if now >= deadline_ns:
            return TIMEOUT
        ready = sock.poll(pfd.ctypes.data, 1, (deadline_ns - now + 999_999) // 1_000_000)
        if ready < 0:
            return INTERRUPTED
        if ready == 0:
            continue
        n0, used0 = state[N], state[USED]
        ok, n, used = nr._recv_queued(fd, rx, bounds, srcs, src_len, n0, used0)
        state[N_ALL], state[USED_ALL] = n, used
        if n == n0:
            if not ok:
                return FAILED
            if n0 == bounds.size - 1 or rx.size - used0 < nr.MAX_DATAGRAM:
                return FULL
            continue
        base = bounds[n0]
        table, full, first, clean, runs = fk._scan_many(
            rx[base:used], bounds[n0 : n + 1] - base, signed, crc_extra, full_size, secret
        )
        rows = table.shape[0]
        r0 = state[ROWS]
        if (
            not nr._admit(table, first, clean, runs, signed, streams, newest, room)
            or ints.shape[0] < state[INBOX_N] + rows
            or scratch.shape[1] < rows
            or journal.shape[0] < r0 + rows
        ):
            return HANDED_BACK
        slot = np.empty(n - n0, dtype=np.int64)
        slot_src = np.empty(n - n0, dtype=np.int64)
        nr._number_senders(table, first, srcs[n0:n], slot, slot_src)
        plain, n_meas, n_refused, n_heard, n_acked, n_status = _take_batch(
            table, full, n_agents, k, True, state[KEYS], edge_lut, bits, orders, decodable,
            ints, times, values, state[INBOX_N], scratch,
        )  # fmt: skip
        if not plain or n_refused or n_status:
            return HANDED_BACK
        for j in range(n_heard):
            heard[scratch[HEARD, j]] += scratch[FRAMES, j]
        for j in range(n_acked):
            acked[scratch[ACKED, j]] = True
        state[INBOX_N] = n_meas
        state[KEYS] += rows
        journal[r0 : r0 + rows] = table
        for i in range(n0, n + 1):
            jfirst[i] = r0 + first[i - n0]
        state[ROWS] = r0 + rows
        state[N], state[USED] = n, used
        if not ok:
            return FAILED


class StepGather:
    """The fusion center's buffers for :func:`_gather` on its link's compiled receive
    (`Link.native_receiver`): ``for_link`` gives None where there is none."""

    DONE, TIMEOUT, INTERRUPTED, HANDED_BACK, FAILED, FULL = DONE, TIMEOUT, INTERRUPTED, \
        HANDED_BACK, FAILED, FULL  # fmt: skip

    def __init__(self, link, native: nr.NativeReceiver, n_agents: int) -> None:
        self.link = link
        self.native = native
        self.n_agents = n_agents
        self.journal = np.zeros((native.rx.size // 12 + 1, fk.N_COLUMNS), dtype=np.int64)
        self.jfirst = np.zeros(native.bounds.size, dtype=np.int64)
        self.state = np.zeros(7, dtype=np.int64)
        self.timespec = np.zeros(2, dtype=np.int64)
        self.waiting = np.zeros(n_agents + 1, dtype=np.bool_)
        self.acked = np.zeros(n_agents + 1, dtype=np.bool_)
        self.heard = np.zeros(n_agents + 1, dtype=np.int64)

    @classmethod
    def for_link(cls, link, n_agents: int) -> StepGather | None:
        native = link.native_receiver()
        return None if native is None else cls(link, native, n_agents)

    def run(self, k: int, waiting: set[int], inbox, wait_s: float) -> int:
        """:func:`_gather` of step k for the agent ids ``waiting``, at most ``wait_s`` (wall),
        into ``inbox`` (`StepInbox`: its buffers, measurements and keys move on)."""
        st, native = self.state, self.native
        st[:] = 0
        st[INBOX_N], st[KEYS] = inbox.n, inbox.n_keys
        self.waiting[:] = False
        self.waiting[list(waiting)] = True
        if native.signed:
            native.mirror()
        deadline_ns = time.monotonic_ns() + int(wait_s * 1e9)
        code = _gather(
            native.fd, native.pfd, deadline_ns, self.timespec, native.rx, native.bounds,
            native.srcs, native.src_len, native.signed, fk.CRC_EXTRA, fk.FULL_SIZE,
            native.secret, native.streams, native.newest, native.room, self.journal,
            self.jfirst, st, self.n_agents, k, inbox.edge_lut, inbox.bits, inbox.orders_arr,
            inbox.decodable, *inbox.buffers, inbox.scratch, self.waiting, self.acked,
            self.heard,
        )  # fmt: skip
        if code == HANDED_BACK:
            native.version = -1  # the kernel may have moved the mirror on: rebuild it
        inbox.n, inbox.n_keys = int(st[INBOX_N]), int(st[KEYS])
        return code

    def book(self) -> tuple[list[tuple[bytes, tuple]], list[int], list[tuple[int, int]]]:
        """Book what the last :meth:`run` took on the link (as `Link.receive_batch` does);
        (the datagrams it handed back with their senders, the agent ids that acknowledged,
        (agent id, frames) heard), and clear them for the next run."""
        st, native, link = self.state, self.native, self.link
        n, n_all = int(st[N]), int(st[N_ALL])
        data = native.rx[: st[USED_ALL]].tobytes() if n_all else b""
        bounds = native.bounds[: n_all + 1].tolist()
        if n:
            rows = self.journal[: st[ROWS]].tolist()
            first = self.jfirst[: n + 1].tolist()
            for i in range(n):
                run = rows[first[i] : first[i + 1]]
                link.book_datagram(data, bounds[i], bounds[i + 1], native.address(i), run)
        back = [(data[bounds[i] : bounds[i + 1]], native.address(i)) for i in range(n, n_all)]
        acked = np.flatnonzero(self.acked).tolist()
        heard = [(i, int(self.heard[i])) for i in np.flatnonzero(self.heard).tolist()]
        self.acked[:] = False
        self.heard[:] = 0
        return back, acked, heard


def precompile() -> None:
    """Load :func:`_gather` (signed and not) on no socket: the deadline is already past."""
    from gcs.sitl.step_traffic import StepInbox

    inbox = StepInbox({(3, 0): 0}, (0, 1, 2, 3))
    for secret in (None, bytes(32)):
        native = nr.NativeReceiver(-1, None, secret)
        native.rx = np.zeros(nr.MAX_DATAGRAM, dtype=np.uint8)
        g = StepGather(None, native, 4)
        _gather(
            -1, native.pfd, 0, g.timespec, native.rx, native.bounds, native.srcs,
            native.src_len, native.signed, fk.CRC_EXTRA, fk.FULL_SIZE, native.secret,
            native.streams, native.newest, native.room, g.journal, g.jfirst, g.state, 4, 0,
            inbox.edge_lut, inbox.bits, inbox.orders_arr, inbox.decodable, *inbox.buffers,
            inbox.scratch, g.waiting | True, g.acked, g.heard,
        )  # fmt: skip
