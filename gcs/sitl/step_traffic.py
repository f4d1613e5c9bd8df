"""A lockstep step's traffic at the fusion center as arrays, not one object per frame.

Inbound: the frames of a step arrive as `Link.receive_batch` tables. Each batch is counted
(frames and last heard per vehicle, divergence reports) and its acknowledgements read at once;
its measurement frames wait in `StepInbox` until the step's last acknowledgement is in, then the
whole step is decoded with the codec's batch decoders (`decode_relative_records`,
`decode_leader_records`) and placed into y / mask in one pass (`place`): a frame of another
step is late, a row already in is a duplicate, as the exact path counts them.

Whatever the batch decoders do not pass takes the exact decoders; a batch that is not plain
(a frame from a datagram the scan refused, a LOCAL_POSITION_NED not followed by its companion)
goes whole through `mavwire.inbox.decode_inbound`, which pairs and decodes as it always has.

Outbound: `StepDatagrams` lays every vehicle's SET_POSITION_TARGET_LOCAL_NED,
MQS_SETPOINT_HIGHER_ORDER, ODOMETRY and MQS_TICK payloads of a step out as one record array
(`codec.swarm_step_records`, `codec.tick_records`): vehicle j's datagram is row j's bytes,
framed by `Link.send_payloads`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gcs.sitl.step_kernels import LPN, RELATIVE, place
from mavwire import codec
from mavwire import frame_kernels as fk
from mavwire.domain import LeaderMeasurement, RelativeMeasurement, TickAck
from mavwire.errors import WireError
from mavwire.framing import build_message
from mavwire.generated import mqs as mav
from mavwire.inbox import decode_inbound
from mavwire.link import Inbound, RawBatch

_REL = mav.MAVLink_mqs_relative_state_message
_LPN = mav.MAVLink_local_position_ned_message
_LEADER_HI = mav.MAVLink_mqs_leader_higher_order_message


def row_message(batch: RawBatch, r: int) -> mav.MAVLink_message:
    """The message object of table row r (the exact path's object: the same fields from the
    same full payload, and the header's sender), for the exact decoders."""
    msgid, sysid, compid, seq, at = batch.table[
        r, [fk.MSGID, fk.SYSID, fk.COMPID, fk.SEQ, fk.PAYLOAD_AT]
    ].tolist()
    cls = mav.mavlink_map[msgid]
    size = cls.unpacker.size
    head = (0xFD, min(size, 255), 0, 0, seq, sysid, compid, msgid & 0xFF, (msgid >> 8) & 0xFF)
    frame = bytearray((*head, msgid >> 16)) + batch.payloads[at : at + size].tobytes()
    return build_message(cls, frame, len(frame), 0, False)


def batch_inbounds(batch: RawBatch) -> list[Inbound]:
    """Every accepted frame of a batch as the `Inbound` `Link.receive` delivers, in arrival
    order (the table's rows and the exact path's frames interleaved by position)."""
    out: list[Inbound] = []
    slow = iter(batch.slow)
    nxt = next(slow, None)
    rows = batch.table[:, [fk.SYSID, fk.COMPID, fk.ADDR]].tolist()
    for r, (sysid, compid, ai) in enumerate(rows):
        while nxt is not None and nxt[0] <= r:
            out.append(nxt[1])
            nxt = next(slow, None)
        try:
            msg = row_message(batch, r)
        except mav.MAVError:
            continue  # the exact path would have found it malformed
        out.append(Inbound(msg, sysid, compid, batch.addrs[ai]))
    if nxt is not None:
        out.append(nxt[1])
    out.extend(item for _, item in slow)
    return out


class StepInbox:
    """One step's measurements, in arrival order (`key`), until `place` puts them in."""

    def __init__(self, edge_row: dict[tuple[int, int], int], orders: Sequence[int]) -> None:
        self.orders = tuple(orders)
        self.n_orders = len(self.orders)
        # (sender id, neighbour id) -> C0 row, −1 where the graph has no such edge
        self.edge_lut = np.full((256, 256), -1, dtype=np.int64)
        for (i, j), row in edge_row.items():
            self.edge_lut[i + 1, j + 1] = row
        self.clear()

    def clear(self) -> None:
        self.batches: list[tuple[int, RawBatch, np.ndarray]] = []  # (first key, batch, kinds)
        self.agent: list[np.ndarray] = []
        self.row: list[np.ndarray] = []
        self.t_us: list[np.ndarray] = []
        self.values: list[np.ndarray] = []
        self.key: list[np.ndarray] = []
        self.wrong_orders: dict[int, int] = {}
        self.n_keys = 0

    def add(self, key, agent, row, t_us, values) -> None:
        """Measurements (arrays of k) of C0 rows ``row`` from ``agent`` at ``t_us``; values
        (k, orders, 3) ENU."""
        self.key.append(np.asarray(key, dtype=np.int64))
        self.agent.append(np.asarray(agent, dtype=np.int64))
        self.row.append(np.asarray(row, dtype=np.int64))
        self.t_us.append(np.asarray(t_us, dtype=np.uint64))
        self.values.append(np.asarray(values, dtype=np.float64).reshape(-1, self.n_orders, 3))

    def add_object(self, key: int, obj: LeaderMeasurement | RelativeMeasurement) -> None:
        """A measurement the exact decoders gave: its orders other than the scenario's are
        counted, a sender or edge the graph lacks is dropped, the rest waits for `place`."""
        if obj.orders != self.orders:
            self.wrong_orders[obj.agent_id] = self.wrong_orders.get(obj.agent_id, 0) + 1
            return
        if isinstance(obj, LeaderMeasurement):
            row = obj.agent_id - 1 if obj.agent_id <= 3 else -1
        else:
            row = int(self.edge_lut[obj.agent_id, obj.neighbour_id])
        if row >= 0:
            self.add([key], [obj.agent_id], [row], [obj.t_us], obj.values[None])

    def stash(self, batch: RawBatch, kinds: np.ndarray) -> None:
        """A plain batch's measurement frames, decoded with the step's others in `decode`."""
        self.batches.append((self.n_keys, batch, kinds))
        self.n_keys += len(batch.table)

    def exact(self, frames: list[Inbound], known: dict) -> list[TickAck]:
        """A batch that is not plain, through `decode_inbound` as ever: its measurements wait
        for `place`; its acknowledgements (of known vehicles) are returned."""
        acks = []
        base = self.n_keys
        self.n_keys += len(frames)
        index = {id(f): base + r for r, f in enumerate(frames)}
        for f, obj in decode_inbound(frames).items:
            if f.sysid not in known:
                continue
            if isinstance(obj, TickAck):
                acks.append(obj)
            elif isinstance(obj, LeaderMeasurement | RelativeMeasurement):
                self.add_object(index[id(f)], obj)
        return acks

    def decode(self) -> None:
        """The stashed batches' measurements, all at once: relative measurements and leader
        pairs through the batch decoders, what they do not pass through the exact ones."""
        if not self.batches:
            return
        if len(self.batches) == 1:
            base, batch, kinds = self.batches[0]
            table, payloads = batch.table, batch.payloads
        else:
            tables, parts, kind_parts, at = [], [], [], 0
            for _, batch, kinds in self.batches:
                t = batch.table
                if at:
                    t = t.copy()
                    t[:, fk.PAYLOAD_AT] += at
                tables.append(t)
                parts.append(batch.payloads)
                kind_parts.append(kinds)
                at += len(batch.payloads)
            table, payloads = np.concatenate(tables), np.concatenate(parts)
            kinds = np.concatenate(kind_parts)
        keys = np.concatenate([base + np.arange(len(b.table)) for base, b, _ in self.batches])
        self._step = RawBatch(table, payloads, [], [])
        sender = table[:, fk.SYSID]
        rel = np.flatnonzero(kinds == RELATIVE)
        if rel.size:
            rec = fk.records(table[rel], payloads, _REL)[1]
            got = codec.decode_relative_records(rec, sender[rel], self.orders)
            row = self.edge_lut[sender[rel], got.neighbour_id]
            take = got.ok & (row >= 0)
            self.add(keys[rel[take]], sender[rel[take]], row[take], got.t_us[take],
                     got.values[take])  # fmt: skip
            for r in rel[~got.ok].tolist():
                self._exact_relative(keys[r], self._message(r))
        lpn = np.flatnonzero(kinds == LPN)
        if lpn.size:  # plain batches: each followed by its companion (`take_batch`)
            hi = lpn + 1
            got = codec.decode_leader_records(
                fk.records(table[lpn], payloads, _LPN)[1],
                fk.records(table[hi], payloads, _LEADER_HI)[1],
                sender[lpn],
                self.orders,
            )
            take = got.ok & (sender[lpn] <= 3)
            self.add(keys[lpn[take]], sender[lpn[take]], sender[lpn[take]] - 1, got.t_us[take],
                     got.values[take])  # fmt: skip
            for r in lpn[~got.ok].tolist():
                self._exact_leader(keys[r], self._message(r), self._message(r + 1))

    def _message(self, r: int) -> mav.MAVLink_message:
        return row_message(self._step, r)

    def _exact_relative(self, key: int, msg: mav.MAVLink_message) -> None:
        try:
            obj = codec.decode_relative_measurement(msg)
        except WireError:
            return  # refused, as decode_inbound would
        self.add_object(key, obj)

    def _exact_leader(self, key: int, lpn: mav.MAVLink_message, hi: mav.MAVLink_message) -> None:
        try:
            obj = codec.decode_leader_measurement(lpn, hi)
        except WireError:
            return
        self.add_object(key, obj)

    def place(self, y: np.ndarray, mask: np.ndarray, t_us: int, n_ids: int) -> tuple:
        """Every measurement of the step into y / mask, in arrival order (`step_kernels.place`:
        late, duplicate, on time); (on_time, late, duplicate) counts per agent id."""
        if not self.key:
            zeros = np.zeros(n_ids, dtype=np.int64)
            return zeros, zeros, zeros
        cat = np.concatenate
        return place(
            cat(self.key), cat(self.agent), cat(self.row), cat(self.t_us), cat(self.values),
            t_us, y, mask, n_ids,
        )  # fmt: skip


class StepDatagrams:
    """A lockstep step's datagram to every vehicle, as one record array: row j holds vehicle
    j's SET_POSITION_TARGET_LOCAL_NED, MQS_SETPOINT_HIGHER_ORDER, ODOMETRY and MQS_TICK full
    payloads back to back (`msgids`, `offsets`: the frames of one row)."""

    CLASSES = (*codec.SWARM_STEP_CLASSES, mav.MAVLink_mqs_tick_message)

    def __init__(self) -> None:
        parts = [fk.record_dtype(cls) for cls in self.CLASSES]
        self.dtype = np.dtype([(f"m{j}", dt) for j, dt in enumerate(parts)])
        self.msgids = np.array([cls.id for cls in self.CLASSES], dtype=np.int64)
        self.offsets = np.cumsum([0] + [dt.itemsize for dt in parts]).astype(np.int64)

    def records(
        self, k: int, dt_us: int, ids: Sequence[int], out, next_step: int
    ) -> np.ndarray | None:
        """Step k's rows for vehicles ``ids`` (FusionOutput ``out``, indexed by id − 1) with
        MQS_TICK(next_step); None if the codec needs the message objects (a variance float32
        cannot hold: their packing refuses it, as ever)."""
        a = [i - 1 for i in ids]
        p_diag = out.p_diag[:, :, a].transpose(2, 1, 0)  # (K, order, axis)
        recs = codec.swarm_step_records(
            k * dt_us, ids, out.ref[a], out.fb_pos_m[a], out.fb_vel_m_s[a], p_diag[:, 0],
            p_diag[:, 1],
        )  # fmt: skip
        if recs is None:
            return None
        rows = np.empty(len(ids), self.dtype)
        for j, rec in enumerate((*recs, codec.tick_records(next_step, dt_us, ids))):
            rows[f"m{j}"] = rec
        return rows
