"""One task of a campaign: its scenario, flown on the in-process engine, as one result row.

A task is a pure function of (campaign, task): the same row wherever it runs (a local worker
process, a Dask worker), except its wall time."""

from __future__ import annotations

import dataclasses
import time

from gcs.command import user_errors
from gcs.scenario import Scenario, parse_scenario
from gcs.sweep.spec import OVERRIDES, Campaign, Task

#: the columns after the grid's keys, in order
RESULT_FIELDS = (
    "seed_index",
    "seed",
    "total_time_flown_s",
    "tstar_searched",
    "feasible",
    "first_violation",
    "max_tracking_error_m",
    "max_rotor_speed_rad_s",
    "min_separation_m",
    "min_obstacle_clearance_m",
    "min_certificate_m",
    "max_estimation_error_m",
    "rms_estimation_error_m",
    "error",
    "wall_s",
)


def task_scenario(campaign: Campaign, task: Task) -> Scenario:
    """The task's scenario: the base (or a generated one, for `agents`) with its seed and every
    override of its grid point applied."""
    point = dict(task.point)
    if "agents" in point:
        from gcs.scenario_generate import generate_scenario_text

        n = point["agents"]
        sc = parse_scenario(generate_scenario_text(n), f"<generated, {n} agents>")
    else:
        sc = parse_scenario(campaign.scenario_text, campaign.scenario_source)
    sc = dataclasses.replace(sc, seed=task.seed)
    for key, value in task.point:
        apply = OVERRIDES[key].apply
        if apply is not None:
            sc = apply(sc, value)
    return sc


def run_task(campaign: Campaign, task: Task) -> dict:
    """Fly one task; its row (`RESULT_FIELDS` after the grid's keys). A task whose scenario
    cannot be planned or flown gives a row with its `error`, not an exception: it is a
    result of the campaign."""
    from gcs.engine import run_mission
    from gcs.mission import plan_mission
    from gcs.planning.plan import plan_for_time

    wall0 = time.perf_counter()
    point = dict(task.point)
    row = {"task": task.key, **point, "seed_index": task.seed_index, "seed": task.seed}
    given = point.get("total_time_s")
    row |= {"total_time_flown_s": given, "tstar_searched": given is None, "feasible": False}
    try:
        sc = task_scenario(campaign, task)
        plan = plan_mission(sc, given)
        if plan.total_time_s is None:
            row["error"] = f"no feasible T: {plan.tstar.reason}"
        else:
            traj = plan_for_time(plan.path, sc, plan.total_time_s).trajectory
            run = run_mission(sc, traj, record=False)
            s = run.safety
            v = run.first_violation
            row |= {
                "tstar_searched": plan.tstar is not None,  # a scenario's own T is flown
                "total_time_flown_s": plan.total_time_s,
                "feasible": run.feasible,
                "first_violation": "" if v is None else v.condition,
                "max_tracking_error_m": max(s["max_tracking_error_m"]),
                "max_rotor_speed_rad_s": max(s["max_rotor_speed_rad_s"]),
                "min_separation_m": s["min_separation_m"],
                "min_obstacle_clearance_m": s["min_obstacle_clearance_m"],
                "min_certificate_m": s["min_certificate_m"],
                "max_estimation_error_m": max(run.max_estimation_error_m),
                "rms_estimation_error_m": sum(run.rms_estimation_error_m)
                / len(run.rms_estimation_error_m),
            }
    except user_errors() as exc:  # the scenario's, planner's, filter's or vehicle's refusal
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.perf_counter() - wall0
    return row
