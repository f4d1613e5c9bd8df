"""Compiled passes of the lockstep fusion center's step traffic (`gcs.sitl.step_traffic`).

A batch of datagrams (its counts and acknowledgements; its measurements) and a step's placement
each cost one compiled call instead of dozens of small numpy calls (each ~1 µs of overhead, and
a step has ~6 batches at N = 8, ~25 at N = 32). What they compute is stated in `take_batch`
and `place`; the decoding rules are `mavwire.batch_rules`' and the layouts the
generated classes' (`frame_kernels.record_dtype`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mavwire import batch_rules as br
from mavwire import frame_kernels as fk
from mavwire.codec import ORDER_LIMITS
from mavwire.generated import mqs as mav

# what a frame is to the gather, by message id: the others are only counted as heard
OTHER, RELATIVE, ACK, LPN, LEADER_HI, STATUSTEXT = range(6)
KIND = np.zeros(int(fk.FULL_SIZE.size), dtype=np.int64)
KIND[mav.MAVLink_mqs_relative_state_message.id] = RELATIVE
KIND[mav.MAVLink_mqs_tick_ack_message.id] = ACK
KIND[mav.MAVLink_local_position_ned_message.id] = LPN
KIND[mav.MAVLink_mqs_leader_higher_order_message.id] = LEADER_HI
KIND[mav.MAVLink_statustext_message.id] = STATUSTEXT

_ACK_FIELDS = fk.record_dtype(mav.MAVLink_mqs_tick_ack_message).fields
ACK_TIME_AT = _ACK_FIELDS["time_usec"][1]  # uint64
ACK_STEP_AT = _ACK_FIELDS["step"][1]  # uint32


# rows of `StepInbox.scratch` (int64, per batch): each frame's kind, the rows the rules
# refused, the vehicles heard and their frames, the vehicles that acknowledged the step
KINDS, REFUSED, HEARD, FRAMES, ACKED = range(5)


@njit(cache=True)
def _take_batch(
    table,
    payloads,
    n_agents,
    k,
    may_decode,
    key0,
    edge_lut,
    bits,
    orders,
    decodable,
    ints,
    times,
    values,
    n,
    scratch,
):  # pragma: no cover - compiled
    rows = table.shape[0]
    kinds = scratch[KINDS]
    heard = np.zeros(n_agents + 1, dtype=np.int64)
    acked = np.zeros(n_agents + 1, dtype=np.bool_)
    n_status = n_meas = 0
    for r in range(rows):
        sysid = table[r, fk.SYSID]
        kind = OTHER
        if 1 <= sysid <= n_agents:  # a vehicle of this run; any other frame is dropped
            heard[sysid] += 1
            kind = KIND[table[r, fk.MSGID]]
        kinds[r] = kind
        n_status += kind == STATUSTEXT
        n_meas += kind == RELATIVE or kind == LPN
    plain = True
    paired = False  # the row before was a LOCAL_POSITION_NED and this its companion
    for r in range(rows):
        kind = kinds[r]
        if kind == LPN:
            ok = r + 1 < rows and kinds[r + 1] == LEADER_HI
            ok = ok and table[r + 1, fk.SYSID] == table[r, fk.SYSID]
            ok = ok and table[r + 1, fk.ADDR] == table[r, fk.ADDR]
            plain = plain and ok
            paired = ok
            continue
        if kind == LEADER_HI and not paired:
            plain = False
        elif kind == ACK:
            at = table[r, fk.PAYLOAD_AT]
            step = np.int64(0)
            for b in range(4):
                step |= np.int64(payloads[at + ACK_STEP_AT + b]) << (8 * b)
            # decode_tick_ack's rules: a sender agent id (here 1..n) and a time_usec a
            # TickAck takes (at most 2**63 - 1: the top bit of the uint64 clear)
            if step == k and payloads[at + ACK_TIME_AT + 7] < 0x80:
                acked[table[r, fk.SYSID]] = True
        paired = False
    n_refused = 0
    if plain and may_decode and n_meas:
        n, n_refused = _decode(table, payloads, kinds, key0, edge_lut, bits, orders, decodable,
                               ints, times, values, n, scratch[REFUSED])  # fmt: skip
    n_heard = n_acked = 0
    for i in range(1, n_agents + 1):
        if heard[i]:
            scratch[HEARD, n_heard] = i
            scratch[FRAMES, n_heard] = heard[i]
            n_heard += 1
        if acked[i]:
            scratch[ACKED, n_acked] = i
            n_acked += 1
    return plain, n, n_refused, n_heard, n_acked, n_status


def take_batch(table: np.ndarray, payloads: np.ndarray, n_agents: int, k: int, inbox) -> tuple:
    """One `Link.receive_batch` table (arrival order) of a run of ``n_agents`` at step k:
    (plain, n, n_refused, n_heard, n_acked, n_status), with ``inbox.scratch``'s rows: KINDS,
    each row's `KIND` (OTHER for a sender that is no vehicle of the run: dropped); HEARD and
    FRAMES, the vehicles heard and their accepted frames (n_heard); ACKED, the vehicles with an
    MQS_TICK_ACK of step k that `codec.decode_tick_ack` accepts (n_acked). plain: each
    LOCAL_POSITION_NED is followed by its MQS_LEADER_HIGHER_ORDER (same sender and address)
    and each of those follows one, so `decode_inbound` would pair exactly these; n_status:
    STATUSTEXT frames. A plain batch of clean datagrams only (``inbox.may_decode``) has its
    measurements decoded into the inbox's buffers from index ``inbox.n``, keyed
    ``inbox.n_keys`` + row, through the batch decoders' rules (`mavwire.batch_rules`): a
    relative measurement of an edge the graph has, a leader's (ids 1..3). n: the buffers'
    new length; REFUSED (n_refused): the rows the rules did not pass (the exact decoders
    decide them; a leader's row is its LOCAL_POSITION_NED, its companion the next)."""
    return _take_batch(
        table, payloads, n_agents, k, inbox.may_decode, inbox.n_keys, inbox.edge_lut, inbox.bits,
        inbox.orders_arr, inbox.decodable, *inbox.buffers, inbox.n, inbox.scratch,
    )  # fmt: skip


@njit(cache=True)
def _place(ints, t, values, t_us, y, mask, row_agent, live, counts):  # pragma: no cover
    counts[:] = 0  # on time, late, duplicate; then the live agents left incomplete
    on_time, late, duplicate, incomplete = counts[0], counts[1], counts[2], counts[3]
    for j in np.argsort(ints[:, 0], kind="mergesort"):
        a, r = ints[j, 1], ints[j, 2]
        if t[j] != t_us:
            late[a] += 1
        elif mask[r]:
            duplicate[a] += 1
        else:
            on_time[a] += 1
            for o in range(values.shape[1]):
                for c in range(3):
                    y[c, o, r] = values[j, o, c]
            mask[r] = True
    for r in range(mask.size):
        if not mask[r] and live[row_agent[r]]:
            incomplete[row_agent[r]] = 1


def place(ints, t, values, t_us: int, y, mask, row_agent, live, counts) -> None:
    """Measurements (ints (k, 3): key, agent id, C0 row; t (k,); values (k, orders, 3) ENU)
    into y (3, orders, rows) / mask in arrival order (key): one of another step than ``t_us``
    is late (counted, not applied), one whose row is already in is a duplicate (applied
    once), the rest on time. ``counts`` (4, agent ids): on time, late, duplicate per agent
    id, and 1 for the ``live`` agents (a flag per id) with a row (``row_agent``: each row's
    agent id) missing."""
    _place(ints, t, values, np.uint64(t_us), y, mask, row_agent, live, counts)


@njit(cache=True)
def _decode(
    table,
    payloads,
    kinds,
    key0,
    edge_lut,
    bits,
    orders,
    decodable,
    ints,
    times,
    values,
    n,
    refused,
):  # pragma: no cover - compiled
    n_refused = 0
    a = np.zeros(br.SCRATCH_WORDS, dtype=np.uint64)
    b = np.zeros(br.SCRATCH_WORDS, dtype=np.uint64)
    for r in range(table.shape[0]):
        kind = kinds[r]
        sender = table[r, fk.SYSID]
        vals = values[n]  # written in place; kept only if the row is taken
        if kind == RELATIVE:
            br.load(payloads, table[r, fk.PAYLOAD_AT], br.REL_SIZE, a)
            ok, nbr, t = br.relative_row(a, sender, bits, ORDER_LIMITS, orders, vals)
            row = edge_lut[sender, nbr] if ok else -1
        elif kind == LPN:  # plain: its companion is the next row
            br.load(payloads, table[r, fk.PAYLOAD_AT], br.LPN_SIZE, a)
            br.load(payloads, table[r + 1, fk.PAYLOAD_AT], br.HI_SIZE, b)
            ok, t = br.leader_row(a, b, sender, bits, ORDER_LIMITS, orders, vals)
            row = sender - 1 if sender <= 3 else -1
        else:
            continue
        if not (ok and decodable):
            refused[n_refused] = r
            n_refused += 1
        elif row >= 0:
            ints[n, 0], ints[n, 1], ints[n, 2], times[n] = key0 + r, sender, row, t
            n += 1
    return n, n_refused
