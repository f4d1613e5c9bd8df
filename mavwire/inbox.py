"""Decode a batch of accepted frames into domain objects, pairing companion messages.

A leader's LOCAL_POSITION_NED travels with its MQS_LEADER_HIGHER_ORDER, a setpoint's
SET_POSITION_TARGET_LOCAL_NED with its MQS_SETPOINT_HIGHER_ORDER (same sender, same time,
same datagram). ``decode_inbound`` pairs them, decodes everything the codec knows, and keeps
frames it rejects (with the reason) and frames it does not handle (e.g. a third-party
station's PARAM_REQUEST_LIST) apart, so one bad frame never hides the rest of a step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from mavwire import codec
from mavwire import frame_kernels as fk
from mavwire.domain import VehiclePose
from mavwire.errors import WireError
from mavwire.frames import GeodeticOrigin
from mavwire.framing import build_message
from mavwire.generated import mqs as mav
from mavwire.link import Inbound, RawBatch


@dataclass
class Decoded:
    """Result of :func:`decode_inbound`: ``items`` are (Inbound of the main frame, domain
    object) in arrival order; ``rejected`` (Inbound, error); ``unhandled`` frames the codec
    has no decoder for, or that lack the context to decode (see ``decode_inbound``)."""

    items: list[tuple[Inbound, object]] = field(default_factory=list)
    rejected: list[tuple[Inbound, WireError]] = field(default_factory=list)
    unhandled: list[Inbound] = field(default_factory=list)

    def of_type(self, kind: type) -> list:
        """The decoded objects of one domain type, in arrival order."""
        return [obj for _, obj in self.items if isinstance(obj, kind)]


_COMPANIONS = {
    "LOCAL_POSITION_NED": "MQS_LEADER_HIGHER_ORDER",
    "SET_POSITION_TARGET_LOCAL_NED": "MQS_SETPOINT_HIGHER_ORDER",
}


# decoders that need nothing but the frame (built once: a step decodes several batches)
_SINGLE: dict[str, Callable[[Inbound], object]] = {
    "MQS_RELATIVE_STATE": lambda f: codec.decode_relative_measurement(f.msg),
    "MQS_TRUTH": lambda f: codec.decode_truth(f.msg),
    "MQS_TICK": lambda f: codec.decode_tick(f.msg),
    "MQS_TICK_ACK": lambda f: codec.decode_tick_ack(f.msg),
    "HEARTBEAT": lambda f: codec.decode_heartbeat(f.msg),
    "ATTITUDE": lambda f: codec.decode_attitude(f.msg),
    "COMMAND_LONG": lambda f: codec.decode_command(f.msg),
    "SET_MODE": lambda f: codec.decode_set_mode(f.msg),
    "COMMAND_ACK": lambda f: codec.decode_command_ack(f.msg),
    "PARAM_SET": lambda f: codec.decode_sim_speedup(f.msg),
    "MQS_NEIGHBOURS": lambda f: codec.decode_neighbours(f.msg),
}


def decode_inbound(
    frames: Sequence[Inbound],
    *,
    own_id: int | None = None,
    pose: VehiclePose | None = None,
    origin: GeodeticOrigin | None = None,
) -> Decoded:
    """Decode ``frames`` (from ``Link.receive``).

    ``own_id`` is needed for ODOMETRY (it names no target); ``pose`` for setpoints in offset or
    body frames; ``origin`` for GLOBAL_POSITION_INT and COMMAND_INT (a DO_REPOSITION's
    latitude and longitude). Without them those frames are unhandled or rejected. A
    LOCAL_POSITION_NED without its companion is unhandled (a plain position report); a
    SET_POSITION_TARGET_LOCAL_NED without one decodes with jerk and snap kept current.
    """
    single = _SINGLE
    if own_id is not None or origin is not None:
        single = dict(_SINGLE)
        if own_id is not None:
            single["ODOMETRY"] = lambda f: codec.decode_state_estimate(f.msg, own_id)
        if origin is not None:
            single["GLOBAL_POSITION_INT"] = lambda f: codec.decode_global_position(f.msg, origin)
            single["COMMAND_INT"] = lambda f: codec.decode_command_int(f.msg, origin)

    out = Decoded()
    used: set[int] = set()
    for k, f in enumerate(frames):
        if k in used:
            continue
        kind = f.msg.get_type()
        try:
            if kind in _COMPANIONS:
                mate = _find_companion(frames, k, used)
                if kind == "LOCAL_POSITION_NED":
                    if mate is None:
                        out.unhandled.append(f)
                        continue
                    obj: object = codec.decode_leader_measurement(f.msg, frames[mate].msg)
                else:
                    higher = None if mate is None else frames[mate].msg
                    obj = codec.decode_setpoint(f.msg, higher, pose)
                if mate is not None:
                    used.add(mate)
            elif kind in single:
                obj = single[kind](f)
            else:
                out.unhandled.append(f)
                continue
        except WireError as e:
            out.rejected.append((f, e))
            continue
        out.items.append((f, obj))
    return out


def _find_companion(frames: Sequence[Inbound], k: int, used: set[int]) -> int | None:
    """Index of the first unused companion of frames[k] from the same sender and datagram
    neighbourhood (the frames after it), or None."""
    main = frames[k]
    want = _COMPANIONS[main.msg.get_type()]
    for j in range(k + 1, len(frames)):
        f = frames[j]
        if j in used or f.sysid != main.sysid or f.addr != main.addr:
            continue
        if f.msg.get_type() == want:
            return j
        if f.msg.get_type() == main.msg.get_type():
            return None  # the next main frame came first: this one has no companion
    return None


def inbound_of_batch(batch: RawBatch, data: bytes, keyed: bool) -> list[Inbound]:
    """The frames ``Link.receive()`` delivers for one datagram ``data`` that
    ``Link.parse_batch`` took into ``batch`` (a receiver that looked at the arrays and wants the
    exact path after all): the rows' message objects, built from the datagram's frames as the
    link builds them, or the datagram's slow frames. ``keyed``: the link verifies signatures."""
    if batch.slow:
        return [f for _, f in batch.slow]
    tail = (mav.MAVLINK_SIGNATURE_BLOCK_LEN if keyed else 0) + 2
    cols = [fk.START, fk.END, fk.MSGID, fk.CRC, fk.ADDR]
    out = []
    for start, end, msgid, crc, ai in batch.table[:, cols].tolist():
        frame = bytearray(data[start:end])
        try:
            msg = build_message(mav.mavlink_map[msgid], frame, end - start - tail, crc, keyed)
        except mav.MAVError:  # the link counted it: a clean frame pymavlink cannot instantiate
            continue
        out.append(Inbound(msg, frame[5], frame[6], batch.addrs[ai]))
    return out
