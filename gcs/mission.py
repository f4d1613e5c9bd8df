"""A mission's plan as one library call: A* path, then T* (unless T is given).

`mqs plan` and `mqs run` are thin layers over `plan_mission`, then `gcs.engine.run_mission`
(in-process) or `gcs.sitl.launcher.launch_sitl` (multi-process).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from gcs.engine import RunResult
from gcs.errors import PlanningError
from gcs.planning.plan import PlannedPath, plan_path
from gcs.scenario import Scenario
from gcs.tstar import Candidate, TStarResult, find_tstar


@dataclass
class MissionPlan:
    """The planned path, and T* with its search (or the T the user gave)."""

    path: PlannedPath
    total_time_s: float | None
    tstar: TStarResult | None

    def to_dict(self) -> dict:
        return {
            "waypoints_m": self.path.waypoints_m.tolist(),
            "path_length_m": self.path.length_m,
            "footprint_radius_m": self.path.footprint_radius_m,
            "inflation_radius_m": self.path.inflation_radius_m,
            "total_time_s": self.total_time_s,
            "tstar": None if self.tstar is None else self.tstar.to_dict(),
        }


def plan_mission(
    scenario: Scenario,
    total_time_s: float | None = None,
    *,
    progress: Callable[[Candidate], None] | None = None,
) -> MissionPlan:
    """A* path, then T*: the given T, the scenario's mission.total_time_s, or a bisection."""
    t = total_time_s if total_time_s is not None else scenario.total_time_s
    if t is not None and not t >= scenario.dt_s:  # not >=: NaN is refused too
        given = "--T" if total_time_s is not None else "mission.total_time_s"
        raise PlanningError(
            f"{given} = {t:g} s is shorter than one control step (dt_s = {scenario.dt_s:g} s); "
            f"valid: a total time of at least {scenario.dt_s:g} s"
        )
    path = plan_path(scenario)
    if t is not None:
        return MissionPlan(path, t, None)
    ts = find_tstar(scenario, path, progress=progress)
    return MissionPlan(path, ts.t_star_s, ts)


@dataclass
class MissionResult:
    plan: MissionPlan
    run: RunResult | None

    def to_dict(self) -> dict:
        return {
            "plan": self.plan.to_dict(),
            "run": None if self.run is None else self.run.to_dict(),
        }
