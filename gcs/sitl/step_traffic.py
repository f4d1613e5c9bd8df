"""A lockstep step's traffic at the fusion center as arrays, not one object per frame.

Inbound: the frames of a step arrive as `Link.receive_batch` tables. Each batch takes one
compiled call (`step_kernels.take_batch`): frames heard per vehicle, the step's
acknowledgements, and its measurements decoded by the batch decoders' row rules
(`mavwire.batch_rules`) into `StepInbox`'s buffers, keyed by arrival. Once the step's last
acknowledgement is in, `StepInbox.place` puts them into y / mask in another compiled call: a
frame of another step is late, a row already in is a duplicate, as the exact path counts them.

A row the rules do not pass takes the exact decoders; a batch that is not plain (a frame from
a datagram the scan refused, a LOCAL_POSITION_NED not followed by its companion) goes whole
through `mavwire.inbox.decode_inbound`, which pairs and decodes as it always has.

Outbound: `StepDatagrams` lays every vehicle's SET_POSITION_TARGET_LOCAL_NED,
MQS_SETPOINT_HIGHER_ORDER, ODOMETRY and MQS_TICK payloads of a step out as one record array
(`codec.swarm_step_rows`, `codec.tick_records`): vehicle j's datagram is row j's bytes,
framed by `Link.send_payloads`.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import SimpleNamespace

import numpy as np

from gcs.sitl.step_kernels import KINDS, LPN, REFUSED, place, take_batch
from mavwire import codec
from mavwire import frame_kernels as fk
from mavwire.domain import LeaderMeasurement, RelativeMeasurement, TickAck
from mavwire.errors import WireError
from mavwire.framing import build_message
from mavwire.generated import mqs as mav
from mavwire.inbox import decode_inbound
from mavwire.link import Inbound, RawBatch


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
    """One step's measurements in arrival order (their key), in growable buffers, until
    `place` puts them in: a plain batch's through the compiled rules (`reserve`, then
    `step_kernels.take_batch`, then `took`), the others' as the exact decoders give them
    (`exact`, `add_object`)."""

    def __init__(self, edge_row: dict[tuple[int, int], int], orders: Sequence[int]) -> None:
        self.orders = tuple(orders)
        self.orders_arr = np.array(self.orders, dtype=np.int64)
        self.bits = sum(1 << o for o in self.orders)  # valid_orders of exactly these orders
        self.decodable = codec.batch_decodable(self.orders)
        # (sender id, neighbour id) -> C0 row, −1 where the graph has no such edge
        self.edge_lut = np.full((256, 256), -1, dtype=np.int64)
        for (i, j), row in edge_row.items():
            self.edge_lut[i + 1, j + 1] = row
        self._allocate(64)
        self.clear()

    def _allocate(self, capacity: int) -> None:
        old = getattr(self, "buffers", None)
        self.buffers = (
            np.zeros((capacity, 3), dtype=np.int64),  # key, agent id, C0 row
            np.zeros(capacity, dtype=np.uint64),  # t_us
            np.zeros((capacity, len(self.orders), 3)),  # values, ENU
        )
        self.scratch = np.zeros((5, capacity), dtype=np.int64)  # see step_kernels.KINDS...
        if old is not None:
            for new, was in zip(self.buffers, old, strict=True):
                new[: len(was)] = was

    def _room(self, extra: int) -> None:
        capacity = len(self.buffers[0])
        if self.n + extra > capacity or extra > capacity:
            self._allocate(max(2 * capacity, self.n + extra))

    def clear(self) -> None:
        self.n = 0  # measurements in the buffers
        self.n_keys = 0  # frames seen this step (their arrival order)
        self.may_decode = True
        self.wrong_orders: dict[int, int] = {}

    def reserve(self, batch: RawBatch) -> None:
        """Room for a batch's measurements; whether `take_batch` may decode it (only frames of
        clean datagrams: any other batch goes whole through `exact`)."""
        self._room(len(batch.table))
        self.may_decode = not batch.slow

    def took(self, batch: RawBatch, n: int, n_refused: int) -> None:
        """A plain batch `take_batch` decoded (the buffers now hold n): the rows the compiled
        rules did not pass through the exact decoders."""
        self.n = n
        if n_refused:
            kinds = self.scratch[KINDS]
            for r in self.scratch[REFUSED, :n_refused].tolist():
                msg = row_message(batch, r)
                try:
                    if kinds[r] == LPN:
                        obj = codec.decode_leader_measurement(msg, row_message(batch, r + 1))
                    else:
                        obj = codec.decode_relative_measurement(msg)
                except WireError:
                    continue  # refused, as decode_inbound would
                self.add_object(self.n_keys + r, obj)
        self.n_keys += len(batch.table)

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
        if row < 0:
            return
        self._room(1)
        ints, times, values = self.buffers
        n = self.n
        ints[n] = key, obj.agent_id, row
        times[n] = obj.t_us
        values[n] = obj.values
        self.n = n + 1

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

    def place(self, y, mask, t_us: int, row_agent, live, counts) -> None:
        """Every measurement of the step into y / mask, in arrival order (`step_kernels.place`:
        late, duplicate, on time): ``counts`` per agent id, and the live ids left incomplete."""
        n = self.n
        ints, times, values = self.buffers
        place(ints[:n], times[:n], values[:n], t_us, y, mask, row_agent, live, counts)


class StepDatagrams:
    """A lockstep step's datagram to every vehicle, as one record array: row j holds vehicle
    j's SET_POSITION_TARGET_LOCAL_NED, MQS_SETPOINT_HIGHER_ORDER, ODOMETRY and MQS_TICK full
    payloads back to back (`codec.SwarmStepLayout`; `msgids`, `offsets`: a row's frames)."""

    def __init__(self) -> None:
        self.layout = codec.SwarmStepLayout(extra=(mav.MAVLink_mqs_tick_message,))
        self.msgids, self.offsets = self.layout.msgids, self.layout.offsets

    def records(
        self, k: int, dt_us: int, ids: Sequence[int], out, next_step: int
    ) -> np.ndarray | None:
        """Step k's rows for vehicles ``ids`` (FusionOutput ``out``, indexed by id − 1) with
        MQS_TICK(next_step); None if the codec needs the message objects (a variance float32
        cannot hold: their packing refuses it, as ever)."""
        if len(ids) == len(out.ref) and ids == list(range(1, len(ids) + 1)):
            ref, pos, vel, p_diag = out.ref, out.fb_pos_m, out.fb_vel_m_s, out.p_diag
        else:  # some vehicle is lost: the others' rows
            a = [i - 1 for i in ids]
            ref, pos, vel, p_diag = (
                out.ref[a],
                out.fb_pos_m[a],
                out.fb_vel_m_s[a],
                out.p_diag[:, :, a],
            )
        p_diag = p_diag.transpose(2, 1, 0)  # (K, order, axis)
        rows = codec.swarm_step_rows(
            self.layout, k * dt_us, ids, ref, pos, vel, p_diag[:, 0], p_diag[:, 1]
        )
        if rows is not None:
            rows["m3"] = codec.tick_records(next_step, dt_us, ids)
        return rows


def precompile() -> None:
    """Call the fusion center's step kernels once with the types a run calls them with, so
    their compiled code is in numba's on-disk cache (the SITL launcher does, before starting
    the processes: on a cold cache a fusion center would otherwise compile them at step 0
    while every vehicle waits)."""
    inbox = StepInbox({(3, 0): 0}, (0, 1, 2, 3))
    table = np.zeros((0, fk.N_COLUMNS), dtype=np.int64)
    take_batch(table, np.zeros(0, dtype=np.uint8), 4, 0, inbox)
    y, mask = np.zeros((3, 4, 1)), np.zeros(1, dtype=bool)
    live, counts = np.zeros(5, dtype=bool), np.zeros((4, 5), dtype=np.int64)
    place(*(b[:0] for b in inbox.buffers), 0, y, mask, np.zeros(1, dtype=np.int64), live, counts)
    for n in (1, 2):  # every vehicle answered; one of two lost (its rows picked out)
        out = SimpleNamespace(
            ref=np.zeros((n, 5, 3)), fb_pos_m=np.zeros((n, 3)), fb_vel_m_s=np.zeros((n, 3)),
            p_diag=np.zeros((3, 4, n)),
        )  # fmt: skip
        StepDatagrams().records(0, 10_000, [1], out, 1)
