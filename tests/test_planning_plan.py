"""The default scenario's plan: A* turns, keeps the inflated clearance, runs once per scenario."""

import dataclasses
import time

import numpy as np
import pytest

from estimator.formation import desired_positions
from gcs.errors import PlanningError
from gcs.planning.obstacles import Box, clearance_m
from gcs.planning.plan import make_plan, plan_for_time, plan_path
from gcs.scenario import load_scenario


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(None)


def _turns(waypoints_m: np.ndarray) -> int:
    legs = np.diff(waypoints_m[:, :2], axis=0)
    heading = np.arctan2(legs[:, 1], legs[:, 0])
    return int(np.sum(np.abs(np.angle(np.exp(1j * np.diff(heading)))) > np.radians(5)))


def test_default_plan_turns_and_keeps_clearance(scenario):
    path = plan_path(scenario)
    safety = scenario.safety
    expected_footprint = np.linalg.norm(scenario.ref_xy_m, axis=1).max()
    assert path.footprint_radius_m == pytest.approx(expected_footprint)
    assert path.inflation_radius_m == pytest.approx(
        expected_footprint + safety.delta_m + safety.vehicle_radius_m
    )
    assert _turns(path.waypoints_m) >= 2
    assert 100.0 <= path.length_m <= 250.0
    np.testing.assert_array_equal(path.waypoints_m[0], scenario.planning.start_m)
    np.testing.assert_array_equal(path.waypoints_m[-1], scenario.planning.goal_m)
    dense = np.vstack(
        [
            a + np.linspace(0, 1, 400)[:, None] * (b - a)
            for a, b in zip(path.waypoints_m[:-1], path.waypoints_m[1:], strict=True)
        ]
    )
    assert clearance_m(scenario.obstacles, dense).min() >= path.inflation_radius_m


def test_every_agent_keeps_clearance_along_the_trajectory(scenario):
    plan = make_plan(scenario, 300.0)
    t = np.linspace(0.0, 300.0, 3001)
    lead = plan.trajectory.leader_reference_many(t)  # (K, 3, 5, 3)
    pos = np.stack([desired_positions(scenario.formation, lk)[:, 0, :] for lk in lead])
    # Each agent's desired position stays footprint-close to d(t), so clearance ≥ δ + ε.
    d = plan.trajectory.formation_point_many(t)[:, :, 0]
    assert np.linalg.norm(pos - d[:, :, None], axis=1).max() <= plan.footprint_radius_m + 1e-9
    clear = clearance_m(scenario.obstacles, pos.transpose(0, 2, 1).reshape(-1, 3))
    assert clear.min() >= scenario.safety.delta_m + scenario.safety.vehicle_radius_m


def test_astar_runs_once_and_new_times_reuse_it(scenario):
    path = plan_path(scenario)
    assert plan_path(scenario) is path
    start = time.perf_counter()
    plans = [plan_for_time(path, scenario, t) for t in (100.0, 200.0, 400.0)]
    per_plan_s = (time.perf_counter() - start) / 3
    assert per_plan_s < 0.05  # no search: a trajectory is a few array operations
    for p, t in zip(plans, (100.0, 200.0, 400.0), strict=True):
        assert p.total_time_s == t
        np.testing.assert_array_equal(p.waypoints_m, path.waypoints_m)
        np.testing.assert_allclose(p.trajectory.segment_durations_s.sum(), t)


def test_heading_deformation_keeps_footprint_and_faces_each_leg(scenario):
    planning = dataclasses.replace(scenario.planning, deformation="heading")
    rotated = dataclasses.replace(scenario, planning=planning)
    path = plan_path(rotated)
    np.testing.assert_allclose(path.footprint_radius_m, plan_path(scenario).footprint_radius_m)
    traj = plan_for_time(path, rotated, 250.0).trajectory
    for j in range(traj.n_segments):
        q = traj.q_of_t(traj.segment_start_s[j])
        leg = np.diff(path.waypoints_m[j : j + 2], axis=0)[0]
        np.testing.assert_allclose(q[:2, 0], leg[:2] / np.linalg.norm(leg[:2]), atol=1e-12)


def test_an_impassable_obstacle_field_raises_a_planning_error(scenario):
    lo, hi = scenario.planning.bounds_min_m, scenario.planning.bounds_max_m
    barrier = Box(min_m=(50.0, lo[1] - 1, lo[2] - 1), max_m=(52.0, hi[1] + 1, 40.0), name="dam")
    blocked = dataclasses.replace(scenario, obstacles=(*scenario.obstacles, barrier))
    with pytest.raises(PlanningError, match=r"inflated by 5.70 m \(footprint 5.00 m .*no path"):
        plan_path(blocked)
