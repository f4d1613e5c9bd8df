"""Scenario files: TOML parsed once into frozen, validated, typed objects.

A scenario names everything a run needs: agents and their reference positions (relative to the
formation point, see `gcs.planning.trajectory`), the measurement graph, quadcopter parameters,
gains, Δt, noise, safety limits, obstacles, the planning problem and the T* search. Every error
names the file, the dotted key and the value, and says what would be valid; unknown keys are
rejected by name. Adding a table (e.g. [sitl]) is one `_parse_*` function reading it through
the root `TomlTable`, called from `_parse`, plus its field on `Scenario`.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from estimator.errors import EstimatorError
from estimator.formation import N_LEADERS, Formation, build_formation
from estimator.gains import OuterLoopGains
from estimator.graph import MeasurementGraph, build_graph
from estimator.kalman import FilterSettings
from estimator.network import check_euler_step, check_orders
from gcs.errors import PlanningError, ScenarioError
from gcs.limits import MAX_OBSTACLES, MAX_SCENARIO_BYTES, MAX_TOTAL_TIME_S
from gcs.membership import FAULT_KINDS, LOST_LEADER_POLICIES, MembershipSpec, PlannedFault
from gcs.planning.obstacles import Box, Cylinder, Obstacle, describe, nearest_obstacle
from mavwire.faults import FaultSpec, FaultSpecError, LinkFaultPlan
from vehicle_sim.controller import YawGains
from vehicle_sim.errors import VehicleError
from vehicle_sim.params import QuadParams

DEFORMATIONS = ("identity", "heading")
VALID_ORDERS = (0, 1, 2, 3)
# Grids larger than this take A* seconds to minutes; refuse them up front.
MAX_GRID_NODES = 2_000_000
_REQUIRED = object()

_LONGEST = " s (one day of sim time: a run keeps every step; gcs.limits)"


@dataclass(frozen=True)
class NoiseSpec:
    """Truth-side noise: sensor σ (state units: m, m/s, m/s², m/s³, the same for every
    measured order) and the acceleration disturbance σ (m/s²) held over each Δt."""

    measurement_sigma: float
    disturbance_accel_sigma_m_s2: float


@dataclass(frozen=True)
class SafetySpec:
    """Safety limits: tracking-error bound δ (m), rotor limit (rad/s), vehicle radius ε (m)."""

    delta_m: float = 0.5
    omega_max_rad_s: float = 750.0
    vehicle_radius_m: float = 0.2
    #: how long every run flies on after T, holding the goal configuration, still checked: the
    #: conditions hold for all t >= t0 and a segment's peak error can come after it ends
    settle_s: float = 0.0


@dataclass(frozen=True, eq=False)
class PlanningSpec:
    """The formation point's planning problem (world frame ENU, m).

    `deformation`: "identity" (Q = I) or "heading" (the formation turns to face each leg).
    """

    start_m: np.ndarray
    goal_m: np.ndarray
    bounds_min_m: np.ndarray
    bounds_max_m: np.ndarray
    grid_resolution_m: float
    deformation: str = "identity"


@dataclass(frozen=True)
class TStarSpec:
    """Bisection bracket and tolerance for the optimal total time T* (s)."""

    t_min_s: float
    t_max_s: float
    tolerance_s: float
    noise_free: bool = False


DEFAULT_HISTORY_MS = 200.0  # of the fusion center's re-filtered history, without [latency]


@dataclass(frozen=True)
class LatencySpec:
    """`[latency]`: every datagram between a vehicle and the fusion center, both ways, is
    delayed by one_way_ms + U(−jitter_ms, jitter_ms), drawn from the run's seed and rounded up
    to whole steps (`gcs.latency`). compensate: the fusion center filters a late measurement
    at its own step (a history of history_ms) and a vehicle carries a late setpoint and
    estimate to now (`vehicle_sim.dead_reckoning`); false flies them as they come, for
    comparison. The paper has no latency: 0 (the default) is its model."""

    one_way_ms: float = 0.0
    jitter_ms: float = 0.0
    compensate: bool = True
    #: None: DEFAULT_HISTORY_MS, or longer if the longest delay is (a shorter history would
    #: drop every late measurement); a value given must cover the longest delay
    history_ms: float | None = None

    @property
    def active(self) -> bool:
        return self.one_way_ms > 0.0 or self.jitter_ms > 0.0

    @property
    def longest_ms(self) -> float:
        return self.one_way_ms + self.jitter_ms

    def history_steps(self, dt_s: float) -> int:
        """Steps of fusion-center history: history_ms (by default at least one step more than
        the longest delay), rounded up to whole steps."""
        ms = self.history_ms
        if ms is None:
            ms = max(DEFAULT_HISTORY_MS, self.longest_ms + dt_s * 1e3)
        return max(1, math.ceil(ms * 1e-3 / dt_s - 1e-9))

    def fusion_history_steps(self, dt_s: float, realtime: bool = False) -> int:
        """The history a fusion center keeps: with compensation, for a run whose links are
        delayed by this table or by a real clock; else none (one rule for the engine, the
        SITL and the replay)."""
        late = realtime or self.active
        return self.history_steps(dt_s) if late and self.compensate else 0

    def describe(self) -> str:
        if not self.active:
            return "none"
        way = "compensated" if self.compensate else "not compensated"
        return f"{self.one_way_ms:g} ± {self.jitter_ms:g} ms one way, {way}"


@dataclass(frozen=True)
class SitlSpec:
    """SITL-only settings: the link faults of every radio link (`[sitl.link_faults]`)."""

    link_faults: LinkFaultPlan = LinkFaultPlan()


@dataclass(frozen=True, eq=False)
class Scenario:
    """A parsed, validated scenario. Agent order is id order (index i = id − 1, 0..2 leaders)."""

    source: str
    text: str
    seed: int
    dt_s: float
    total_time_s: float | None
    agent_ids: tuple[int, ...]
    ref_xy_m: np.ndarray
    formation: Formation
    graph: MeasurementGraph
    quad: QuadParams
    gains: OuterLoopGains
    yaw_gains: YawGains
    snap_feedforward: bool
    measured_orders: tuple[int, ...]
    filter: FilterSettings
    noise: NoiseSpec
    safety: SafetySpec
    planning: PlanningSpec
    obstacles: tuple[Obstacle, ...]
    tstar: TStarSpec
    sitl: SitlSpec = SitlSpec()
    latency: LatencySpec = LatencySpec()
    membership: MembershipSpec = MembershipSpec()
    faults: tuple[PlannedFault, ...] = ()

    @property
    def n_agents(self) -> int:
        return len(self.agent_ids)


# --------------------------------------------------------------------------------------------
# A table reader that tracks the dotted key, checks types, and rejects unknown keys.


def _show(value: object) -> str:
    return repr(value) if not isinstance(value, dict) else "{…}"


class TomlTable:
    """A TOML table being read: typed getters that name the dotted key and the file in every
    error, and a record of the keys used, so that an unknown key is refused. The scenario
    parser and the swarm manifest (`gcs.sitl.manifest`) both read through it."""

    def __init__(self, data: dict[str, Any], key: str, source: str) -> None:
        self.data, self.key, self.source = data, key, source
        self._used: set[str] = set()

    def dotted(self, name: str) -> str:
        return f"{self.key}.{name}" if self.key else name

    def error(self, name: str, value: object, valid: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {self.dotted(name)} = {_show(value)}: {valid}")

    def has(self, name: str) -> bool:
        return name in self.data

    def get(self, name: str, default: object = _REQUIRED) -> Any:
        self._used.add(name)
        if name in self.data:
            return self.data[name]
        if default is _REQUIRED:
            where = f"[{self.key}]" if self.key else "the top level"
            raise ScenarioError(f"{self.source}: missing key {self.dotted(name)} in {where}")
        return default

    def number(
        self,
        name: str,
        default: object = _REQUIRED,
        *,
        low: float | None = None,
        low_open: bool = True,
        high: float | None = None,
        why_high: str = "",
    ) -> float:
        """A finite real number; with `low`, it must exceed it (or reach it if not low_open);
        with `high`, it must not exceed it (``why_high`` says why, in the message)."""
        value = self.get(name, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(name, value, "must be a number")
        if not math.isfinite(value):
            raise self.error(name, value, "must be finite")
        if low is not None and (value <= low if low_open else value < low):
            raise self.error(name, value, f"must be {'>' if low_open else '>='} {low:g}")
        if high is not None and value > high:
            raise self.error(name, value, f"must be <= {high:g}{why_high}")
        return float(value)

    def integer(self, name: str, default: object = _REQUIRED, *, low: int | None = None) -> int:
        value = self.get(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, value, "must be an integer")
        if low is not None and value < low:
            raise self.error(name, value, f"must be an integer >= {low}")
        return int(value)

    def boolean(self, name: str, default: object = _REQUIRED) -> bool:
        value = self.get(name, default)
        if not isinstance(value, bool):
            raise self.error(name, value, "must be true or false")
        return value

    def choice(self, name: str, choices: tuple[str, ...], default: object = _REQUIRED) -> str:
        value = self.get(name, default)
        if value not in choices:
            raise self.error(name, value, f"must be one of {', '.join(map(repr, choices))}")
        return str(value)

    def string(self, name: str, default: object = _REQUIRED) -> str:
        value = self.get(name, default)
        if not isinstance(value, str):
            raise self.error(name, value, "must be a string")
        return value

    def vector(self, name: str, length: int, default: object = _REQUIRED) -> np.ndarray:
        value = self.get(name, default)
        ok = isinstance(value, list) and len(value) == length
        ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        if not ok:
            raise self.error(name, value, f"must be a list of {length} numbers")
        arr = np.array(value, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise self.error(name, value, "must be finite")
        arr.setflags(write=False)
        return arr

    def table(self, name: str, required: bool = False) -> TomlTable:
        value = self.get(name, _REQUIRED if required else {})
        if not isinstance(value, dict):
            raise self.error(name, value, "must be a table")
        return TomlTable(value, self.dotted(name), self.source)

    def tables(self, name: str, required: bool = False) -> list[TomlTable]:
        value = self.get(name, _REQUIRED if required else [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(name, value, f"must be an array of tables, written [[{name}]]")
        return [TomlTable(v, f"{self.dotted(name)}[{k}]", self.source) for k, v in enumerate(value)]

    def finish(self) -> None:
        """Reject every key that no parser read, naming it and the valid keys."""
        unknown = [k for k in self.data if k not in self._used]
        if unknown:
            where = f"[{self.key}]" if self.key else "the top level"
            valid = ", ".join(sorted(self._used)) or "none"
            raise ScenarioError(
                f"{self.source}: unknown key {self.dotted(unknown[0])!r} in {where}; "
                f"valid keys there: {valid}"
            )


def _build(source: str, key: str, make: Callable[[], Any]) -> Any:
    """Construct another package's object, turning its validation error into a ScenarioError
    that names the file and the key(s) the object was built from."""
    try:
        return make()
    except (EstimatorError, VehicleError, PlanningError) as exc:
        raise ScenarioError(f"{source}: {key}: {exc}") from None


# --------------------------------------------------------------------------------------------
# Tables.


@dataclass(frozen=True)
class _Agents:
    ids: tuple[int, ...]
    ref_xy_m: np.ndarray


def _parse_agents(root: TomlTable) -> _Agents:
    rows = root.tables("agents", required=True)
    if len(rows) < N_LEADERS:
        raise root.error("agents", f"{len(rows)} agents", "needs at least the 3 leaders")
    by_id: dict[int, np.ndarray] = {}
    for row in rows:
        agent_id = row.integer("id", low=1)
        if agent_id in by_id:
            raise row.error("id", agent_id, "is used by another agent; ids must be unique")
        role = row.choice("role", ("leader", "follower"))
        expected = "leader" if agent_id <= N_LEADERS else "follower"
        if role != expected:
            raise row.error("role", role, f"agent {agent_id} must be a {expected} (ids 1-3 lead)")
        by_id[agent_id] = row.vector("ref_xy_m", 2)
        row.finish()
    ids = tuple(sorted(by_id))
    if ids != tuple(range(1, len(ids) + 1)):
        missing = sorted(set(range(1, len(ids) + 1)) - set(ids))
        raise root.error("agents", list(ids), f"ids must be 1..{len(ids)}; missing {missing}")
    ref = np.array([by_id[i] for i in ids])
    ref.setflags(write=False)
    return _Agents(ids=ids, ref_xy_m=ref)


def _parse_graph(root: TomlTable, agents: _Agents) -> MeasurementGraph:
    t = root.table("graph")
    n_nb = t.integer("n_neighbours", 3, low=1)
    raw = t.get("in_neighbours", "proximity")
    in_neighbours: dict[int, list[int]] | None
    if raw == "proximity":
        in_neighbours = None
    elif isinstance(raw, dict):
        sets = TomlTable(raw, t.dotted("in_neighbours"), t.source)
        in_neighbours = {}
        for key in raw:
            members = sets.get(key)
            if not key.isdigit() or not N_LEADERS < int(key) <= len(agents.ids):
                raise sets.error(key, members, f"key must be a follower id 4..{len(agents.ids)}")
            ok = isinstance(members, list) and all(
                isinstance(j, int) and not isinstance(j, bool) for j in members
            )
            if not ok or not all(1 <= j <= len(agents.ids) for j in members):
                raise sets.error(
                    key, members, f"must be a list of agent ids from 1..{len(agents.ids)}"
                )
            in_neighbours[int(key) - 1] = [j - 1 for j in members]
        if t.has("n_neighbours"):
            raise t.error(
                "n_neighbours",
                t.data["n_neighbours"],
                'applies only to in_neighbours = "proximity"',
            )
    else:
        raise t.error("in_neighbours", raw, '"proximity" or a table follower id = [agent ids]')
    t.finish()
    return _build(t.source, "graph", lambda: build_graph(agents.ref_xy_m, in_neighbours, n_nb))


def _parse_quad(root: TomlTable) -> QuadParams:
    t = root.table("quad")
    names = [f.name for f in fields(QuadParams) if f.init]
    values = {k: t.number(k, low=0.0) for k in names if t.has(k)}
    t.finish()
    quad = _build(t.source, "quad", lambda: QuadParams(**values))
    hover = quad.hover_rotor_speed_rad_s
    if not (math.isfinite(hover) and math.isfinite(quad.hover_thrust_n) and hover > 0):
        raise ScenarioError(
            f"{t.source}: quad: {_hover_inputs(quad)} give a hover rotor speed "
            f"√(m·g / 4b) = {hover:g} rad/s, not a finite speed; a quadcopter's values are "
            "of the order of the paper's Table I (the defaults, docs/scenario.md)"
        )
    return quad


def _hover_inputs(quad: QuadParams) -> str:
    """The [quad] values the hover rotor speed follows from, as the file names them."""
    return (
        f"mass_kg = {quad.mass_kg:g}, gravity_m_s2 = {quad.gravity_m_s2:g}, "
        f"thrust_coeff_n_s2 = {quad.thrust_coeff_n_s2:g}"
    )


def _parse_control(root: TomlTable) -> tuple[OuterLoopGains, YawGains, bool]:
    t = root.table("control")
    outer_names = ("k1_jerk", "k2_acc", "k3_vel", "k4_pos")
    outer = {k: t.number(k, low=0.0) for k in outer_names if t.has(k)}
    yaw = {k: t.number(k, low=0.0) for k in ("k_psi1_rate", "k_psi2_angle") if t.has(k)}
    snap_ff = t.boolean("snap_feedforward", False)
    t.finish()
    gains = _build(t.source, "control.k1_jerk..k4_pos", lambda: OuterLoopGains(**outer))
    yaw_gains = _build(t.source, "control.k_psi1_rate, k_psi2_angle", lambda: YawGains(**yaw))
    return gains, yaw_gains, snap_ff


def _parse_sensing(root: TomlTable) -> tuple[tuple[int, ...], NoiseSpec]:
    t = root.table("sensing")
    orders = t.get("measured_orders", list(VALID_ORDERS))
    ok = isinstance(orders, list) and len(orders) > 0
    ok = ok and all(isinstance(o, int) and not isinstance(o, bool) for o in orders)
    if not ok or any(o not in VALID_ORDERS for o in orders) or orders != sorted(set(orders)):
        raise t.error(
            "measured_orders",
            orders,
            "must be a non-empty sorted list of distinct orders from [0, 1, 2, 3] "
            "(0 position … 3 jerk), e.g. [0, 1, 2, 3], [0] or [0, 1]",
        )
    _build(t.source, f"sensing.measured_orders = {orders}", lambda: check_orders(orders))
    noise = NoiseSpec(
        measurement_sigma=t.number("measurement_sigma", 0.1, low=0.0, low_open=False),
        disturbance_accel_sigma_m_s2=t.number(
            "disturbance_accel_sigma_m_s2", 0.1, low=0.0, low_open=False
        ),
    )
    t.finish()
    return tuple(orders), noise


def _parse_filter(root: TomlTable) -> FilterSettings:
    t = root.table("filter")
    kw: dict[str, Any] = {}
    for name in ("form", "discretisation"):
        if t.has(name):
            kw[name] = t.string(name)
    if t.has("joseph"):
        kw["joseph"] = t.boolean("joseph")
    for name in ("process_sigma", "measurement_sigma", "initial_sigma"):
        if t.has(name):
            kw[name] = t.number(name, low=0.0)
    if t.has("freeze_rtol"):
        kw["freeze_rtol"] = t.number("freeze_rtol", low=0.0, low_open=False)
    t.finish()
    return _build(t.source, "filter", lambda: FilterSettings(**kw))


SETTLE_TIME_CONSTANTS = 5.0  # the default tail: this many of the slowest mode's time constants


def default_settle_s(gains: OuterLoopGains, dt_s: float) -> float:
    """The default `[safety] settle_s`: `SETTLE_TIME_CONSTANTS` time constants of the slowest
    mode of the tracking-error model (eq. 10), in whole steps. That model is block-triangular
    (followers depend on the leaders through H, never the reverse), so its modes are the outer
    loop's: the roots of s⁴ + K1 s³ + K2 s² + K3 s + K4 (the default gains: slowest pole
    −0.975 s⁻¹, 5.13 s), whatever N. Noise keeps the error from settling to zero, so the tail
    is this fixed length (docs/paper-choices.md)."""
    roots = np.roots([1.0, gains.k1_jerk, gains.k2_acc, gains.k3_vel, gains.k4_pos])
    slowest = float(np.min(-roots.real))
    steps = math.ceil(SETTLE_TIME_CONSTANTS / slowest / dt_s - 1e-9)
    return steps * dt_s


def _parse_safety(root: TomlTable, quad: QuadParams, gains: OuterLoopGains,
                  dt_s: float) -> SafetySpec:  # fmt: skip
    t = root.table("safety")
    settle = (
        t.number("settle_s", low=0.0, low_open=False, high=MAX_TOTAL_TIME_S, why_high=_LONGEST)
        if t.has("settle_s")
        else default_settle_s(gains, dt_s)
    )
    spec = SafetySpec(
        delta_m=t.number("delta_m", 0.5, low=0.0),
        omega_max_rad_s=t.number("omega_max_rad_s", 750.0, low=0.0),
        vehicle_radius_m=t.number("vehicle_radius_m", 0.2, low=0.0, low_open=False),
        settle_s=settle,
    )
    hover = quad.hover_rotor_speed_rad_s
    if spec.omega_max_rad_s <= hover:
        raise t.error(
            "omega_max_rad_s",
            spec.omega_max_rad_s,
            f"must exceed the hover rotor speed {hover:.1f} rad/s that [quad] "
            f"({_hover_inputs(quad)}) needs, or no quadcopter can even hover",
        )
    t.finish()
    return spec


def _check_min_distance(root: TomlTable, agents: _Agents, safety: SafetySpec) -> None:
    """d_min > 2(δ + ε): the reference configuration certifies no collision under Q = I."""
    ref = agents.ref_xy_m
    dist = np.linalg.norm(ref[:, None, :] - ref[None, :, :], axis=2)
    np.fill_diagonal(dist, np.inf)
    i, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
    need = 2.0 * (safety.delta_m + safety.vehicle_radius_m)
    if dist[i, j] <= need:
        a, b = sorted((int(i), int(j)))
        raise ScenarioError(
            f"{root.source}: agents.ref_xy_m: agents {a + 1} at {ref[a].tolist()} and "
            f"{b + 1} at {ref[b].tolist()} are {dist[i, j]:.3f} m apart; the minimum "
            f"reference distance d_min must exceed 2(δ + ε) = {need:.3f} m "
            "(safety.delta_m, safety.vehicle_radius_m) so no two vehicles can touch"
        )


def _parse_obstacles(root: TomlTable) -> tuple[Obstacle, ...]:
    out: list[Obstacle] = []
    rows = root.tables("obstacles")
    if len(rows) > MAX_OBSTACLES:
        raise root.error(
            "obstacles", f"{len(rows)} obstacles", f"at most {MAX_OBSTACLES} (gcs/limits.py)"
        )
    for t in rows:
        kind = t.choice("kind", ("box", "cylinder"))
        name = t.string("name", "")
        if kind == "box":
            lo, hi = t.vector("min_m", 3), t.vector("max_m", 3)
            if np.any(hi <= lo):
                raise t.error("max_m", hi.tolist(), f"must exceed min_m = {lo.tolist()} per axis")
            out.append(Box(min_m=tuple(lo.tolist()), max_m=tuple(hi.tolist()), name=name))
        else:
            center = t.vector("center_xy_m", 2)
            radius = t.number("radius_m", low=0.0)
            z_lo, z_hi = t.number("z_min_m"), t.number("z_max_m")
            if z_hi <= z_lo:
                raise t.error("z_max_m", z_hi, f"must exceed z_min_m = {z_lo}")
            out.append(
                Cylinder(
                    center_xy_m=(float(center[0]), float(center[1])),
                    radius_m=radius,
                    z_min_m=z_lo,
                    z_max_m=z_hi,
                    name=name,
                )
            )
        t.finish()
    return tuple(out)


def _parse_planning(root: TomlTable, obstacles: tuple[Obstacle, ...]) -> PlanningSpec:
    t = root.table("planning", required=True)
    lo, hi = t.vector("bounds_min_m", 3), t.vector("bounds_max_m", 3)
    if np.any(hi <= lo):
        raise t.error("bounds_max_m", hi.tolist(), f"must exceed bounds_min_m = {lo.tolist()}")
    spec = PlanningSpec(
        start_m=t.vector("start_m", 3),
        goal_m=t.vector("goal_m", 3),
        bounds_min_m=lo,
        bounds_max_m=hi,
        grid_resolution_m=t.number("grid_resolution_m", low=0.0),
        deformation=t.choice("deformation", DEFORMATIONS, "identity"),
    )
    for name in ("start_m", "goal_m"):
        p = getattr(spec, name)
        if np.any(p < lo) or np.any(p > hi):
            raise t.error(
                name, p.tolist(), f"must lie inside the bounds {lo.tolist()}..{hi.tolist()}"
            )
        if obstacles:
            k, dist = nearest_obstacle(obstacles, p)
            if dist <= 0.0:
                raise t.error(
                    name, p.tolist(), f"lies inside {describe(obstacles, k)}; move it to free space"
                )
    if np.linalg.norm(spec.goal_m - spec.start_m) == 0.0:
        raise t.error("goal_m", spec.goal_m.tolist(), "must differ from start_m")
    planar = spec.start_m[2] == spec.goal_m[2]
    extent = (hi - lo)[: 2 if planar else 3]
    with np.errstate(over="ignore"):  # absurd bounds: inf nodes, refused just below
        nodes = float(np.prod(np.floor(extent / spec.grid_resolution_m) + 1))
    if nodes > MAX_GRID_NODES:
        raise t.error(
            "grid_resolution_m",
            spec.grid_resolution_m,
            f"gives {nodes:.3g} grid nodes over the bounds; use a coarser resolution "
            f"(at most {MAX_GRID_NODES:.0e} nodes)",
        )
    t.finish()
    return spec


def _parse_tstar(root: TomlTable) -> TStarSpec:
    t = root.table("tstar")
    t_min = t.number("t_min_s", 10.0, low=0.0)
    t_max = t.number("t_max_s", 2000.0, low=0.0, high=MAX_TOTAL_TIME_S, why_high=_LONGEST)
    if t_max <= t_min:
        raise t.error("t_max_s", t_max, f"must exceed t_min_s = {t_min}")
    spec = TStarSpec(
        t_min_s=t_min,
        t_max_s=t_max,
        tolerance_s=t.number("tolerance_s", 1.0, low=0.0),
        noise_free=t.boolean("noise_free", False),
    )
    t.finish()
    return spec


def _parse_sitl(root: TomlTable, agents: _Agents) -> SitlSpec:
    """`[sitl.link_faults]`: fault keys for every link, and `[sitl.link_faults.uplink.<id>]`
    tables for one vehicle's uplink (keys there replace the shared ones)."""
    t = root.table("sitl")
    lf = t.table("link_faults")
    shared = {k: lf.get(k) for k in list(lf.data) if k != "uplink"}
    where = f"{root.source}: {lf.key}"
    try:
        base = FaultSpec.from_mapping(shared, where=where)
    except FaultSpecError as exc:
        raise ScenarioError(str(exc)) from None
    up = lf.table("uplink")
    uplinks = []
    for key in list(up.data):
        sub = up.table(key)
        if not key.isdigit() or int(key) not in agents.ids:
            raise up.error(key, sub.data, f"must be an agent id, one of {list(agents.ids)}")
        try:
            spec = FaultSpec.from_mapping({**shared, **sub.data}, where=f"{root.source}: {sub.key}")
        except FaultSpecError as exc:
            raise ScenarioError(str(exc)) from None
        uplinks.append((int(key), spec))
    t.finish()
    return SitlSpec(LinkFaultPlan(base, tuple(sorted(uplinks))))


#: the largest one-way latency and jitter a scenario may ask for, ms: a vehicle carries a late
#: setpoint forward by its derivatives, which is meaningful for fractions of a second only
MAX_LATENCY_MS = 1000.0


def _parse_latency(root: TomlTable) -> LatencySpec:
    t = root.table("latency")
    high = dict(low=0.0, low_open=False, high=MAX_LATENCY_MS, why_high=" ms (gcs.scenario)")
    spec = LatencySpec(
        one_way_ms=t.number("one_way_ms", 0.0, **high),
        jitter_ms=t.number("jitter_ms", 0.0, **high),
        compensate=t.boolean("compensate", True),
        history_ms=t.number("history_ms", low=0.0, high=10 * MAX_LATENCY_MS)
        if t.has("history_ms")
        else None,
    )
    t.finish()
    if spec.history_ms is not None and spec.compensate and spec.history_ms < spec.longest_ms:
        raise t.error(
            "history_ms",
            spec.history_ms,
            f"must cover the longest delay, one_way_ms + jitter_ms = {spec.longest_ms:g} ms "
            "(a measurement older than the history is dropped); leave it out for the default",
        )
    return spec


def _parse_membership(root: TomlTable) -> MembershipSpec:
    t = root.table("membership")
    spec = MembershipSpec(
        loss_timeout_steps=t.integer(
            "loss_timeout_steps", MembershipSpec.loss_timeout_steps, low=1
        ),  # fmt: skip
        reselect=t.boolean("reselect", True),
        lost_leader=t.choice("lost_leader", LOST_LEADER_POLICIES, "hold"),
        hold_stop_s=t.number(
            "hold_stop_s",
            MembershipSpec.hold_stop_s,
            low=0.0,
            high=MAX_TOTAL_TIME_S,
            why_high=_LONGEST,
        ),  # fmt: skip
    )
    t.finish()
    return spec


def _parse_faults(root: TomlTable, agents: _Agents, dt_s: float) -> tuple[PlannedFault, ...]:
    out: list[PlannedFault] = []
    for t in root.tables("faults"):
        kind = t.choice("kind", FAULT_KINDS)
        agent = t.integer("agent", low=1)
        if agent not in agents.ids:
            raise t.error("agent", agent, f"must be an agent id, one of 1..{len(agents.ids)}")
        t_s = t.number("t_s", low=0.0, high=MAX_TOTAL_TIME_S, why_high=_LONGEST)
        if round(t_s / dt_s) < 1:
            raise t.error("t_s", t_s, f"must be at least one step, dt_s = {dt_s:g} s (the "
                          "vehicles fly step 0 on the plan's start)")  # fmt: skip
        duration = None
        if kind == "link_cut":
            duration = t.number("duration_s", low=0.0, high=MAX_TOTAL_TIME_S, why_high=_LONGEST)
        elif t.has("duration_s"):
            why = 'applies to kind = "link_cut" only (a lost process stays lost)'
            raise t.error("duration_s", t.data["duration_s"], why)
        t.finish()
        fault = PlannedFault(kind, agent, t_s, duration)
        k0, k1 = fault.steps(dt_s)
        for other in out:
            if other.agent_id != agent:
                continue
            o0, o1 = other.steps(dt_s)
            ends = (o1 is None and k0 >= o0) or (k1 is None and o0 >= k0)
            if ends or (o1 is not None and k1 is not None and k0 < o1 and o0 < k1):
                why = (f"overlaps the fault before it on agent {agent} ({other.describe()}); "
                       "give each agent faults that do not meet")  # fmt: skip
                raise t.error("t_s", t_s, why)
        out.append(fault)
    return tuple(sorted(out, key=lambda f: (f.t_s, f.agent_id)))


def with_latency(sc: Scenario, spec: LatencySpec) -> Scenario:
    """The scenario with `[latency]` set to spec (the command-line flags): its text gets the
    table, so that a log records what was flown. A scenario that has its own [latency] table
    is edited there, not overridden."""
    if "latency" in tomllib.loads(sc.text):
        raise ScenarioError(
            f"{sc.source}: has its own [latency] table; edit it there, or drop the "
            "--latency-ms / --jitter-ms / --no-latency-compensation flags"
        )
    table = (
        f"\n\n[latency]  # from the command line\none_way_ms = {spec.one_way_ms!r}\n"
        f"jitter_ms = {spec.jitter_ms!r}\ncompensate = {str(spec.compensate).lower()}\n"
        + ("" if spec.history_ms is None else f"history_ms = {spec.history_ms!r}\n")
    )
    return parse_scenario(sc.text.rstrip("\n") + table, sc.source)


def _parse(root: TomlTable, text: str) -> Scenario:
    seed = root.integer("seed", low=0)
    dt_s = root.number("dt_s", low=0.0)
    total = (
        root.number("total_time_s", low=0.0, high=MAX_TOTAL_TIME_S, why_high=_LONGEST)
        if root.has("total_time_s")
        else None
    )
    agents = _parse_agents(root)
    formation = _build(root.source, "agents.ref_xy_m", lambda: build_formation(agents.ref_xy_m))
    graph = _parse_graph(root, agents)
    quad = _parse_quad(root)
    gains, yaw_gains, snap_ff = _parse_control(root)
    orders, noise = _parse_sensing(root)
    filt = _parse_filter(root)
    if filt.discretisation == "euler":
        key = f"dt_s = {dt_s} with filter.discretisation = 'euler'"
        _build(root.source, key, lambda: check_euler_step(gains, dt_s))
    safety = _parse_safety(root, quad, gains, dt_s)
    _check_min_distance(root, agents, safety)
    obstacles = _parse_obstacles(root)
    planning = _parse_planning(root, obstacles)
    tstar = _parse_tstar(root)
    for key, t_s in (("tstar.t_max_s", tstar.t_max_s), ("total_time_s", total)):
        if t_s is not None and t_s + safety.settle_s > MAX_TOTAL_TIME_S:
            raise ScenarioError(
                f"{root.source}: {key} = {t_s:g} s with safety.settle_s = {safety.settle_s:g} s "
                f"after it: must be at most {MAX_TOTAL_TIME_S:g} s together{_LONGEST}"
            )
    sitl = _parse_sitl(root, agents)
    latency = _parse_latency(root)
    membership = _parse_membership(root)
    faults = _parse_faults(root, agents, dt_s)
    if faults and latency.active:
        raise ScenarioError(
            f"{root.source}: [[faults]] with [latency] is not modelled (a cut vehicle's carried "
            "answers and the links' delays would compound); drop one of them"
        )
    root.finish()  # every table above was read through root, so any other key is unknown
    return Scenario(
        source=root.source,
        text=text,
        seed=seed,
        dt_s=dt_s,
        total_time_s=total,
        agent_ids=agents.ids,
        ref_xy_m=agents.ref_xy_m,
        formation=formation,
        graph=graph,
        quad=quad,
        gains=gains,
        yaw_gains=yaw_gains,
        snap_feedforward=snap_ff,
        measured_orders=orders,
        filter=filt,
        noise=noise,
        safety=safety,
        planning=planning,
        obstacles=obstacles,
        tstar=tstar,
        sitl=sitl,
        latency=latency,
        membership=membership,
        faults=faults,
    )


def parse_scenario(text: str, source: str) -> Scenario:
    """Parse and validate scenario TOML `text`; `source` names it in every error message."""
    size = len(text.encode("utf-8"))
    if size > MAX_SCENARIO_BYTES:
        raise ScenarioError(
            f"{source}: {size} bytes; a scenario file is at most {MAX_SCENARIO_BYTES} bytes "
            "(gcs/limits.py; a generated 4096-agent scenario is ~0.4 MB)"
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return _parse(TomlTable(data, "", source), text)


DEFAULT_RESOURCE = "default.toml"


def default_scenario_text() -> str:
    """The embedded default scenario, verbatim (`mqs scenario show` prints it)."""
    return resources.files("gcs.scenarios").joinpath(DEFAULT_RESOURCE).read_text("utf-8")


def load_scenario(path: str | Path | None) -> Scenario:
    """Load a scenario file, or the embedded default when `path` is None."""
    if path is None:
        return parse_scenario(default_scenario_text(), f"<embedded {DEFAULT_RESOURCE}>")
    p = Path(path)
    try:
        if p.is_file() and p.stat().st_size > MAX_SCENARIO_BYTES:  # before reading it all
            raise ScenarioError(
                f"{p}: {p.stat().st_size} bytes; a scenario file is at most "
                f"{MAX_SCENARIO_BYTES} bytes (gcs/limits.py)"
            )
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read the scenario file: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{p}: is not UTF-8 text: {exc.reason}") from None
    return parse_scenario(text, str(p))
