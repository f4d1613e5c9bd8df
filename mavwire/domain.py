"""Frozen domain types that cross the wire, in SI units and the internal ENU/FLU frames.

Arrays are float64 copies made read-only at construction. Agent ids are MAVLink sysids
(1..255, agent id = array index + 1); times are simulation time since step 0 in integer
microseconds. Equality is by identity (arrays inside): compare fields in tests.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavwire.errors import WireError

MAX_ORDER_MEASURED = 3  # position ... jerk
MAX_ORDER_SETPOINT = 4  # position ... snap
MAX_T_US = 2**63 - 1


def check_agent_id(name: str, value: int) -> int:
    """``value`` as an agent id (MAVLink sysid 1..255) or WireError naming ``name``."""
    if type(value) is int and 1 <= value <= 255:  # the common case, decided cheaply
        return value
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 1 <= value <= 255:
        raise WireError(f"{name}={value!r} is not an agent id (an integer sysid in 1..255)")
    return int(value)


def check_t_us(name: str, value: int) -> int:
    """``value`` as a non-negative integer microsecond time or WireError naming ``name``."""
    if type(value) is int and 0 <= value <= MAX_T_US:  # the common case, decided cheaply
        return value
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise WireError(f"{name}={value!r} must be an integer number of microseconds")
    if not 0 <= value <= MAX_T_US:
        raise WireError(f"{name}={value} must be in [0, 2**63 - 1] microseconds")
    return int(value)


# (orders, max_order) -> the canonical int tuple, for tuples already checked once: a step
# checks the same few order sets thousands of times (keys compare equal exactly when the rule
# gives the same tuple, e.g. (0.0, 1) and (0, 1))
_CHECKED_ORDERS: dict[tuple, tuple[int, ...]] = {}


def check_orders(name: str, orders: tuple[int, ...], max_order: int) -> tuple[int, ...]:
    """A non-empty, sorted, duplicate-free tuple of derivative orders in 0..max_order."""
    if type(orders) is tuple:
        try:
            return _CHECKED_ORDERS[orders, max_order]
        except (KeyError, TypeError):  # TypeError: an unhashable entry, refused below
            pass
    t = tuple(int(o) for o in orders)
    if not t or list(t) != sorted(set(t)) or t[0] < 0 or t[-1] > max_order:
        raise WireError(
            f"{name}={orders!r} must be a non-empty sorted tuple of distinct orders in "
            f"0..{max_order}, e.g. (0, 1, 2, 3) or (0,)"
        )
    if type(orders) is tuple and len(_CHECKED_ORDERS) < 1024:
        _CHECKED_ORDERS[orders, max_order] = t
    return t


_add_reduce = np.add.reduce


def frozen_array(name: str, value: ArrayLike, shape: tuple[int, ...]) -> NDArray[np.float64]:
    """A read-only float64 copy of ``value`` with exactly ``shape`` and finite entries."""
    a = np.array(value, dtype=np.float64)
    if a.shape != shape:
        raise WireError(f"{name} must have shape {shape}, got {a.shape}")
    # a finite sum means every entry is finite (one reduction, cheaper than isfinite + all);
    # a non-finite one may still be an overflow of finite entries: then the full test decides
    if not math.isfinite(_add_reduce(a, axis=None)) and not np.isfinite(a).all():
        raise WireError(f"{name} must be finite, got {a.tolist()}")
    a.setflags(write=False)
    return a


def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True, eq=False)
class LeaderMeasurement:
    """A leader's absolute measurement of its own orders ``orders``; ``values[k]`` is order
    ``orders[k]`` in ENU (m, m/s, m/s^2, m/s^3), shape (len(orders), 3)."""

    agent_id: int
    t_us: int
    orders: tuple[int, ...]
    values: NDArray[np.float64]

    def __post_init__(self) -> None:
        check_agent_id("LeaderMeasurement.agent_id", self.agent_id)
        check_t_us("LeaderMeasurement.t_us", self.t_us)
        orders = check_orders("LeaderMeasurement.orders", self.orders, MAX_ORDER_MEASURED)
        _set(self, "orders", orders)
        values = frozen_array("LeaderMeasurement.values", self.values, (len(orders), 3))
        _set(self, "values", values)


@dataclass(frozen=True, eq=False)
class RelativeMeasurement:
    """Follower ``agent_id``'s measurement of r_j - r_i to in-neighbour ``neighbour_id``;
    ``values[k]`` is order ``orders[k]`` in ENU, shape (len(orders), 3)."""

    agent_id: int
    neighbour_id: int
    t_us: int
    orders: tuple[int, ...]
    values: NDArray[np.float64]

    def __post_init__(self) -> None:
        check_agent_id("RelativeMeasurement.agent_id", self.agent_id)
        check_agent_id("RelativeMeasurement.neighbour_id", self.neighbour_id)
        if self.neighbour_id == self.agent_id:
            raise WireError(f"RelativeMeasurement: agent {self.agent_id} cannot measure itself")
        check_t_us("RelativeMeasurement.t_us", self.t_us)
        orders = check_orders("RelativeMeasurement.orders", self.orders, MAX_ORDER_MEASURED)
        _set(self, "orders", orders)
        values = frozen_array("RelativeMeasurement.values", self.values, (len(orders), 3))
        _set(self, "values", values)


def _all_valid() -> NDArray[np.bool_]:
    a = np.ones((MAX_ORDER_SETPOINT + 1, 3), dtype=bool)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Setpoint:
    """A reference for vehicle ``agent_id`` at ``t_us``: ``ref[o]`` is order o = 0..4 in ENU
    (m, m/s, m/s^2, m/s^3, m/s^4), shape (5, 3). ``ref_valid[o, axis]`` False means "keep your
    current reference for that component" (a type_mask ignore bit); its ``ref`` entry is 0.
    ``yaw_rad`` (ENU heading, from east, counter-clockwise) and ``yaw_rate_rad_s`` are None
    when not commanded."""

    agent_id: int
    t_us: int
    ref: NDArray[np.float64]
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    ref_valid: NDArray[np.bool_] = field(default_factory=_all_valid)

    def __post_init__(self) -> None:
        check_agent_id("Setpoint.agent_id", self.agent_id)
        check_t_us("Setpoint.t_us", self.t_us)
        shape = (MAX_ORDER_SETPOINT + 1, 3)
        valid = np.array(self.ref_valid, dtype=bool)
        if valid.shape != shape:
            raise WireError(f"Setpoint.ref_valid must have shape {shape}, got {valid.shape}")
        valid.setflags(write=False)
        ref = np.where(valid, np.asarray(self.ref, dtype=np.float64), 0.0)
        _set(self, "ref", frozen_array("Setpoint.ref", ref, shape))
        _set(self, "ref_valid", valid)
        for name in ("yaw_rad", "yaw_rate_rad_s"):
            v = getattr(self, name)
            if v is not None:
                if not np.isfinite(v):
                    raise WireError(f"Setpoint.{name}={v} must be finite or None")
                _set(self, name, float(v))

    def merged_into(self, current_ref: ArrayLike) -> NDArray[np.float64]:
        """The (5, 3) reference after applying this setpoint to ``current_ref``: components
        whose ``ref_valid`` is False keep their current value."""
        cur = np.asarray(current_ref, dtype=np.float64)
        if cur.shape != self.ref.shape:
            raise WireError(f"current_ref must have shape {self.ref.shape}, got {cur.shape}")
        return np.where(self.ref_valid, self.ref, cur)


@dataclass(frozen=True, eq=False)
class VehiclePose:
    """What a vehicle knows of itself to resolve offset and body setpoint frames:
    position ``pos_m`` (ENU, m) and heading ``yaw_rad`` (ENU, from east, counter-clockwise)."""

    pos_m: NDArray[np.float64]
    yaw_rad: float

    def __post_init__(self) -> None:
        _set(self, "pos_m", frozen_array("VehiclePose.pos_m", self.pos_m, (3,)))
        if not np.isfinite(self.yaw_rad):
            raise WireError(f"VehiclePose.yaw_rad={self.yaw_rad} must be finite")
        _set(self, "yaw_rad", float(self.yaw_rad))


@dataclass(frozen=True, eq=False)
class StateEstimate:
    """The fusion center's estimate of vehicle ``agent_id``: position (m) and velocity (m/s)
    in ENU with per-axis variances (m^2, m^2/s^2) on the diagonal, ENU axis order."""

    agent_id: int
    t_us: int
    pos_m: NDArray[np.float64]
    vel_m_s: NDArray[np.float64]
    pos_var_m2: NDArray[np.float64]
    vel_var_m2_s2: NDArray[np.float64]

    def __post_init__(self) -> None:
        check_agent_id("StateEstimate.agent_id", self.agent_id)
        check_t_us("StateEstimate.t_us", self.t_us)
        for name in ("pos_m", "vel_m_s", "pos_var_m2", "vel_var_m2_s2"):
            _set(self, name, frozen_array(f"StateEstimate.{name}", getattr(self, name), (3,)))
        for name in ("pos_var_m2", "vel_var_m2_s2"):
            if (getattr(self, name) < 0.0).any():
                raise WireError(f"StateEstimate.{name}={getattr(self, name)} must be >= 0")


@dataclass(frozen=True, eq=False)
class Truth:
    """Vehicle ``agent_id``'s true position ... jerk, ``derivs`` (4, 3) ENU; vehicle-to-vehicle
    only, for relative sensing."""

    agent_id: int
    t_us: int
    derivs: NDArray[np.float64]

    def __post_init__(self) -> None:
        check_agent_id("Truth.agent_id", self.agent_id)
        check_t_us("Truth.t_us", self.t_us)
        _set(self, "derivs", frozen_array("Truth.derivs", self.derivs, (4, 3)))


@dataclass(frozen=True)
class Tick:
    """Lockstep: start step ``step`` at ``t_us`` lasting ``dt_us``; ``target_id`` 0 = all."""

    step: int
    t_us: int
    dt_us: int
    target_id: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.step < 2**32:
            raise WireError(f"Tick.step={self.step} must be in [0, 2**32)")
        check_t_us("Tick.t_us", self.t_us)
        if not 0 < self.dt_us < 2**32:
            raise WireError(f"Tick.dt_us={self.dt_us} must be in [1, 2**32) microseconds")
        if self.target_id != 0:
            check_agent_id("Tick.target_id", self.target_id)


@dataclass(frozen=True)
class TickAck:
    """Lockstep: vehicle ``agent_id`` finished step ``step`` (that began at ``t_us``)."""

    agent_id: int
    step: int
    t_us: int

    def __post_init__(self) -> None:
        check_agent_id("TickAck.agent_id", self.agent_id)
        if not 0 <= self.step < 2**32:
            raise WireError(f"TickAck.step={self.step} must be in [0, 2**32)")
        check_t_us("TickAck.t_us", self.t_us)


@dataclass(frozen=True)
class SimSpeedup:
    """Real time: the fusion center runs its clock at ``speedup`` × wall time from now on;
    vehicle ``target_id`` follows it (PARAM_SET of ArduPilot's SITL parameter SIM_SPEEDUP)."""

    target_id: int
    speedup: float

    def __post_init__(self) -> None:
        check_agent_id("SimSpeedup.target_id", self.target_id)
        if not (math.isfinite(self.speedup) and self.speedup > 0.0):
            raise WireError(f"SimSpeedup.speedup={self.speedup} must be a finite number > 0")


@dataclass(frozen=True)
class Neighbours:
    """The measurement graph re-selected (MQS_NEIGHBOURS): from the step after ``t_us`` on,
    vehicle ``target_id`` measures ``ids`` (relation IN, in that order) or is measured by them
    (relation OUT: where its truth goes; OUT_MORE: 32 more of them, after an OUT)."""

    IN = 0
    OUT = 1
    OUT_MORE = 2
    MAX_IDS = 32

    target_id: int
    t_us: int
    relation: int
    ids: tuple[int, ...]

    def __post_init__(self) -> None:
        check_agent_id("Neighbours.target_id", self.target_id)
        if self.relation not in (self.IN, self.OUT, self.OUT_MORE):
            raise WireError(f"Neighbours.relation={self.relation}: 0 (in), 1 (out) or 2 (more out)")
        if len(self.ids) > self.MAX_IDS:
            raise WireError(
                f"Neighbours.ids has {len(self.ids)} agents; one message carries at most "
                f"{self.MAX_IDS}"
            )
        for j in self.ids:
            check_agent_id("Neighbours.ids", j)
        if len(set(self.ids)) != len(self.ids) or self.target_id in self.ids:
            raise WireError(f"Neighbours.ids {self.ids}: distinct agents other than the target")


class FlightMode(enum.IntEnum):
    """An mqs vehicle's mode (dialect enum MQS_CUSTOM_MODE: ArduCopter's LOITER, GUIDED and
    LAND numbers, which is how MAVProxy and other stations name a quadrotor's custom modes)."""

    HOLD = 5
    GUIDED = 4
    LAND = 9


@dataclass(frozen=True)
class VehicleStatus:
    """What a vehicle's HEARTBEAT says: armed or not, and its mode."""

    agent_id: int
    armed: bool
    mode: FlightMode

    def __post_init__(self) -> None:
        check_agent_id("VehicleStatus.agent_id", self.agent_id)
        _set(self, "mode", FlightMode(self.mode))


@dataclass(frozen=True, eq=False)
class GlobalPosition:
    """A vehicle's position as GLOBAL_POSITION_INT carries it, converted back to local ENU
    about a geodetic origin: ``pos_m`` (m), ``vel_m_s`` (m/s), ``yaw_rad`` (ENU) or None."""

    agent_id: int
    t_us: int
    pos_m: NDArray[np.float64]
    vel_m_s: NDArray[np.float64]
    yaw_rad: float | None = None

    def __post_init__(self) -> None:
        check_agent_id("GlobalPosition.agent_id", self.agent_id)
        check_t_us("GlobalPosition.t_us", self.t_us)
        _set(self, "pos_m", frozen_array("GlobalPosition.pos_m", self.pos_m, (3,)))
        _set(self, "vel_m_s", frozen_array("GlobalPosition.vel_m_s", self.vel_m_s, (3,)))


@dataclass(frozen=True)
class ArmCommand:
    """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM to ``target_id``: arm (True) or disarm."""

    target_id: int
    arm: bool
    force: bool = False

    def __post_init__(self) -> None:
        check_agent_id("ArmCommand.target_id", self.target_id)


@dataclass(frozen=True)
class TakeoffCommand:
    """COMMAND_LONG MAV_CMD_NAV_TAKEOFF: climb to ``height_m`` above the local origin (ENU z);
    ``yaw_rad`` (ENU) or None to keep the heading."""

    target_id: int
    height_m: float
    yaw_rad: float | None = None

    def __post_init__(self) -> None:
        check_agent_id("TakeoffCommand.target_id", self.target_id)
        if not 0.0 < self.height_m <= 1000.0:
            raise WireError(f"TakeoffCommand.height_m={self.height_m}; valid: (0, 1000] m")
        if self.yaw_rad is not None and not np.isfinite(self.yaw_rad):
            raise WireError(f"TakeoffCommand.yaw_rad={self.yaw_rad} must be finite or None")


@dataclass(frozen=True)
class SetModeCommand:
    """COMMAND_LONG MAV_CMD_DO_SET_MODE: switch to ``mode``."""

    target_id: int
    mode: FlightMode

    def __post_init__(self) -> None:
        check_agent_id("SetModeCommand.target_id", self.target_id)
        _set(self, "mode", FlightMode(self.mode))


@dataclass(frozen=True)
class LandCommand:
    """COMMAND_LONG MAV_CMD_NAV_LAND to ``target_id``: land on the ground below (mode LAND)."""

    target_id: int

    def __post_init__(self) -> None:
        check_agent_id("LandCommand.target_id", self.target_id)


@dataclass(frozen=True, eq=False)
class RepositionCommand:
    """COMMAND_INT MAV_CMD_DO_REPOSITION to ``target_id``: fly to ``pos_m`` (ENU about the
    local origin, m) and hold there; ``change_mode`` (MAV_DO_REPOSITION_FLAGS_CHANGE_MODE):
    switch to GUIDED for it rather than require GUIDED already."""

    target_id: int
    pos_m: NDArray[np.float64]
    change_mode: bool = False

    def __post_init__(self) -> None:
        check_agent_id("RepositionCommand.target_id", self.target_id)
        _set(self, "pos_m", frozen_array("RepositionCommand.pos_m", self.pos_m, (3,)))
        _set(self, "change_mode", bool(self.change_mode))


@dataclass(frozen=True)
class RequestMessage:
    """COMMAND_LONG MAV_CMD_REQUEST_MESSAGE (and its older forms GET_HOME_POSITION,
    REQUEST_AUTOPILOT_CAPABILITIES): send ``message_id`` once."""

    target_id: int
    message_id: int

    def __post_init__(self) -> None:
        check_agent_id("RequestMessage.target_id", self.target_id)


VehicleCommand = (
    ArmCommand | TakeoffCommand | SetModeCommand | LandCommand | RepositionCommand | RequestMessage
)


@dataclass(frozen=True)
class CommandAck:
    """COMMAND_ACK from vehicle ``agent_id`` to ``target_id``: ``command`` (MAV_CMD) got
    ``result`` (MAV_RESULT)."""

    agent_id: int
    target_id: int
    command: int
    result: int

    def __post_init__(self) -> None:
        check_agent_id("CommandAck.agent_id", self.agent_id)
        if not 0 <= self.target_id <= 255:
            raise WireError(f"CommandAck.target_id={self.target_id}; valid: 0..255 (0 = all)")


@dataclass(frozen=True, eq=False)
class Attitude:
    """Vehicle ``agent_id``'s attitude for ground stations: ENU/FLU 3-2-1 Euler angles
    ``euler_rad`` = (phi, theta, psi) and FLU body rates ``rates_rad_s`` = (p, q, r)."""

    agent_id: int
    t_us: int
    euler_rad: NDArray[np.float64]
    rates_rad_s: NDArray[np.float64]

    def __post_init__(self) -> None:
        check_agent_id("Attitude.agent_id", self.agent_id)
        check_t_us("Attitude.t_us", self.t_us)
        _set(self, "euler_rad", frozen_array("Attitude.euler_rad", self.euler_rad, (3,)))
        _set(self, "rates_rad_s", frozen_array("Attitude.rates_rad_s", self.rates_rad_s, (3,)))
