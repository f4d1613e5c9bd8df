"""Codec: mqs domain types <-> pymavlink message objects (the only place with NED, mm, cdeg).

Every ``encode_*`` returns message objects of the generated ``mqs`` dialect, ready for
``Link.send``; every ``decode_*`` takes parsed messages (whose header gives the sender's sysid)
and returns domain types in SI/ENU, raising :class:`DecodeError` on NaN, inf, absurd or
inconsistent values and :class:`UnsupportedError` on valid MAVLink mqs does not implement.

Float fields cross as float32, so ``decode(encode(x))`` equals :func:`to_wire_precision` of x
bit for bit for every vector field (the frame changes are signed permutations, exact).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavwire import batch_rules, frames
from mavwire.domain import (
    MAX_ORDER_MEASURED,
    MAX_ORDER_SETPOINT,
    ArmCommand,
    Attitude,
    CommandAck,
    FlightMode,
    GlobalPosition,
    LandCommand,
    LeaderMeasurement,
    Neighbours,
    RelativeMeasurement,
    RepositionCommand,
    RequestMessage,
    SetModeCommand,
    Setpoint,
    SimSpeedup,
    StateEstimate,
    TakeoffCommand,
    Tick,
    TickAck,
    Truth,
    VehicleCommand,
    VehiclePose,
    VehicleStatus,
    check_agent_id,
    check_orders,
    check_t_us,
)
from mavwire.errors import DecodeError, EncodeError, UnsupportedError, WireError
from mavwire.frame_kernels import record_dtype
from mavwire.framing import RawPayload, payload_slots
from mavwire.generated import mqs as mav

Message = mav.MAVLink_message

# Largest magnitude accepted per derivative order (m, m/s, m/s^2, m/s^3, m/s^4): anything
# beyond is a corrupted or hostile frame, not a quadcopter.
ABSURD_LIMIT = (1.0e6, 1.0e4, 1.0e5, 1.0e6, 1.0e7)
ABSURD_VARIANCE = 1.0e12
MAX_TIME_BOOT_MS = 2**32 - 1

SUPPORTED_SETPOINT_FRAMES = {
    mav.MAV_FRAME_LOCAL_NED: "LOCAL_NED",
    mav.MAV_FRAME_LOCAL_OFFSET_NED: "LOCAL_OFFSET_NED",
    mav.MAV_FRAME_BODY_NED: "BODY_NED",
    mav.MAV_FRAME_BODY_OFFSET_NED: "BODY_OFFSET_NED",
}
_OFFSET_FRAMES = (mav.MAV_FRAME_LOCAL_OFFSET_NED, mav.MAV_FRAME_BODY_OFFSET_NED)
_BODY_FRAMES = (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED)
# type_mask ignore bits of position, velocity, acceleration, per axis (x, y, z of the frame).
_IGNORE_BITS = (
    (
        mav.POSITION_TARGET_TYPEMASK_X_IGNORE,
        mav.POSITION_TARGET_TYPEMASK_Y_IGNORE,
        mav.POSITION_TARGET_TYPEMASK_Z_IGNORE,
    ),
    (
        mav.POSITION_TARGET_TYPEMASK_VX_IGNORE,
        mav.POSITION_TARGET_TYPEMASK_VY_IGNORE,
        mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE,
    ),
    (
        mav.POSITION_TARGET_TYPEMASK_AX_IGNORE,
        mav.POSITION_TARGET_TYPEMASK_AY_IGNORE,
        mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE,
    ),
)
ARM_FORCE_MAGIC = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (dis)arming
# ODOMETRY covariance upper-triangle indices of the x, y, z diagonal entries (6x6, row-major).
_COV_DIAG_XYZ = (0, 6, 11)
_COV_DIAG_ROT = (15, 18, 20)


# --- precision ---------------------------------------------------------------------------


def to_wire_precision(a: ArrayLike) -> NDArray[np.float64]:
    """The float32 rounding (nearest, ties to even) every float field of the wire applies,
    returned as float64; the in-process engine applies it where the SITL run would encode."""
    return np.asarray(a, dtype=np.float64).astype(np.float32).astype(np.float64)


def yaw_to_wire_precision(psi_rad: float) -> float:
    """What an ENU heading becomes after the NED float32 yaw field: exactly decode(encode)."""
    yaw_ned = np.float32(frames.yaw_enu_to_ned(psi_rad))
    return frames.yaw_ned_to_enu(float(yaw_ned))


# --- helpers -----------------------------------------------------------------------------


def _orders_to_mask(orders: Sequence[int]) -> int:
    return sum(1 << o for o in orders)


_MASK_ORDERS: dict[tuple[int, tuple[int, ...]], tuple[int, ...]] = {}  # valid masks seen


def _mask_to_orders(mask: int, allowed: Sequence[int], what: str) -> tuple[int, ...]:
    key = (mask, tuple(allowed))
    orders = _MASK_ORDERS.get(key)
    if orders is not None:
        return orders
    orders = tuple(o for o in range(8) if mask & (1 << o))
    bad = [o for o in orders if o not in allowed]
    if bad or not orders:
        raise DecodeError(
            f"{what}.valid_orders=0x{mask:02x} names orders {orders}; valid: a non-empty subset "
            f"of {tuple(allowed)}"
        )
    _MASK_ORDERS[key] = orders  # a uint8 mask: at most 256 entries per allowed set
    return orders


# The helpers below work on Python lists: for 3-vectors that is several times cheaper than
# numpy's per-call overhead, and the arithmetic (swap, negate) is the same, hence bit-exact.


def _rows_ok(rows: Sequence[Sequence[float]], orders: Sequence[int]) -> bool:
    for row, o in zip(rows, orders, strict=True):
        lim = ABSURD_LIMIT[o]
        for x in row:
            if not abs(x) <= lim:  # False for NaN too
                return False
    return True


def _limit_text(what: str, rows: Sequence[Sequence[float]], orders: Sequence[int]) -> str:
    return (
        f"{what}: orders {tuple(orders)} = {[list(r) for r in rows]} hold a non-finite value "
        f"or exceed the limits {[ABSURD_LIMIT[o] for o in orders]}"
    )


def _check_rows(what: str, rows: ArrayLike, orders: Sequence[int]) -> list[list[float]]:
    """Rows of derivative orders ``orders`` as lists of floats, NaN/inf/absurd refused."""
    r = np.asarray(rows, dtype=np.float64).tolist() if isinstance(rows, np.ndarray) else rows
    r = [[float(x) for x in row] for row in r]
    if not _rows_ok(r, orders):
        raise DecodeError(_limit_text(what, r, orders))
    return r


def _decode_rows(
    what: str, ned_rows: Sequence[Sequence[float]], orders: Sequence[int]
) -> list[list[float]]:
    """Decoded NED rows of derivative orders ``orders`` -> ENU rows, NaN/inf/absurd refused."""
    if not _rows_ok(ned_rows, orders):
        raise DecodeError(_limit_text(what, ned_rows, orders))
    return [[r[1], r[0], -r[2]] for r in ned_rows]


def _encode_rows(what: str, enu_rows: ArrayLike, orders: Sequence[int]) -> list[list[float]]:
    """ENU rows of derivative orders ``orders`` -> NED lists for float32 fields."""
    rows = enu_rows.tolist() if isinstance(enu_rows, np.ndarray) else enu_rows
    rows = [[float(x) for x in row] for row in rows]
    if not _rows_ok(rows, orders):
        raise EncodeError(_limit_text(what, rows, orders))
    return [[r[1], r[0], -r[2]] for r in rows]


def _full_rows(orders: Sequence[int], values: NDArray[np.float64], n: int) -> list[list[float]]:
    """``n`` rows with ``values[k]`` at row ``orders[k]`` and zeros elsewhere."""
    rows = [[0.0, 0.0, 0.0] for _ in range(n)]
    for o, row in zip(orders, values.tolist(), strict=True):
        rows[o] = row
    return rows


def _checked(what: str, value: float, order: int) -> float:
    """A decoded scalar field, rejecting NaN/inf and magnitudes beyond the order's limit."""
    v = float(value)
    if not abs(v) <= ABSURD_LIMIT[order]:  # False for NaN too
        raise DecodeError(f"{what}={v} is not finite or exceeds {ABSURD_LIMIT[order]}")
    return v


_F = TypeVar("_F", bound=Callable[..., object])


def _decoder(fn: _F) -> _F:
    """Make every refusal of a decoder a DecodeError (or UnsupportedError): a domain type's
    validation (e.g. a uint64 time beyond 2**63) is a property of the received frame."""

    @functools.wraps(fn)
    def wrapper(*args: object, **kwargs: object) -> object:
        try:
            return fn(*args, **kwargs)
        except (DecodeError, UnsupportedError):
            raise
        except WireError as e:
            raise DecodeError(f"{fn.__name__}: {e}") from e

    return wrapper  # type: ignore[return-value]


def _src(msg: Message) -> int:
    return _sender(msg.get_type(), msg.get_srcSystem())


def _sender(kind: str, sysid: int) -> int:
    if not 1 <= sysid <= 255:
        raise DecodeError(f"{kind} has sender sysid {sysid}; an agent id is 1..255")
    return sysid


def _type(msg: Message, name: str) -> None:
    if msg.get_type() != name:
        raise WireError(f"expected a {name} message, got {msg.get_type()}")


def _time_ms(t_us: int) -> int:
    ms = t_us // 1000
    if ms > MAX_TIME_BOOT_MS:
        raise EncodeError(f"t_us={t_us} overflows the uint32 time_boot_ms field (max ~49.7 days)")
    return ms


def _pair_time(what: str, time_boot_ms: int, time_usec: int) -> None:
    if time_usec // 1000 != time_boot_ms:
        raise DecodeError(
            f"{what}: companion time_usec={time_usec} does not match time_boot_ms={time_boot_ms}"
        )


# --- leader measurement: LOCAL_POSITION_NED + MQS_LEADER_HIGHER_ORDER ----------------------


def encode_leader_measurement(m: LeaderMeasurement) -> list[Message]:
    """[LOCAL_POSITION_NED (position, velocity), MQS_LEADER_HIGHER_ORDER (acc, jerk, orders,
    µs time)]; orders not measured travel as zeros."""
    return [cls(**f) for cls, f in _leader_fields(m)]


def encode_leader_measurement_payloads(m: LeaderMeasurement) -> list[RawPayload]:
    """:func:`encode_leader_measurement` as ``RawPayload`` s (same checks, same bytes)."""
    return [_fields_payload(cls, f) for cls, f in _leader_fields(m)]


def _leader_fields(m: LeaderMeasurement) -> list[tuple[type, dict]]:
    full = _full_rows(m.orders, m.values, 4)
    p, v, a, j = _encode_rows(f"LeaderMeasurement of agent {m.agent_id}", full, range(4))
    lpn = dict(time_boot_ms=_time_ms(m.t_us), x=p[0], y=p[1], z=p[2], vx=v[0], vy=v[1], vz=v[2])
    hi = dict(time_usec=m.t_us, valid_orders=_orders_to_mask(m.orders), acc_ned=a, jerk_ned=j)
    return [
        (mav.MAVLink_local_position_ned_message, lpn),
        (mav.MAVLink_mqs_leader_higher_order_message, hi),
    ]


_SLOTS: dict[type, dict[str, tuple[int, int]]] = {}


def _fields_payload(cls: type, fields: dict) -> RawPayload:
    """The payload ``cls(**fields)``'s generated ``pack`` gives: the same ``unpacker`` call
    with the same arguments in the generated order, without the message object."""
    slots = _SLOTS.get(cls)
    if slots is None:
        slots = _SLOTS[cls] = payload_slots(cls)
    args: list = [0] * sum(cls.lengths)
    for name, (at, n) in slots.items():
        if n == 1:
            args[at] = fields[name]
        else:
            args[at : at + n] = fields[name][:n]
    return RawPayload(cls.id, cls.crc_extra, cls.unpacker.pack(*args))


@_decoder
def decode_leader_measurement(lpn: Message, higher: Message) -> LeaderMeasurement:
    """LOCAL_POSITION_NED + its companion MQS_LEADER_HIGHER_ORDER (same sender, same time)."""
    _type(lpn, "LOCAL_POSITION_NED")
    _type(higher, "MQS_LEADER_HIGHER_ORDER")
    agent = _src(lpn)
    if _src(higher) != agent:
        raise DecodeError(
            f"LOCAL_POSITION_NED from {agent} paired with MQS_LEADER_HIGHER_ORDER from "
            f"{higher.get_srcSystem()}"
        )
    _pair_time("MQS_LEADER_HIGHER_ORDER", lpn.time_boot_ms, higher.time_usec)
    orders = _mask_to_orders(higher.valid_orders, (0, 1, 2, 3), "MQS_LEADER_HIGHER_ORDER")
    ned = {
        0: (lpn.x, lpn.y, lpn.z),
        1: (lpn.vx, lpn.vy, lpn.vz),
        2: higher.acc_ned,
        3: higher.jerk_ned,
    }
    values = _decode_rows(f"leader {agent}", [ned[o] for o in orders], orders)
    return LeaderMeasurement(agent, higher.time_usec, orders, values)


# --- relative measurement: MQS_RELATIVE_STATE ---------------------------------------------


def encode_relative_measurement(m: RelativeMeasurement) -> Message:
    """One MQS_RELATIVE_STATE (sender = the follower, neighbour_sysid = the in-neighbour)."""
    return mav.MAVLink_mqs_relative_state_message(**_relative_fields(m))


def encode_relative_payload(m: RelativeMeasurement) -> RawPayload:
    """:func:`encode_relative_measurement` as a ``RawPayload`` (same checks, same bytes)."""
    return _fields_payload(mav.MAVLink_mqs_relative_state_message, _relative_fields(m))


def _relative_fields(m: RelativeMeasurement) -> dict:
    full = _full_rows(m.orders, m.values, 4)
    p, v, a, j = _encode_rows(f"RelativeMeasurement of agent {m.agent_id}", full, range(4))
    return dict(
        time_usec=m.t_us,
        neighbour_sysid=m.neighbour_id,
        valid_orders=_orders_to_mask(m.orders),
        pos_ned=p,
        vel_ned=v,
        acc_ned=a,
        jerk_ned=j,
    )


@_decoder
def decode_relative_measurement(msg: Message) -> RelativeMeasurement:
    """MQS_RELATIVE_STATE -> RelativeMeasurement (agent id from the frame's sender sysid)."""
    _type(msg, "MQS_RELATIVE_STATE")
    agent = _src(msg)
    orders = _mask_to_orders(msg.valid_orders, (0, 1, 2, 3), "MQS_RELATIVE_STATE")
    ned = (msg.pos_ned, msg.vel_ned, msg.acc_ned, msg.jerk_ned)
    values = _decode_rows(f"relative {agent}", [ned[o] for o in orders], orders)
    try:
        return RelativeMeasurement(agent, msg.neighbour_sysid, msg.time_usec, orders, values)
    except WireError as e:
        raise DecodeError(f"MQS_RELATIVE_STATE: {e}") from e


# --- truth: MQS_TRUTH (vehicle to vehicle) ------------------------------------------------


def encode_truth(t: Truth) -> Message:
    """MQS_TRUTH with the sender's true position ... jerk in NED."""
    p, v, a, j = _encode_rows(f"Truth of agent {t.agent_id}", t.derivs, range(4))
    return mav.MAVLink_mqs_truth_message(
        time_usec=t.t_us, pos_ned=p, vel_ned=v, acc_ned=a, jerk_ned=j
    )


@_decoder
def decode_truth(msg: Message) -> Truth:
    """MQS_TRUTH -> Truth (agent id from the sender sysid)."""
    _type(msg, "MQS_TRUTH")
    agent = _src(msg)
    ned = (msg.pos_ned, msg.vel_ned, msg.acc_ned, msg.jerk_ned)
    return Truth(agent, msg.time_usec, _decode_rows(f"truth {agent}", ned, range(4)))


# --- lockstep: MQS_TICK, MQS_TICK_ACK -----------------------------------------------------


def encode_tick(t: Tick) -> Message:
    """MQS_TICK (fusion center -> vehicles)."""
    return mav.MAVLink_mqs_tick_message(**_tick_fields(t))


def _tick_fields(t: Tick) -> dict:
    return dict(time_usec=t.t_us, step=t.step, dt_usec=t.dt_us, target_system=t.target_id)


@_decoder
def decode_tick(msg: Message) -> Tick:
    """MQS_TICK -> Tick; the time must equal step * dt (a lockstep run starts at 0)."""
    _type(msg, "MQS_TICK")
    try:
        tick = Tick(msg.step, msg.time_usec, msg.dt_usec, msg.target_system)
    except WireError as e:
        raise DecodeError(f"MQS_TICK: {e}") from e
    if tick.t_us != tick.step * tick.dt_us:
        raise DecodeError(
            f"MQS_TICK: time_usec={tick.t_us} != step {tick.step} * dt_usec {tick.dt_us}"
        )
    return tick


#: the parameter a PARAM_SET names to change a real-time run's speed-up (ArduPilot SITL's)
SIM_SPEEDUP_PARAM = "SIM_SPEEDUP"


def encode_sim_speedup(s: SimSpeedup) -> Message:
    """PARAM_SET SIM_SPEEDUP (fusion center -> vehicle): the run's new speed-up."""
    return mav.MAVLink_param_set_message(
        target_system=s.target_id,
        target_component=1,
        param_id=SIM_SPEEDUP_PARAM.encode(),
        param_value=s.speedup,
        param_type=mav.MAV_PARAM_TYPE_REAL32,
    )


@_decoder
def decode_sim_speedup(msg: Message) -> SimSpeedup:
    """PARAM_SET -> SimSpeedup; a parameter other than SIM_SPEEDUP is not one a vehicle has."""
    _type(msg, "PARAM_SET")
    name = msg.param_id
    if not isinstance(name, str):
        name = bytes(name).decode("ascii", "replace")
    name = name.rstrip("\x00")
    if name != SIM_SPEEDUP_PARAM:
        raise UnsupportedError(f"PARAM_SET {name!r}: the only parameter is {SIM_SPEEDUP_PARAM}")
    return SimSpeedup(msg.target_system, float(msg.param_value))


def encode_neighbours(nb: Neighbours) -> Message:
    """MQS_NEIGHBOURS (fusion center -> vehicle): its re-selected in- or out-neighbours."""
    ids = list(nb.ids) + [0] * (Neighbours.MAX_IDS - len(nb.ids))
    return mav.MAVLink_mqs_neighbours_message(
        time_usec=nb.t_us, target_system=nb.target_id, target_component=1,
        relation=nb.relation, count=len(nb.ids), sysids=ids,
    )  # fmt: skip


@_decoder
def decode_neighbours(msg: Message) -> Neighbours:
    """MQS_NEIGHBOURS -> Neighbours; a count beyond the array, or a padding that is not 0,
    is refused."""
    _type(msg, "MQS_NEIGHBOURS")
    ids = list(msg.sysids)
    if not 0 <= msg.count <= len(ids) or any(ids[msg.count :]):
        raise WireError(f"MQS_NEIGHBOURS count={msg.count} does not match sysids {ids}")
    return Neighbours(msg.target_system, msg.time_usec, msg.relation, tuple(ids[: msg.count]))


def encode_tick_ack(a: TickAck) -> Message:
    """MQS_TICK_ACK (vehicle -> fusion center)."""
    return mav.MAVLink_mqs_tick_ack_message(time_usec=a.t_us, step=a.step)


def encode_tick_ack_payload(a: TickAck) -> RawPayload:
    """:func:`encode_tick_ack` as a ``RawPayload`` (same bytes)."""
    return _fields_payload(mav.MAVLink_mqs_tick_ack_message, dict(time_usec=a.t_us, step=a.step))


@_decoder
def decode_tick_ack(msg: Message) -> TickAck:
    """MQS_TICK_ACK -> TickAck (agent id from the sender sysid)."""
    _type(msg, "MQS_TICK_ACK")
    return TickAck(_src(msg), msg.step, msg.time_usec)


_TICK_ACK = mav.MAVLink_mqs_tick_ack_message
_TICK_ACK_AT = payload_slots(_TICK_ACK)


@_decoder
def decode_tick_ack_payload(sysid: int, payload: bytes) -> TickAck:
    """:func:`decode_tick_ack` of a frame from ``sysid`` with this full payload, without
    its message object (the fields read by the class's generated ``unpacker``)."""
    f = _TICK_ACK.unpacker.unpack(payload)
    step, t_us = f[_TICK_ACK_AT["step"][0]], f[_TICK_ACK_AT["time_usec"][0]]
    return TickAck(_sender("MQS_TICK_ACK", sysid), step, t_us)


# --- own estimate: ODOMETRY ---------------------------------------------------------------


def encode_state_estimate(e: StateEstimate) -> Message:
    """ODOMETRY as an external localization source sends it: pose and velocity in LOCAL_NED
    (frame_id = child_frame_id = MAV_FRAME_LOCAL_NED), attitude unknown (q[0] = NaN, rates
    NaN), diagonal covariances (off-diagonals 0, rotational entries NaN), estimator MOCAP."""
    p, v = _encode_rows(f"StateEstimate of agent {e.agent_id}", [e.pos_m, e.vel_m_s], (0, 1))
    nan = float("nan")
    pose_cov = [0.0] * 21
    vel_cov = [0.0] * 21
    for k, idx in enumerate(_COV_DIAG_XYZ):
        # a variance has no sign: permute ENU -> NED axes without negating
        pose_cov[idx] = float(e.pos_var_m2[(1, 0, 2)[k]])
        vel_cov[idx] = float(e.vel_var_m2_s2[(1, 0, 2)[k]])
    for idx in _COV_DIAG_ROT:
        pose_cov[idx] = nan
        vel_cov[idx] = nan
    return mav.MAVLink_odometry_message(
        time_usec=e.t_us,
        frame_id=mav.MAV_FRAME_LOCAL_NED,
        child_frame_id=mav.MAV_FRAME_LOCAL_NED,
        x=p[0],
        y=p[1],
        z=p[2],
        q=[nan, 0.0, 0.0, 0.0],
        vx=v[0],
        vy=v[1],
        vz=v[2],
        rollspeed=nan,
        pitchspeed=nan,
        yawspeed=nan,
        pose_covariance=pose_cov,
        velocity_covariance=vel_cov,
        reset_counter=0,
        estimator_type=mav.MAV_ESTIMATOR_TYPE_MOCAP,
        quality=0,
    )


@_decoder
def decode_state_estimate(msg: Message, agent_id: int) -> StateEstimate:
    """ODOMETRY (frames LOCAL_NED) -> StateEstimate of ``agent_id`` (ODOMETRY has no target
    field: the receiving vehicle knows who it is). Unknown covariance (NaN first element) is
    refused: the controller needs none, but mqs always sends it."""
    _type(msg, "ODOMETRY")
    check_agent_id("agent_id", agent_id)
    if msg.frame_id != mav.MAV_FRAME_LOCAL_NED or msg.child_frame_id != mav.MAV_FRAME_LOCAL_NED:
        raise UnsupportedError(
            f"ODOMETRY frame_id={msg.frame_id}, child_frame_id={msg.child_frame_id}; "
            f"mqs accepts only MAV_FRAME_LOCAL_NED ({mav.MAV_FRAME_LOCAL_NED}) for both"
        )
    ned = ((msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz))
    pos, vel = _decode_rows("ODOMETRY position, velocity", ned, (0, 1))
    # x, y, z diagonal entries of both covariances, NED order -> ENU order
    variances = []
    for name, cov in (("pose", msg.pose_covariance), ("velocity", msg.velocity_covariance)):
        n, e, d = (cov[i] for i in _COV_DIAG_XYZ)
        if not all(0.0 <= v <= ABSURD_VARIANCE for v in (n, e, d)):  # False for NaN too
            raise DecodeError(
                f"ODOMETRY {name}_covariance diagonal {[n, e, d]} must be in [0, {ABSURD_VARIANCE}]"
            )
        variances.append([e, n, d])
    return StateEstimate(agent_id, msg.time_usec, pos, vel, variances[0], variances[1])


# --- setpoint: SET_POSITION_TARGET_LOCAL_NED + MQS_SETPOINT_HIGHER_ORDER -------------------


def encode_setpoint(sp: Setpoint, target_component: int = 1) -> list[Message]:
    """[SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED; orders 0..2, yaw, yaw rate, type_mask
    from ``ref_valid`` and the None fields), MQS_SETPOINT_HIGHER_ORDER (jerk, snap)].

    Jerk and snap are all-or-nothing per order (the companion message has one bit per order).
    """
    ned = _encode_rows(f"Setpoint of agent {sp.agent_id}", sp.ref, range(MAX_ORDER_SETPOINT + 1))
    # ENU axis a lands on NED axis (1, 0, 2)[a]
    valid = sp.ref_valid.tolist()
    type_mask = 0
    for o in range(3):
        for a in range(3):
            if not valid[o][a]:
                type_mask |= _IGNORE_BITS[o][(1, 0, 2)[a]]
    if sp.yaw_rad is None:
        type_mask |= mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    if sp.yaw_rate_rad_s is None:
        type_mask |= mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    hi_orders = []
    for o in (3, 4):
        row = valid[o]
        if any(row) and not all(row):
            raise EncodeError(f"Setpoint.ref_valid[{o}]={row}: order {o} travels all axes or none")
        if all(row):
            hi_orders.append(o)
    yaw = 0.0 if sp.yaw_rad is None else frames.yaw_enu_to_ned(sp.yaw_rad)
    # a NED yaw rate (clockwise seen from above) is minus the ENU one
    yaw_rate = 0.0 if sp.yaw_rate_rad_s is None else -sp.yaw_rate_rad_s
    sp_msg = mav.MAVLink_set_position_target_local_ned_message(
        time_boot_ms=_time_ms(sp.t_us),
        target_system=sp.agent_id,
        target_component=target_component,
        coordinate_frame=mav.MAV_FRAME_LOCAL_NED,
        type_mask=type_mask,
        x=ned[0][0],
        y=ned[0][1],
        z=ned[0][2],
        vx=ned[1][0],
        vy=ned[1][1],
        vz=ned[1][2],
        afx=ned[2][0],
        afy=ned[2][1],
        afz=ned[2][2],
        yaw=yaw,
        yaw_rate=yaw_rate,
    )
    hi = mav.MAVLink_mqs_setpoint_higher_order_message(
        time_usec=sp.t_us,
        target_system=sp.agent_id,
        target_component=target_component,
        valid_orders=_orders_to_mask(hi_orders),
        jerk_ned=ned[3],
        snap_ned=ned[4],
    )
    return [sp_msg, hi]


def _heading_to_ned(yaw_ned_rad: float, v_frd_heading: Sequence[float]) -> list[float]:
    """A vector in the vehicle's heading frame (forward, right, down) -> NED."""
    c, s = math.cos(yaw_ned_rad), math.sin(yaw_ned_rad)
    f, r, d = v_frd_heading
    return [c * f - s * r, s * f + c * r, d]


@_decoder
def decode_setpoint(
    msg: Message, higher: Message | None = None, current: VehiclePose | None = None
) -> Setpoint:
    """SET_POSITION_TARGET_LOCAL_NED (+ optional MQS_SETPOINT_HIGHER_ORDER) -> Setpoint in ENU.

    type_mask ignore bits become ``ref_valid`` False (keep current); yaw / yaw-rate ignore
    become None. Frames (body axes are the heading frame: yaw only, z down, as ArduCopter):
    LOCAL_NED: all absolute, NED axes. LOCAL_OFFSET_NED: position = current + offset, NED axes.
    BODY_NED: position absolute; velocity, acceleration, jerk, snap in heading axes.
    BODY_OFFSET_NED: position = current + offset in heading axes, the rest in heading axes,
    yaw relative to the current heading. Offset and body frames need ``current``.
    Without the companion message jerk and snap are ref_valid False (keep current).
    FORCE_SET (force instead of acceleration) is refused.
    """
    _type(msg, "SET_POSITION_TARGET_LOCAL_NED")
    frame = msg.coordinate_frame
    if frame not in SUPPORTED_SETPOINT_FRAMES:
        raise UnsupportedError(
            f"SET_POSITION_TARGET_LOCAL_NED coordinate_frame={frame}; supported: "
            + ", ".join(f"{v}={k}" for k, v in SUPPORTED_SETPOINT_FRAMES.items())
        )
    mask = msg.type_mask
    if mask & mav.POSITION_TARGET_TYPEMASK_FORCE_SET:
        raise UnsupportedError(f"type_mask=0x{mask:04x} sets FORCE_SET; mqs takes accelerations")
    if frame != mav.MAV_FRAME_LOCAL_NED and current is None:
        raise WireError(
            f"coordinate_frame {SUPPORTED_SETPOINT_FRAMES[frame]} needs the vehicle's current pose"
        )
    # rows = orders 0..4, columns = NED axes (Python lists: see the helpers above)
    valid_ned = [[not mask & bit for bit in bits] for bits in _IGNORE_BITS]
    valid_ned += [[False] * 3, [False] * 3]
    fields = ((msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz))
    # ignored fields may hold anything (often NaN): zero them before checking
    used = [
        [f if v else 0.0 for f, v in zip(fr, vr, strict=True)]
        for fr, vr in zip(fields, valid_ned, strict=False)
    ]
    ned = _check_rows("SET_POSITION_TARGET_LOCAL_NED", used, range(3))
    ned += [[0.0] * 3, [0.0] * 3]
    t_us = msg.time_boot_ms * 1000
    if higher is not None:
        _type(higher, "MQS_SETPOINT_HIGHER_ORDER")
        if higher.target_system != msg.target_system:
            raise DecodeError(
                f"MQS_SETPOINT_HIGHER_ORDER target {higher.target_system} != setpoint target "
                f"{msg.target_system}"
            )
        _pair_time("MQS_SETPOINT_HIGHER_ORDER", msg.time_boot_ms, higher.time_usec)
        t_us = higher.time_usec
        if higher.valid_orders & ~0b11000:
            raise DecodeError(
                f"MQS_SETPOINT_HIGHER_ORDER.valid_orders=0x{higher.valid_orders:02x}; "
                "only bits 3 (jerk) and 4 (snap) are valid"
            )
        for o, vals in ((3, higher.jerk_ned), (4, higher.snap_ned)):
            if higher.valid_orders & (1 << o):
                valid_ned[o] = [True] * 3
                ned[o] = _check_rows("MQS_SETPOINT_HIGHER_ORDER", [vals], (o,))[0]

    yaw_ned = None
    if not mask & mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
        yaw_ned = _checked("SET_POSITION_TARGET_LOCAL_NED.yaw", msg.yaw, 0)
    yaw_rate_ned = None
    if not mask & mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE:
        yaw_rate_ned = _checked("SET_POSITION_TARGET_LOCAL_NED.yaw_rate", msg.yaw_rate, 1)

    if frame in _BODY_FRAMES:
        assert current is not None
        heading = frames.yaw_enu_to_ned(current.yaw_rad)
        rotate_from = 0 if frame == mav.MAV_FRAME_BODY_OFFSET_NED else 1
        for o in range(rotate_from, MAX_ORDER_SETPOINT + 1):
            if valid_ned[o][0] != valid_ned[o][1]:
                raise UnsupportedError(
                    f"type_mask=0x{mask:04x} ignores one horizontal axis of order {o} in a body "
                    "frame, where the heading rotation mixes them; ignore both or neither"
                )
            ned[o] = _heading_to_ned(heading, ned[o])
        if yaw_ned is not None and frame == mav.MAV_FRAME_BODY_OFFSET_NED:
            yaw_ned = heading + yaw_ned
    if frame in _OFFSET_FRAMES:
        assert current is not None
        e, n, u = current.pos_m.tolist()
        ned[0] = [ned[0][0] + n, ned[0][1] + e, ned[0][2] - u]

    ref = [[r[1], r[0], -r[2]] for r in ned]
    valid = [[v[1], v[0], v[2]] for v in valid_ned]
    yaw = None if yaw_ned is None else frames.yaw_ned_to_enu(yaw_ned)
    yaw_rate = None if yaw_rate_ned is None else -yaw_rate_ned
    try:
        return Setpoint(msg.target_system, t_us, ref, yaw, yaw_rate, valid)
    except WireError as e:
        raise DecodeError(f"SET_POSITION_TARGET_LOCAL_NED: {e}") from e


# --- HEARTBEAT ----------------------------------------------------------------------------


def encode_heartbeat(s: VehicleStatus) -> Message:
    """HEARTBEAT: QUADROTOR, autopilot GENERIC, custom mode = FlightMode, armed and guided bits."""
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if s.mode == FlightMode.GUIDED:
        base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
    if s.armed:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    return mav.MAVLink_heartbeat_message(
        type=mav.MAV_TYPE_QUADROTOR,
        autopilot=mav.MAV_AUTOPILOT_GENERIC,
        base_mode=base,
        custom_mode=int(s.mode),
        system_status=mav.MAV_STATE_ACTIVE if s.armed else mav.MAV_STATE_STANDBY,
        mavlink_version=3,
    )


@_decoder
def decode_heartbeat(msg: Message) -> VehicleStatus:
    """HEARTBEAT of an mqs vehicle -> VehicleStatus."""
    _type(msg, "HEARTBEAT")
    if not msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        raise UnsupportedError(f"HEARTBEAT base_mode=0x{msg.base_mode:02x} has no custom mode")
    try:
        mode = FlightMode(msg.custom_mode)
    except ValueError as e:
        valid = {m.name: int(m) for m in FlightMode}
        raise DecodeError(f"HEARTBEAT custom_mode={msg.custom_mode}; valid: {valid}") from e
    return VehicleStatus(_src(msg), bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED), mode)


# --- ATTITUDE (for ground stations) -------------------------------------------------------


def encode_attitude(a: Attitude) -> Message:
    """ATTITUDE: roll, pitch, yaw (rad, NED/FRD) = (phi, -theta, pi/2 - psi) and FRD body
    rates (p, -q, -r) from the internal ENU/FLU angles and rates."""
    roll, pitch, yaw = frames.euler_enu_flu_to_ned_frd(*a.euler_rad)
    p, q, r = frames.flu_to_frd(a.rates_rad_s).tolist()
    return mav.MAVLink_attitude_message(
        time_boot_ms=_time_ms(a.t_us),
        roll=roll,
        pitch=pitch,
        yaw=yaw,
        rollspeed=p,
        pitchspeed=q,
        yawspeed=r,
    )


@_decoder
def decode_attitude(msg: Message) -> Attitude:
    """ATTITUDE -> Attitude in ENU/FLU (agent id from the sender sysid)."""
    _type(msg, "ATTITUDE")
    angles = [_checked(f"ATTITUDE.{n}", getattr(msg, n), 0) for n in ("roll", "pitch", "yaw")]
    if not abs(angles[1]) <= np.pi / 2 + 1e-6:
        raise DecodeError(f"ATTITUDE.pitch={angles[1]} rad is outside [-pi/2, pi/2]")
    rates = _check_rows("ATTITUDE rates", [[msg.rollspeed, msg.pitchspeed, msg.yawspeed]], (1,))
    euler = frames.euler_ned_frd_to_enu_flu(*angles)
    return Attitude(_src(msg), msg.time_boot_ms * 1000, euler, frames.frd_to_flu(rates[0]))


# --- commands -----------------------------------------------------------------------------


def encode_command(cmd: VehicleCommand, target_component: int = 1) -> Message:
    """COMMAND_LONG for an ArmCommand, TakeoffCommand, SetModeCommand or LandCommand."""
    p = [0.0] * 7
    if isinstance(cmd, ArmCommand):
        command = mav.MAV_CMD_COMPONENT_ARM_DISARM
        p[0] = 1.0 if cmd.arm else 0.0
        p[1] = ARM_FORCE_MAGIC if cmd.force else 0.0
    elif isinstance(cmd, TakeoffCommand):
        command = mav.MAV_CMD_NAV_TAKEOFF
        p[3] = (
            float("nan") if cmd.yaw_rad is None else np.degrees(frames.yaw_enu_to_ned(cmd.yaw_rad))
        )
        p[6] = cmd.height_m
    elif isinstance(cmd, SetModeCommand):
        command = mav.MAV_CMD_DO_SET_MODE
        p[0] = float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        p[1] = float(int(cmd.mode))
    elif isinstance(cmd, LandCommand):
        command = mav.MAV_CMD_NAV_LAND
        p[3] = float("nan")  # keep the heading
    else:
        raise EncodeError(f"unknown command {cmd!r}")
    return mav.MAVLink_command_long_message(cmd.target_id, target_component, command, 0, *p)


@_decoder
def decode_command(msg: Message) -> VehicleCommand:
    """COMMAND_LONG -> ArmCommand | TakeoffCommand | SetModeCommand | LandCommand |
    RequestMessage.

    TAKEOFF: param7 = height above the local origin (m), param4 = yaw (deg, NED) or NaN.
    NAV_LAND: lands below where the vehicle is; a landing location (param5/param6 other than
    0 or NaN) raises UnsupportedError; abort altitude, precision-land mode, yaw and ground
    altitude (params 1, 2, 4, 7) are not used (the vehicle knows its ground: z = 0).
    DO_SET_MODE: with CUSTOM_MODE_ENABLED in param1, param2 is the FlightMode; without it the
    GUIDED_ENABLED bit of param1 selects GUIDED, else HOLD. A custom sub-mode (param3 other
    than 0 or NaN) is refused: that is PX4's numbering, whose AUTO (4) is not GUIDED (4).
    REQUEST_MESSAGE: param1 = the message id; GET_HOME_POSITION and
    REQUEST_AUTOPILOT_CAPABILITIES ask for HOME_POSITION and AUTOPILOT_VERSION (what stock
    stations ask at connect). Other commands raise UnsupportedError (the vehicle answers
    MAV_RESULT_UNSUPPORTED).
    """
    _type(msg, "COMMAND_LONG")
    target = msg.target_system
    params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
    if msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
        if msg.param1 not in (0.0, 1.0):
            raise DecodeError(f"ARM_DISARM param1={msg.param1}; valid: 1 (arm) or 0 (disarm)")
        try:
            return ArmCommand(target, msg.param1 == 1.0, msg.param2 == ARM_FORCE_MAGIC)
        except WireError as e:
            raise DecodeError(f"COMMAND_LONG ARM_DISARM: {e}") from e
    if msg.command == mav.MAV_CMD_NAV_LAND:
        for name, v in (("param5 (latitude)", msg.param5), ("param6 (longitude)", msg.param6)):
            if not (math.isnan(v) or v == 0.0):
                raise UnsupportedError(
                    f"NAV_LAND {name}={v}: landing at a location is not supported; the vehicle "
                    "lands below where it is (send 0 or NaN)"
                )
        try:
            return LandCommand(target)
        except WireError as e:
            raise DecodeError(f"COMMAND_LONG NAV_LAND: {e}") from e
    if msg.command == mav.MAV_CMD_NAV_TAKEOFF:
        height = _checked("TAKEOFF param7 (height, m)", msg.param7, 0)
        yaw = None
        if not np.isnan(msg.param4):
            yaw = frames.yaw_ned_to_enu(np.radians(_checked("TAKEOFF param4", msg.param4, 0)))
        try:
            return TakeoffCommand(target, height, yaw)
        except WireError as e:
            raise DecodeError(f"COMMAND_LONG TAKEOFF: {e}") from e
    asked = _REQUESTS.get(msg.command)
    if asked is not None or msg.command == mav.MAV_CMD_REQUEST_MESSAGE:
        if asked is None:
            asked = int(_checked("REQUEST_MESSAGE param1 (message id)", msg.param1, 0))
        try:
            return RequestMessage(target, asked)
        except WireError as e:
            raise DecodeError(f"COMMAND_LONG REQUEST_MESSAGE: {e}") from e
    if msg.command == mav.MAV_CMD_DO_SET_MODE:
        if not (math.isnan(msg.param3) or msg.param3 == 0.0):
            raise DecodeError(
                f"DO_SET_MODE param3 (custom sub-mode)={msg.param3}; mqs modes have none (send "
                "0 or NaN): a sub-mode is PX4's numbering, e.g. AUTO (4) LOITER (3)"
            )
        base = int(_checked("DO_SET_MODE param1", msg.param1, 0))
        mode = _flight_mode(base, msg.param2, "DO_SET_MODE param2")
        try:
            return SetModeCommand(target, mode)
        except WireError as e:
            raise DecodeError(f"COMMAND_LONG DO_SET_MODE: {e}") from e
    raise UnsupportedError(
        f"COMMAND_LONG command={msg.command} (params {params}) is not supported; supported: "
        f"{mav.MAV_CMD_COMPONENT_ARM_DISARM} ARM_DISARM, {mav.MAV_CMD_NAV_TAKEOFF} TAKEOFF, "
        f"{mav.MAV_CMD_NAV_LAND} NAV_LAND, {mav.MAV_CMD_DO_SET_MODE} DO_SET_MODE, "
        f"{mav.MAV_CMD_REQUEST_MESSAGE} REQUEST_MESSAGE, "
        f"{mav.MAV_CMD_GET_HOME_POSITION} GET_HOME_POSITION, "
        f"{mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES} REQUEST_AUTOPILOT_CAPABILITIES "
        f"(and {mav.MAV_CMD_DO_REPOSITION} DO_REPOSITION as COMMAND_INT)"
    )


# DO_REPOSITION frames: is the altitude above the home position (the local origin), else AMSL?
# (COMMAND_INT carries lat/lon as 1e-7 deg integers in all four; the *_INT names are the
# older, deprecated spelling of the same frames)
_REPOSITION_FRAMES = {
    mav.MAV_FRAME_GLOBAL: False,
    mav.MAV_FRAME_GLOBAL_INT: False,
    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT: True,
    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: True,
}
_REPOSITION_FLAGS = (
    mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE | mav.MAV_DO_REPOSITION_FLAGS_RELATIVE_YAW
)


@_decoder
def decode_command_int(msg: Message, origin: frames.GeodeticOrigin) -> RepositionCommand:
    """COMMAND_INT MAV_CMD_DO_REPOSITION -> RepositionCommand in ENU about ``origin``.

    x, y: latitude, longitude (1e-7 deg); z: altitude (m), AMSL in frame GLOBAL (GLOBAL_INT),
    above the home position (the local origin) in GLOBAL_RELATIVE_ALT (_INT). param2:
    MAV_DO_REPOSITION_FLAGS or NaN (0); CHANGE_MODE becomes ``change_mode``. Ground speed,
    loiter radius and yaw (params 1, 3, 4) are not used: the vehicle's controller sets the
    approach, and its yaw loop holds heading 0 (docs/wire.md). Other commands, and other
    frames, raise UnsupportedError (the vehicle answers MAV_RESULT_UNSUPPORTED).
    """
    _type(msg, "COMMAND_INT")
    if msg.command != mav.MAV_CMD_DO_REPOSITION:
        raise UnsupportedError(
            f"COMMAND_INT command={msg.command} is not supported; as COMMAND_INT mqs takes "
            f"{mav.MAV_CMD_DO_REPOSITION} DO_REPOSITION only (send others as COMMAND_LONG)"
        )
    relative = _REPOSITION_FRAMES.get(msg.frame)
    if relative is None:
        raise UnsupportedError(
            f"DO_REPOSITION frame={msg.frame}; supported: {mav.MAV_FRAME_GLOBAL} GLOBAL, "
            f"{mav.MAV_FRAME_GLOBAL_RELATIVE_ALT} GLOBAL_RELATIVE_ALT, "
            f"{mav.MAV_FRAME_GLOBAL_INT} GLOBAL_INT, "
            f"{mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT} GLOBAL_RELATIVE_ALT_INT"
        )
    flags = 0.0 if math.isnan(msg.param2) else float(msg.param2)
    if not (0 <= flags <= _REPOSITION_FLAGS and flags == int(flags)):
        raise DecodeError(
            f"DO_REPOSITION param2 (flags)={msg.param2}; valid: NaN or a sum of "
            f"{mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE} CHANGE_MODE, "
            f"{mav.MAV_DO_REPOSITION_FLAGS_RELATIVE_YAW} RELATIVE_YAW"
        )
    if not (abs(msg.x) <= 900_000_000 and abs(msg.y) <= 1_800_000_000):
        raise DecodeError(
            f"DO_REPOSITION x, y = {msg.x}, {msg.y}: not a latitude, longitude in 1e-7 deg "
            "(|lat| <= 90, |lon| <= 180)"
        )
    alt_m = _checked("DO_REPOSITION z (altitude, m)", msg.z, 0)
    if relative:
        alt_m += origin.alt_m
    pos = frames.enu_from_geodetic(origin, msg.x * 1e-7, msg.y * 1e-7, alt_m)
    _check_rows("DO_REPOSITION position", [pos], (0,))
    change_mode = bool(int(flags) & mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
    return RepositionCommand(msg.target_system, pos, change_mode)


# the older commands that each ask for one message
_REQUESTS = {
    mav.MAV_CMD_GET_HOME_POSITION: mav.MAVLINK_MSG_ID_HOME_POSITION,
    mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
}


def encode_home_position(origin: frames.GeodeticOrigin, t_us: int) -> Message:
    """HOME_POSITION: the local ENU origin (lat/lon 1e-7 deg, alt mm AMSL), local (0, 0, 0),
    level attitude."""
    return mav.MAVLink_home_position_message(
        latitude=int(round(origin.lat_deg * 1e7)),
        longitude=int(round(origin.lon_deg * 1e7)),
        altitude=int(round(origin.alt_m * 1000.0)),
        x=0.0, y=0.0, z=0.0, q=[1.0, 0.0, 0.0, 0.0],
        approach_x=0.0, approach_y=0.0, approach_z=0.0,
        time_usec=check_t_us("HOME_POSITION t_us", t_us),
    )  # fmt: skip


def encode_autopilot_version(agent_id: int) -> Message:
    """AUTOPILOT_VERSION: what a standalone vehicle can do (MAVLink 2, local position
    targets); no firmware versions (0), its agent id as the uid."""
    caps = mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    caps |= mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    return mav.MAVLink_autopilot_version_message(
        capabilities=caps, flight_sw_version=0, middleware_sw_version=0, os_sw_version=0,
        board_version=0, flight_custom_version=[0] * 8, middleware_custom_version=[0] * 8,
        os_custom_version=[0] * 8, vendor_id=0, product_id=0,
        uid=check_agent_id("AUTOPILOT_VERSION agent_id", agent_id), uid2=[0] * 18,
    )  # fmt: skip


def encode_extended_sys_state(landed_state: int) -> Message:
    """EXTENDED_SYS_STATE: ``landed_state`` (a MAV_LANDED_STATE), not a VTOL (vtol_state
    UNDEFINED). MAVSDK's in_air and landed_state come from it."""
    if landed_state not in range(mav.MAV_LANDED_STATE_ENUM_END):
        raise EncodeError(f"landed_state={landed_state!r} is not a MAV_LANDED_STATE")
    return mav.MAVLink_extended_sys_state_message(
        vtol_state=mav.MAV_VTOL_STATE_UNDEFINED, landed_state=landed_state
    )


def encode_sys_status() -> Message:
    """SYS_STATUS: no sensors reported, load 0, battery unknown (as MAVLink marks it)."""
    return mav.MAVLink_sys_status_message(
        onboard_control_sensors_present=0, onboard_control_sensors_enabled=0,
        onboard_control_sensors_health=0, load=0, voltage_battery=65535, current_battery=-1,
        battery_remaining=-1, drop_rate_comm=0, errors_comm=0, errors_count1=0,
        errors_count2=0, errors_count3=0, errors_count4=0,
    )  # fmt: skip


def _flight_mode(base_mode: int, custom_mode: float, what: str) -> FlightMode:
    """The FlightMode a mode request asks for: with CUSTOM_MODE_ENABLED in base_mode, the
    custom mode (ArduCopter's numbers); without it, GUIDED_ENABLED selects GUIDED, else HOLD."""
    if base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        try:
            return FlightMode(int(_checked(what, custom_mode, 0)))
        except ValueError as e:
            valid = {m.name: int(m) for m in FlightMode}
            raise DecodeError(f"{what}={custom_mode}; valid: {valid}") from e
    return FlightMode.GUIDED if base_mode & mav.MAV_MODE_FLAG_GUIDED_ENABLED else FlightMode.HOLD


@_decoder
def decode_set_mode(msg: Message) -> SetModeCommand:
    """SET_MODE (the plain message, deprecated in favour of DO_SET_MODE but still what some
    tools send) -> SetModeCommand; the same mode rules as DO_SET_MODE. A vehicle answers it
    with COMMAND_ACK whose command is SET_MODE's message id (11), as ArduPilot does."""
    _type(msg, "SET_MODE")
    mode = _flight_mode(int(msg.base_mode), msg.custom_mode, "SET_MODE custom_mode")
    try:
        return SetModeCommand(msg.target_system, mode)
    except WireError as e:
        raise DecodeError(f"SET_MODE: {e}") from e


def encode_command_ack(ack: CommandAck) -> Message:
    """COMMAND_ACK (vehicle -> the commanding station)."""
    return mav.MAVLink_command_ack_message(
        command=ack.command, result=ack.result, target_system=ack.target_id, target_component=0
    )


@_decoder
def decode_command_ack(msg: Message) -> CommandAck:
    """COMMAND_ACK -> CommandAck (agent id from the sender sysid)."""
    _type(msg, "COMMAND_ACK")
    return CommandAck(_src(msg), msg.target_system, msg.command, msg.result)


# --- GLOBAL_POSITION_INT (for map-based ground stations) ----------------------------------


def encode_global_position(
    origin: frames.GeodeticOrigin,
    t_us: int,
    pos_m: ArrayLike,
    vel_m_s: ArrayLike,
    yaw_rad: float | None = None,
) -> Message:
    """GLOBAL_POSITION_INT of a local ENU position/velocity about ``origin``: lat/lon 1e-7 deg,
    alt and relative_alt (above the origin) mm, velocity cm/s NED, heading cdeg or unknown."""
    try:
        pos, vel = np.asarray(pos_m, dtype=np.float64), np.asarray(vel_m_s, dtype=np.float64)
        _check_rows("GLOBAL_POSITION_INT input", [pos, vel], (0, 1))
    except (DecodeError, ValueError) as e:
        raise EncodeError(str(e)) from e
    vel = frames.enu_to_ned(vel)
    lat, lon, alt = frames.geodetic_from_enu(origin, pos)
    hdg = 65535
    if yaw_rad is not None:
        hdg = int(round(np.degrees(frames.yaw_enu_to_ned(yaw_rad)) * 100.0)) % 36000
    cm_s = [int(round(v * 100.0)) for v in vel]
    if any(abs(v) > 32767 for v in cm_s):
        raise EncodeError(f"vel_m_s={np.asarray(vel_m_s).tolist()} exceeds int16 cm/s")
    return mav.MAVLink_global_position_int_message(
        time_boot_ms=_time_ms(t_us),
        lat=int(round(lat * 1e7)),
        lon=int(round(lon * 1e7)),
        alt=int(round(alt * 1000.0)),
        relative_alt=int(round(float(pos[2]) * 1000.0)),
        vx=cm_s[0],
        vy=cm_s[1],
        vz=cm_s[2],
        hdg=hdg,
    )


@_decoder
def decode_global_position(msg: Message, origin: frames.GeodeticOrigin) -> GlobalPosition:
    """GLOBAL_POSITION_INT -> GlobalPosition in local ENU about ``origin`` (precision ~1 cm)."""
    _type(msg, "GLOBAL_POSITION_INT")
    pos = frames.enu_from_geodetic(origin, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt / 1000.0)
    _check_rows("GLOBAL_POSITION_INT position", [pos], (0,))
    vel = frames.ned_to_enu(np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64) / 100.0)
    yaw = None if msg.hdg == 65535 else frames.yaw_ned_to_enu(np.radians(msg.hdg / 100.0))
    return GlobalPosition(_src(msg), msg.time_boot_ms * 1000, pos, vel, yaw)


# --- a fusion-center step for the whole swarm at once ------------------------------------

_NED = (1, 0, 2)  # ENU axis order of NED axes n, e, d (d is then negated)
_FLIP = np.array([1.0, 1.0, -1.0])
_LIMITS = np.array(ABSURD_LIMIT)[:, None]
ORDER_LIMITS = np.array(ABSURD_LIMIT[:4], dtype=np.float64)  # per measured order 0..3


# a swarm step's setpoints: yaw and yaw rate not commanded, jerk and snap in the companion
_SWARM_TYPE_MASK = (
    mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
_SWARM_HIGHER_ORDERS = _orders_to_mask((3, 4))


def _swarm_step_checked(
    agent_ids: Sequence[int],
    ref: NDArray[np.float64],
    pos_m: NDArray[np.float64],
    vel_m_s: NDArray[np.float64],
    pos_var_m2: NDArray[np.float64],
    vel_var_m2_s2: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """A swarm step's (ref, (pos, vel), (pos var, vel var)) as float64 arrays, checked as
    ``encode_setpoint`` and ``encode_state_estimate`` check them (EncodeError)."""
    ref = np.asarray(ref, dtype=np.float64)
    own = np.stack([pos_m, vel_m_s], axis=1).astype(np.float64)  # (K, 2, 3)
    var = np.stack([pos_var_m2, vel_var_m2_s2], axis=1).astype(np.float64)
    for what, a, lim in (("Setpoint", ref, _LIMITS), ("StateEstimate", own, _LIMITS[:2])):
        bad = ~(np.abs(a) <= lim).all(axis=(1, 2))  # NaN fails too
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise EncodeError(
                _limit_text(f"{what} of agent {agent_ids[k]}", a[k], range(len(a[k])))
            )
    if not ((var >= 0.0) & np.isfinite(var)).all():
        raise EncodeError(f"StateEstimate variances must be finite and >= 0, got {var.tolist()}")
    return ref, own, var


def encode_swarm_step(
    t_us: int,
    agent_ids: Sequence[int],
    ref: NDArray[np.float64],
    pos_m: NDArray[np.float64],
    vel_m_s: NDArray[np.float64],
    pos_var_m2: NDArray[np.float64],
    vel_var_m2_s2: NDArray[np.float64],
) -> list[list[Message]]:
    """Per vehicle, the frames ``encode_setpoint(Setpoint(i, t_us, ref[k]))`` followed by
    ``encode_state_estimate(StateEstimate(i, t_us, pos_m[k], vel_m_s[k], pos_var_m2[k],
    vel_var_m2_s2[k]))`` give, equal field for field, for agent ids ``agent_ids`` (K of them),
    ``ref`` (K, 5, 3), the rest (K, 3): every setpoint order commanded, yaw and yaw rate not.
    The NED conversion and the checks run once over the arrays, not per vehicle and field."""
    ref, own, var = _swarm_step_checked(agent_ids, ref, pos_m, vel_m_s, pos_var_m2, vel_var_m2_s2)
    ref_ned = (ref[:, :, _NED] * _FLIP).tolist()
    own_ned = (own[:, :, _NED] * _FLIP).tolist()
    var_ned = var[:, :, _NED].tolist()  # a variance has no sign
    ms = _time_ms(t_us)
    ignore, hi_mask = _SWARM_TYPE_MASK, _SWARM_HIGHER_ORDERS
    nan = float("nan")
    out = []
    for k, i in enumerate(agent_ids):
        check_agent_id("agent id", i)
        r = ref_ned[k]
        (p, v), (pv, vv) = own_ned[k], var_ned[k]
        pose_cov = [0.0] * 21
        vel_cov = [0.0] * 21
        for c, idx in enumerate(_COV_DIAG_XYZ):
            pose_cov[idx] = pv[c]
            vel_cov[idx] = vv[c]
        for idx in _COV_DIAG_ROT:
            pose_cov[idx] = nan
            vel_cov[idx] = nan
        out.append(
            [
                mav.MAVLink_set_position_target_local_ned_message(
                    ms, i, 1, mav.MAV_FRAME_LOCAL_NED, ignore, *r[0], *r[1], *r[2], 0.0, 0.0
                ),
                mav.MAVLink_mqs_setpoint_higher_order_message(t_us, i, 1, hi_mask, r[3], r[4]),
                mav.MAVLink_odometry_message(
                    t_us,
                    mav.MAV_FRAME_LOCAL_NED,
                    mav.MAV_FRAME_LOCAL_NED,
                    *p,
                    [nan, 0.0, 0.0, 0.0],
                    *v,
                    nan,
                    nan,
                    nan,
                    pose_cov,
                    vel_cov,
                    0,
                    mav.MAV_ESTIMATOR_TYPE_MOCAP,
                    0,
                ),
            ]
        )
    return out


# --- a fusion-center step's relative measurements at once --------------------------------


_RELATIVE_DTYPE = record_dtype(mav.MAVLink_mqs_relative_state_message)
_RELATIVE_ORDERS = ("pos_ned", "vel_ned", "acc_ned", "jerk_ned")


@dataclass(frozen=True)
class RelativeBatch:
    """MQS_RELATIVE_STATE payloads decoded at once (see :func:`decode_relative_batch`)."""

    ok: NDArray[np.bool_]  # (K,) rows decoded here; the others must take the exact way
    neighbour_id: NDArray[np.int64]  # (K,)
    t_us: NDArray[np.uint64]  # (K,)
    values: NDArray[np.float64]  # (K, len(orders), 3) ENU, as RelativeMeasurement.values


def decode_relative_batch(
    payloads: Sequence[bytes], sender_ids: Sequence[int], orders: Sequence[int]
) -> RelativeBatch:
    """Full MQS_RELATIVE_STATE payloads (frames from ``sender_ids``) measuring ``orders``,
    decoded as arrays: :func:`decode_relative_records` of their records."""
    rec = np.frombuffer(b"".join(payloads), dtype=_RELATIVE_DTYPE)
    return decode_relative_records(rec, sender_ids, orders)


def decode_relative_records(
    rec: np.ndarray, sender_ids: ArrayLike, orders: Sequence[int]
) -> RelativeBatch:
    """MQS_RELATIVE_STATE payloads as records of the generated layout (:func:`record_dtype`;
    frames from ``sender_ids``) measuring ``orders``, decoded as arrays, with one check per
    array instead of per frame. Where ``ok``, row k is what :func:`decode_relative_measurement`
    gives for its frame (same float32 values, same NED -> ENU swap and sign): its valid_orders
    names exactly ``orders``, those rows are within ABSURD_LIMIT, its sender and neighbour are
    agent ids and differ, its time is one ``RelativeMeasurement`` takes. Rows not ``ok``
    promise nothing: give their frames to ``decode_relative_measurement``, which accepts or
    refuses them with its own message."""
    orders = tuple(orders)
    mask = _orders_to_mask(orders)
    raw = np.ascontiguousarray(rec).view(np.uint8).reshape(-1)
    sender = np.asarray(sender_ids, dtype=np.int64).reshape(-1)
    ok, nbr, t_us, values = batch_rules.relative_rows(
        raw, sender, mask, ORDER_LIMITS, np.array(orders, dtype=np.int64)
    )
    if not _orders_round_trip(mask, orders):
        ok[:] = False  # orders the exact way would not give back as they are: it decides
    return RelativeBatch(ok, nbr, t_us, values)


def batch_decodable(orders: Sequence[int]) -> bool:
    """Whether the batch decoders can take frames measuring ``orders`` (the exact decoders
    read their valid_orders back as these orders); else every row is theirs to decide."""
    orders = tuple(orders)
    return _orders_round_trip(_orders_to_mask(orders), orders)


def _orders_round_trip(mask: int, orders: tuple[int, ...]) -> bool:
    """Whether the exact decoders read ``mask`` (of orders 0..3) back as ``orders``."""
    try:
        return _mask_to_orders(mask, (0, 1, 2, 3), "valid_orders") == orders
    except DecodeError:
        return False


@dataclass(frozen=True)
class LeaderBatch:
    """Leader measurements decoded at once (see :func:`decode_leader_records`)."""

    ok: NDArray[np.bool_]  # (K,) rows decoded here; the others must take the exact way
    t_us: NDArray[np.uint64]  # (K,)
    values: NDArray[np.float64]  # (K, len(orders), 3) ENU, as LeaderMeasurement.values


def decode_leader_records(
    lpn: np.ndarray, higher: np.ndarray, sender_ids: ArrayLike, orders: Sequence[int]
) -> LeaderBatch:
    """LOCAL_POSITION_NED records and their companion MQS_LEADER_HIGHER_ORDER records (row k
    of each: one pair, both from ``sender_ids[k]``) measuring ``orders``, decoded as arrays.
    Where ``ok``, row k is what :func:`decode_leader_measurement` gives for the pair: the
    companion's valid_orders names exactly ``orders``, the times agree, the measured rows are
    within ABSURD_LIMIT, the sender is an agent id and the time one ``LeaderMeasurement``
    takes. Rows not ``ok`` promise nothing: the exact decoder accepts or refuses them."""
    orders = tuple(orders)
    mask = _orders_to_mask(orders)
    ok, t_us, values = batch_rules.leader_rows(
        np.ascontiguousarray(lpn).view(np.uint8).reshape(-1),
        np.ascontiguousarray(higher).view(np.uint8).reshape(-1),
        np.asarray(sender_ids, dtype=np.int64).reshape(-1),
        mask,
        ORDER_LIMITS,
        np.array(orders, dtype=np.int64),
    )
    if not _orders_round_trip(mask, orders):
        ok[:] = False
    return LeaderBatch(ok, t_us, values)


# --- a fusion-center step's frames as payloads, without message objects -----------------

_SPT = mav.MAVLink_set_position_target_local_ned_message
_SHO = mav.MAVLink_mqs_setpoint_higher_order_message
_ODOM = mav.MAVLink_odometry_message
_TICK = mav.MAVLink_mqs_tick_message
_TICK_DTYPE = record_dtype(_TICK)


def _payloads(cls: type, rec: np.ndarray) -> list[RawPayload]:
    raw, size = rec.tobytes(), rec.dtype.itemsize
    return [RawPayload(cls.id, cls.crc_extra, raw[k : k + size]) for k in range(0, len(raw), size)]


def encode_swarm_step_payloads(
    t_us: int,
    agent_ids: Sequence[int],
    ref: NDArray[np.float64],
    pos_m: NDArray[np.float64],
    vel_m_s: NDArray[np.float64],
    pos_var_m2: NDArray[np.float64],
    vel_var_m2_s2: NDArray[np.float64],
) -> list[list[Message | RawPayload]]:
    """:func:`encode_swarm_step`'s frames as ``RawPayload`` s (``Link.pack`` frames them),
    each byte for byte what its message's generated ``pack`` gives (the records of
    :func:`swarm_step_records`). Same checks, same errors; a variance float32 cannot hold gets
    the message objects (whose packing refuses it, as ever)."""
    recs = swarm_step_records(t_us, agent_ids, ref, pos_m, vel_m_s, pos_var_m2, vel_var_m2_s2)
    if recs is None:
        ids = [check_agent_id("agent id", i) for i in agent_ids]
        return encode_swarm_step(t_us, ids, ref, pos_m, vel_m_s, pos_var_m2, vel_var_m2_s2)
    spt, sho, odom = recs
    return [
        list(f)
        for f in zip(
            _payloads(_SPT, spt), _payloads(_SHO, sho), _payloads(_ODOM, odom), strict=True
        )
    ]


SWARM_STEP_CLASSES = (_SPT, _SHO, _ODOM)  # the order of a vehicle's frames in a step


class SwarmStepLayout:
    """A vehicle's datagram of a swarm step as one record: SET_POSITION_TARGET_LOCAL_NED,
    MQS_SETPOINT_HIGHER_ORDER, ODOMETRY (then ``extra`` classes, e.g. MQS_TICK, left zero),
    each in its generated layout (:func:`record_dtype`), back to back: field ``m{j}`` is
    message j. ``msgids``, ``offsets``: the frames of one row, for ``Link.pack_payloads``."""

    def __init__(self, extra: Sequence[type] = ()) -> None:
        self.classes = (*SWARM_STEP_CLASSES, *extra)
        parts = [record_dtype(cls) for cls in self.classes]
        self.dtype = np.dtype([(f"m{j}", dt) for j, dt in enumerate(parts)])
        self.msgids = np.array([cls.id for cls in self.classes], dtype=np.int64)
        self.offsets = np.cumsum([0] + [dt.itemsize for dt in parts]).astype(np.int64)
        row = np.zeros(1, self.dtype)
        spt, sho, odom = row["m0"], row["m1"], row["m2"]
        spt["type_mask"] = _SWARM_TYPE_MASK
        spt["target_component"] = 1
        spt["coordinate_frame"] = mav.MAV_FRAME_LOCAL_NED
        sho["target_component"] = 1
        sho["valid_orders"] = _SWARM_HIGHER_ORDERS
        odom["q"] = [np.nan, 0.0, 0.0, 0.0]
        for name in ("rollspeed", "pitchspeed", "yawspeed"):
            odom[name] = np.nan
        for name in ("pose_covariance", "velocity_covariance"):
            odom[name][:, list(_COV_DIAG_ROT)] = np.nan
        odom["frame_id"] = mav.MAV_FRAME_LOCAL_NED
        odom["child_frame_id"] = mav.MAV_FRAME_LOCAL_NED
        odom["estimator_type"] = mav.MAV_ESTIMATOR_TYPE_MOCAP
        self.template = row.view(np.uint8).copy()  # the fields that never change

        def at(j: int, name: str) -> int:
            return int(self.offsets[j]) + parts[j].fields[name][1]

        for j, names in ((0, ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz")),
                         (2, ("x", "y", "z")), (2, ("vx", "vy", "vz"))):  # fmt: skip
            if [at(j, n) for n in names] != list(range(at(j, names[0]), at(j, names[-1]) + 1, 4)):
                raise WireError(f"{self.classes[j].msgname}: {names} no longer lie in a row")
        self.at = np.array(
            [at(0, "time_boot_ms"), at(0, "x"), at(0, "target_system"),
             at(1, "time_usec"), at(1, "jerk_ned"), at(1, "target_system"),
             at(2, "time_usec"), at(2, "x"), at(2, "vx"),
             at(2, "pose_covariance"), at(2, "velocity_covariance")], dtype=np.int64,
        )  # fmt: skip
        self.cov_at = 4 * np.array(_COV_DIAG_XYZ, dtype=np.int64)  # x, y, z diagonal entries


def swarm_step_rows(
    layout: SwarmStepLayout,
    t_us: int,
    agent_ids: Sequence[int],
    ref: NDArray[np.float64],
    pos_m: NDArray[np.float64],
    vel_m_s: NDArray[np.float64],
    pos_var_m2: NDArray[np.float64],
    vel_var_m2_s2: NDArray[np.float64],
) -> np.ndarray | None:
    """:func:`encode_swarm_step`'s frames of every vehicle as one row each of ``layout``
    (row k's ``m0``, ``m1``, ``m2`` bytes: vehicle ``agent_ids[k]``'s full payloads, what the
    messages' generated ``pack`` writes; ``extra`` messages zero), filled in one compiled pass
    (`batch_rules.fill_swarm_step`). Same checks, same errors; None if a variance is beyond
    what float32 holds (the message objects refuse it when packed: take
    :func:`encode_swarm_step`)."""
    ms = _time_ms(t_us)
    ids = np.array([check_agent_id("agent id", i) for i in agent_ids], dtype=np.int64)
    ref = np.asarray(ref, dtype=np.float64)
    vectors = [np.asarray(a, dtype=np.float64) for a in (pos_m, vel_m_s, pos_var_m2, vel_var_m2_s2)]
    rows = np.empty(len(ids), layout.dtype)
    raw = rows.view(np.uint8).reshape(len(ids), layout.dtype.itemsize)  # no vehicle: (0, size)
    if (
        len(ids)
        and ref.shape == (len(ids), 5, 3)
        and all(v.shape == (len(ids), 3) for v in vectors)
    ):
        if batch_rules.fill_swarm_step(
            raw, layout.template, layout.at, layout.cov_at, t_us, ms, ids, ref, *vectors,
            np.asarray(ABSURD_LIMIT),
        ):  # fmt: skip
            return rows
    _swarm_step_checked(agent_ids, ref, pos_m, vel_m_s, pos_var_m2, vel_var_m2_s2)  # raises
    if not len(ids):
        return rows
    return None  # finite, checked, yet beyond float32: the message objects refuse it


_SWARM_LAYOUT = SwarmStepLayout()


def swarm_step_records(
    t_us: int,
    agent_ids: Sequence[int],
    ref: NDArray[np.float64],
    pos_m: NDArray[np.float64],
    vel_m_s: NDArray[np.float64],
    pos_var_m2: NDArray[np.float64],
    vel_var_m2_s2: NDArray[np.float64],
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`encode_swarm_step`'s SET_POSITION_TARGET_LOCAL_NED, MQS_SETPOINT_HIGHER_ORDER
    and ODOMETRY of every vehicle as three numpy record arrays of the generated layouts
    (:func:`record_dtype`; row k's bytes are vehicle ``agent_ids[k]``'s full payload): the
    fields of :func:`swarm_step_rows`. Same checks, same errors, None as there."""
    rows = swarm_step_rows(
        _SWARM_LAYOUT, t_us, agent_ids, ref, pos_m, vel_m_s, pos_var_m2, vel_var_m2_s2
    )
    return None if rows is None else (rows["m0"], rows["m1"], rows["m2"])


def tick_records(step: int, dt_us: int, target_ids: Sequence[int]) -> np.ndarray:
    """``encode_tick_payload(Tick(step, step * dt_us, dt_us, i))`` for every i in
    ``target_ids``, as one record array of MQS_TICK's generated layout (same checks)."""
    Tick(step, step * dt_us, dt_us, 0)  # the step's own rules, once
    ids = [check_agent_id("Tick.target_id", i) if i != 0 else 0 for i in target_ids]
    rec = np.zeros(len(ids), _TICK_DTYPE)
    rec["time_usec"] = step * dt_us
    rec["step"] = step
    rec["dt_usec"] = dt_us
    rec["target_system"] = ids
    return rec


def encode_tick_payload(t: Tick) -> RawPayload:
    """:func:`encode_tick` as a ``RawPayload`` (same bytes)."""
    return _fields_payload(_TICK, _tick_fields(t))


def encode_relative_payloads(
    agent_id: int,
    neighbour_ids: Sequence[int],
    t_us: int,
    orders: Sequence[int],
    values: NDArray[np.float64],
) -> list[RawPayload]:
    """A follower's measurement bundle, ``encode_relative_payload(RelativeMeasurement(agent_id,
    neighbour_ids[r], t_us, orders, values[:, r, :]))`` for every r, byte for byte, built as one
    numpy record of the generated layout (``values``: (len(orders), len(neighbour_ids), 3)
    ENU). The domain rules are checked once for the bundle; anything they or the limits would
    refuse takes the per-measurement way, which refuses it with its own error."""
    z = np.asarray(values, dtype=np.float64)
    orders = tuple(orders)
    n = len(neighbour_ids)
    try:
        check_agent_id("agent id", agent_id)
        check_t_us("t_us", t_us)
        same = check_orders("orders", orders, MAX_ORDER_MEASURED) == orders
        ids = [check_agent_id("neighbour id", j) for j in neighbour_ids]
    except WireError:
        same = False
    ok = same and z.shape == (len(orders), n, 3) and agent_id not in ids
    ok = ok and bool((np.abs(z) <= _LIMITS[list(orders)][:, :, None]).all())  # NaN fails too
    if not ok:
        return [
            encode_relative_payload(RelativeMeasurement(agent_id, j, t_us, orders, z[:, r, :]))
            for r, j in enumerate(neighbour_ids)
        ]
    full = np.zeros((n, 4, 3))
    full[:, list(orders)] = z.transpose(1, 0, 2)
    ned = full[:, :, _NED] * _FLIP  # unmeasured rows: zeros, their down axis -0.0 as ever
    rec = np.zeros(n, _RELATIVE_DTYPE)
    rec["time_usec"] = t_us
    for o, name in enumerate(_RELATIVE_ORDERS):
        rec[name] = ned[:, o]
    rec["neighbour_sysid"] = ids
    rec["valid_orders"] = _orders_to_mask(orders)
    return _payloads(mav.MAVLink_mqs_relative_state_message, rec)
