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


@njit(cache=True)
def _take_batch(
    table,
    payloads,
    kind_of,
    n_agents,
    k,
    time_at,
    step_at,
    may_decode,
    key0,
    edge_lut,
    bits,
    limits,
    orders,
    decodable,
    out,
    n,
):  # pragma: no cover - compiled
    rows = table.shape[0]
    kinds = np.zeros(rows, dtype=np.int64)
    heard = np.zeros(n_agents + 1, dtype=np.int64)
    acked = np.zeros(n_agents + 1, dtype=np.bool_)
    found = np.zeros(STATUSTEXT + 1, dtype=np.int64)
    for r in range(rows):
        sysid = table[r, fk.SYSID]
        if 1 <= sysid <= n_agents:  # a vehicle of this run; any other frame is dropped
            heard[sysid] += 1
            kinds[r] = kind_of[table[r, fk.MSGID]]
        found[kinds[r]] += 1
    plain = True
    paired = np.zeros(rows, dtype=np.bool_)
    for r in range(rows):
        kind = kinds[r]
        if kind == LPN:
            ok = r + 1 < rows and kinds[r + 1] == LEADER_HI
            ok = ok and table[r + 1, fk.SYSID] == table[r, fk.SYSID]
            if ok and table[r + 1, fk.ADDR] == table[r, fk.ADDR]:
                paired[r + 1] = True
            else:
                plain = False
        elif kind == LEADER_HI and not paired[r]:
            plain = False
        elif kind == ACK:
            at = table[r, fk.PAYLOAD_AT]
            step = np.int64(0)
            for b in range(4):
                step |= np.int64(payloads[at + step_at + b]) << (8 * b)
            # decode_tick_ack's rules: a sender agent id (here 1..n) and a time_usec a
            # TickAck takes (at most 2**63 - 1: the top bit of the uint64 clear)
            if step == k and payloads[at + time_at + 7] < 0x80:
                acked[table[r, fk.SYSID]] = True
    refused = np.zeros(0, dtype=np.int64)
    if plain and may_decode and (found[RELATIVE] or found[LPN]):
        n, refused = _decode(table, payloads, kinds, key0, edge_lut, bits, limits, orders,
                             decodable, out, n)  # fmt: skip
    ids = np.flatnonzero(heard)
    return kinds, ids, heard[ids], np.flatnonzero(acked), plain, found, n, refused


def take_batch(table: np.ndarray, payloads: np.ndarray, n_agents: int, k: int, inbox) -> tuple:
    """One `Link.receive_batch` table (arrival order) of a run of ``n_agents`` at step k:
    (kinds, heard ids, their frames, acked ids, plain, found, n, refused).

    kinds: each row's `KIND` (OTHER for a sender that is no vehicle of the run: dropped);
    heard ids and their frames: accepted frames per vehicle; acked ids: the vehicles with an
    MQS_TICK_ACK of step k that `codec.decode_tick_ack` accepts; plain: each
    LOCAL_POSITION_NED is followed by its MQS_LEADER_HIGHER_ORDER (same sender and address)
    and each of those follows one, so `decode_inbound` would pair exactly these; found: the
    number of rows of each kind. A plain batch of clean datagrams only (``inbox.may_decode``)
    has its measurements decoded into the inbox's buffers from index ``inbox.n``, keyed
    ``inbox.n_keys`` + row, through the batch decoders' rules (`mavwire.batch_rules`): a
    relative measurement of an edge the graph has, a leader's (ids 1..3). n: the buffers'
    new length; refused: the rows the rules did not pass (the exact decoders decide them; a
    leader's row is its LOCAL_POSITION_NED, its companion the next)."""
    return _take_batch(
        table, payloads, KIND, n_agents, k, ACK_TIME_AT, ACK_STEP_AT, inbox.may_decode,
        inbox.n_keys, inbox.edge_lut, inbox.bits, ORDER_LIMITS, inbox.orders_arr, inbox.decodable,
        inbox.buffers, inbox.n,
    )  # fmt: skip


@njit(cache=True)
def _place(
    key, agent, row, t, values, t_us, y, mask, n_ids, row_agent, live
):  # pragma: no cover - compiled
    on_time = np.zeros(n_ids, dtype=np.int64)
    late = np.zeros(n_ids, dtype=np.int64)
    duplicate = np.zeros(n_ids, dtype=np.int64)
    for j in np.argsort(key, kind="mergesort"):
        a, r = agent[j], row[j]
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
    incomplete = np.zeros(n_ids, dtype=np.bool_)
    for r in range(mask.size):
        if not mask[r] and live[row_agent[r]]:
            incomplete[row_agent[r]] = True
    return on_time, late, duplicate, np.flatnonzero(incomplete)


def place(key, agent, row, t, values, t_us: int, y, mask, row_agent, live) -> tuple:
    """Measurements (arrays; values (k, orders, 3) ENU) into y (3, orders, rows) / mask in
    arrival order (``key``): one of another step than ``t_us`` is late (counted, not
    applied), one whose row is already in is a duplicate (applied once), the rest on time.
    (on_time, late, duplicate) per agent id (arrays as long as ``live``, a flag per agent id),
    and the ids of ``live`` agents with a row (``row_agent``: each row's agent id) missing."""
    return _place(key, agent, row, t, values, np.uint64(t_us), y, mask, live.size, row_agent, live)


@njit(cache=True)
def _decode(
    table, payloads, kinds, key0, edge_lut, bits, limits, orders, decodable, out, n
):  # pragma: no cover - compiled
    keys, agents, rows, times, values = out
    refused = np.zeros(table.shape[0], dtype=np.int64)
    n_refused = 0
    a = np.zeros(br.SCRATCH_WORDS, dtype=np.uint64)
    b = np.zeros(br.SCRATCH_WORDS, dtype=np.uint64)
    vals = np.zeros((orders.size, 3))
    for r in range(table.shape[0]):
        kind = kinds[r]
        sender = table[r, fk.SYSID]
        if kind == RELATIVE:
            br.load(payloads, table[r, fk.PAYLOAD_AT], br.REL_SIZE, a)
            ok, nbr, t = br.relative_row(a, sender, bits, limits, orders, vals)
            row = edge_lut[sender, nbr] if ok else -1
        elif kind == LPN:  # plain: its companion is the next row
            br.load(payloads, table[r, fk.PAYLOAD_AT], br.LPN_SIZE, a)
            br.load(payloads, table[r + 1, fk.PAYLOAD_AT], br.HI_SIZE, b)
            ok, t = br.leader_row(a, b, sender, bits, limits, orders, vals)
            row = sender - 1 if sender <= 3 else -1
        else:
            continue
        if not (ok and decodable):
            refused[n_refused] = r
            n_refused += 1
        elif row >= 0:
            keys[n], agents[n], rows[n], times[n] = key0 + r, sender, row, t
            values[n] = vals
            n += 1
    return n, refused[:n_refused]
