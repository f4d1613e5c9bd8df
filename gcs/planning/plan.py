"""A scenario's plan: A* once (`plan_path`), then a leader trajectory per total time T
(`plan_for_time`), so the T* bisection never re-runs the search.

Inflation: obstacles grow by the formation's footprint radius (the largest distance of any
agent from the formation point under the waypoint Jacobians; Q(t) = R_z(θ(t)) M(t) with M
blended linearly, so ‖Q(t) r‖ = ‖M(t) r‖ never exceeds it between waypoints either) plus δ
plus the vehicle radius ε. Every agent's desired position lies in the convex hull of the
leaders', so the leaders and followers alike stay within the footprint.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from estimator.formation import N_LEADERS
from gcs.errors import PlanningError
from gcs.planning.astar import plan_grid_path
from gcs.planning.trajectory import (
    LeaderTrajectory,
    build_leader_trajectory,
    heading_q,
    identity_q,
)

if TYPE_CHECKING:
    from gcs.scenario import Scenario


def footprint_radius_m(ref_xy_m: np.ndarray, q_waypoints: np.ndarray) -> float:
    """Largest ‖Q_j r_{i,0}‖ over agents i and waypoint Jacobians Q_j (m).

    Since Q(t) = R_z(θ) M(t) with M(t) a convex blend of consecutive M_j, ‖Q(t) r‖ never
    exceeds this value.
    """
    ref = np.zeros((np.shape(ref_xy_m)[0], 3))
    ref[:, :2] = ref_xy_m
    return float(np.linalg.norm(np.asarray(q_waypoints) @ ref.T, axis=1).max())


@dataclass(frozen=True, eq=False)
class PlannedPath:
    """A* result for a scenario: grid path (k, 3), waypoints Γ (n, 3), Jacobians Q_j (n, 3, 3)."""

    waypoints_m: np.ndarray
    grid_path_m: np.ndarray
    q_waypoints: np.ndarray
    inflation_radius_m: float
    footprint_radius_m: float
    n_expanded: int

    @property
    def length_m(self) -> float:
        """Length of the formation point's polyline through the waypoints (m)."""
        return float(np.linalg.norm(np.diff(self.waypoints_m, axis=0), axis=1).sum())


@dataclass(frozen=True, eq=False)
class Plan:
    """A planned path flown in a given total time: the leaders' trajectory and its inputs."""

    waypoints_m: np.ndarray
    grid_path_m: np.ndarray
    inflation_radius_m: float
    footprint_radius_m: float
    trajectory: LeaderTrajectory

    @property
    def total_time_s(self) -> float:
        return self.trajectory.total_time_s


def _q_for(deformation: str, waypoints_m: np.ndarray) -> np.ndarray:
    if deformation == "identity":
        return identity_q(len(waypoints_m))
    if deformation == "heading":
        return heading_q(waypoints_m)
    raise PlanningError(f"unknown deformation {deformation!r}; use 'identity' or 'heading'")


# A* results keyed by scenario identity (scenarios are immutable); a handful is plenty.
_CACHE: dict[int, tuple[Scenario, PlannedPath]] = {}
_CACHE_SIZE = 8


def inflation_radius_m(scenario: Scenario) -> float:
    """How far the planner inflates every obstacle: the formation's footprint radius + δ + ε
    (rotations, identity or heading, keep norms, so the footprint is known before the path)."""
    footprint = footprint_radius_m(scenario.ref_xy_m, identity_q(1))
    return footprint + scenario.safety.delta_m + scenario.safety.vehicle_radius_m


def plan_path(scenario: Scenario) -> PlannedPath:
    """Run A* for the scenario (cached per scenario object) and prune to waypoints."""
    hit = _CACHE.get(id(scenario))
    if hit is not None and hit[0] is scenario:
        return hit[1]
    spec = scenario.planning
    footprint = footprint_radius_m(scenario.ref_xy_m, identity_q(1))
    safety = scenario.safety
    inflation = inflation_radius_m(scenario)
    note = (
        f"footprint {footprint:.2f} m + δ {safety.delta_m:g} m + "
        f"vehicle radius {safety.vehicle_radius_m:g} m"
    )
    grid = plan_grid_path(
        spec.start_m,
        spec.goal_m,
        spec.bounds_min_m,
        spec.bounds_max_m,
        spec.grid_resolution_m,
        scenario.obstacles,
        inflation,
        clearance_note=note,
    )
    q = _q_for(spec.deformation, grid.waypoints_m)
    footprint_q = footprint_radius_m(scenario.ref_xy_m, q)
    if footprint_q > footprint + 1e-9:  # a deformation that grows the formation needs more room
        raise PlanningError(
            f"deformation {spec.deformation!r} grows the footprint to {footprint_q:.2f} m, "
            f"beyond the {footprint:.2f} m the obstacles were inflated by"
        )
    for arr in (grid.waypoints_m, grid.grid_path_m, q):
        arr.setflags(write=False)
    path = PlannedPath(
        waypoints_m=grid.waypoints_m,
        grid_path_m=grid.grid_path_m,
        q_waypoints=q,
        inflation_radius_m=inflation,
        footprint_radius_m=footprint_q,
        n_expanded=grid.n_expanded,
    )
    if len(_CACHE) >= _CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[id(scenario)] = (scenario, path)
    return path


def plan_for_time(path: PlannedPath, scenario: Scenario, total_time_s: float) -> Plan:
    """The leaders' trajectory along a planned path in total time T (s); no A* involved."""
    trajectory = build_leader_trajectory(
        path.waypoints_m,
        total_time_s,
        np.asarray(scenario.ref_xy_m)[:N_LEADERS],
        path.q_waypoints,
    )
    return Plan(
        waypoints_m=path.waypoints_m,
        grid_path_m=path.grid_path_m,
        inflation_radius_m=path.inflation_radius_m,
        footprint_radius_m=path.footprint_radius_m,
        trajectory=trajectory,
    )


def make_plan(scenario: Scenario, total_time_s: float) -> Plan:
    """A* (cached) and the leader trajectory for total time T (s)."""
    return plan_for_time(plan_path(scenario), scenario, total_time_s)
