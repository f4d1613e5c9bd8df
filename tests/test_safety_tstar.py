"""Safety monitors fire on constructed violations; T* from bisection is feasible, T* − tol not."""

from __future__ import annotations

import numpy as np
import pytest
from engine_scenarios import short_scenario

from gcs.planning.plan import plan_path
from gcs.safety import (
    CERTIFICATE,
    OBSTACLE,
    ROTOR,
    SEPARATION,
    SINGULAR,
    TRACKING,
    SafetyMonitor,
    certificate_margin_m,
)
from gcs.scenario import load_scenario
from gcs.tstar import find_tstar

N = 4
HOVER_W2 = 620.6**2


def monitor() -> SafetyMonitor:
    return SafetyMonitor(
        n_agents=N, delta_m=0.5, omega_max_rad_s=750.0, vehicle_radius_m=0.2, d_min_m=2.0
    )


def block(c: int = 5):
    """A safe block of c steps: agents 3 m apart, hovering rotors, far from obstacles."""
    t = np.arange(c) * 0.01
    pos = np.zeros((c, N, 3))
    pos[:, :, 0] = 3.0 * np.arange(N)
    return dict(
        t_s=t,
        tracking_error_m=np.full((c, N), 0.1),
        rotor_speed_sq=np.full((c, N, 4), HOVER_W2),
        singular=np.zeros((c, N), dtype=bool),
        pos_m=pos,
        obstacle_clearance_m=np.full((c, N), 10.0),
        certificate_m=np.full(c, 2.0),
    )


def test_a_safe_block_raises_nothing():
    m = monitor()
    assert m.observe(**block()) is None
    assert m.first is None
    assert m.max_tracking_error_m.tolist() == [0.1] * N
    assert m.min_separation_m == pytest.approx(3.0)


@pytest.mark.parametrize(
    ("condition", "edit", "agent"),
    [
        (TRACKING, lambda b: b["tracking_error_m"].__setitem__((3, 2), 0.5), 3),
        (ROTOR, lambda b: b["rotor_speed_sq"].__setitem__((3, 1, 2), 751.0**2), 2),
        (ROTOR, lambda b: b["rotor_speed_sq"].__setitem__((3, 0, 0), -1.0), 1),
        (SINGULAR, lambda b: b["singular"].__setitem__((3, 3), True), 4),
        (SEPARATION, lambda b: b["pos_m"].__setitem__((3, 1, 0), 0.1), 1),
        (OBSTACLE, lambda b: b["obstacle_clearance_m"].__setitem__((3, 2), 0.15), 3),
        (CERTIFICATE, lambda b: b["certificate_m"].__setitem__(3, 1.39), 0),
    ],
)
def test_each_condition_fires_at_its_step_with_its_agent(condition, edit, agent):
    m = monitor()
    b = block()
    edit(b)
    assert m.observe(**b) == 3
    v = m.first
    assert v is not None and v.condition == condition
    assert v.agent_id == agent
    assert v.t_s == pytest.approx(0.03)
    assert m.counts[condition] == 1


def test_the_first_violation_is_kept_across_blocks():
    m = monitor()
    b1 = block()
    b1["tracking_error_m"][4, 0] = 0.7
    b2 = block()
    b2["rotor_speed_sq"][0, 1, 1] = 800.0**2
    m.observe(**b1)
    m.observe(**b2)
    assert m.first.condition == TRACKING and m.first.agent_id == 1
    assert m.counts[ROTOR] == 1


def test_certificate_is_the_smallest_singular_value_of_the_planar_part():
    q = np.diag([2.0, 0.5, 7.0])  # z scale does not act on the planar formation
    assert certificate_margin_m(q, 3.0) == pytest.approx(1.5)


@pytest.mark.slow
def test_tstar_is_feasible_and_tstar_minus_tolerance_is_not():
    sc = short_scenario()
    path = plan_path(sc)
    res = find_tstar(sc, path, t_min_s=1.0, t_max_s=64.0, tolerance_s=0.25, noise_free=True)
    assert res.t_star_s is not None
    feasible = {c.total_time_s: c.feasible for c in res.candidates}
    assert feasible[res.t_star_s]
    assert res.below_tolerance_infeasible is True
    assert not feasible[res.t_star_s - 0.25]
    assert res.binding_condition is not None
    # every candidate flew with the same seed: an infeasible one stopped at its violation
    for c in res.candidates:
        assert c.feasible == (c.first_violation is None)


def test_no_feasible_t_in_range_is_a_result_with_its_reason():
    sc = short_scenario()
    res = find_tstar(sc, plan_path(sc), t_min_s=0.5, t_max_s=1.0, tolerance_s=0.1)
    assert res.t_star_s is None
    assert "no feasible T" in res.reason and res.binding_condition is not None


def test_a_run_stopped_at_its_first_violation_counts_the_steps_up_to_it():
    """#23 item 14: a T* candidate's steps_run was the end of the compiled block the
    violation was found in (250 steps for a violation at t = 0.39 s)."""
    from gcs.engine import run_mission
    from gcs.planning.plan import plan_for_time

    sc = load_scenario(None)
    traj = plan_for_time(plan_path(sc), sc, 25.0).trajectory  # too fast: rotor speed early
    stopped = run_mission(sc, traj, stop_on_violation=True)
    fv = stopped.first_violation
    k = round(fv.t_s / sc.dt_s)
    assert 0 < k < 249 and stopped.steps_run == k + 1  # inside the first block, not its end
    assert len(stopped.series.t_s) == k + 1
    # judged on exactly those steps: the run flown on, seen up to the same step, agrees
    whole = run_mission(sc, traj)
    assert whole.first_violation.t_s == fv.t_s
    np.testing.assert_array_equal(
        stopped.series.tracking_error_m, whole.series.tracking_error_m[: k + 1]
    )
    np.testing.assert_array_equal(
        stopped.safety["max_tracking_error_m"], whole.series.tracking_error_m[: k + 1].max(axis=0)
    )


def test_the_tail_after_t_changes_tstar_when_the_last_segment_is_short():
    """#21 item 1: the conditions hold for all t >= t0; a segment's peak tracking error can
    come after it ends. With the goal 13 m past the last turn, T* checked only on [0, T] is
    50 s, and at 50 s a follower leaves δ after arriving."""
    import dataclasses

    from gcs.engine import run_mission
    from gcs.planning.plan import plan_for_time
    from gcs.scenario import default_scenario_text, parse_scenario

    text = default_scenario_text().replace(
        "goal_m = [165.0, 40.0, 10.0]", "goal_m = [150.0, 32.0, 10.0]"
    )
    sc = parse_scenario(text, "short-last-segment")
    path = plan_path(sc)
    last = np.linalg.norm(path.waypoints_m[-1] - path.waypoints_m[-2])
    assert last < 15.0
    assert sc.safety.settle_s == pytest.approx(5.13)  # 5 time constants of the slowest mode
    no_tail = dataclasses.replace(sc, safety=dataclasses.replace(sc.safety, settle_s=0.0))
    t_no_tail = find_tstar(no_tail, path).t_star_s
    t_star = find_tstar(sc, path).t_star_s
    assert t_star > t_no_tail
    traj = plan_for_time(path, sc, t_no_tail).trajectory
    assert run_mission(no_tail, traj, record=False).feasible
    flown = run_mission(sc, traj, record=False)  # the same T, flown on for the tail
    v = flown.first_violation
    assert not flown.feasible and v.condition == "tracking_error" and v.t_s > t_no_tail
    tail = flown.safety["tail"]
    assert tail["from_s"] == t_no_tail and max(tail["max_tracking_error_m"]) >= sc.safety.delta_m
    assert flown.n_steps == round((t_no_tail + sc.safety.settle_s) / sc.dt_s) + 1
