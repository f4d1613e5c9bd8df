"""T*: the shortest total time that keeps the mission safe, by the paper's bisection.

The paper starts from a large T for which both safety conditions hold and bisects on T until a
condition is violated. A longer T means smaller snap of S_L, hence smaller tracking error and
lower rotor speeds, so feasibility is taken as monotone in T. Every candidate runs with the same
seed (common random numbers), so candidates differ only in T.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from gcs.engine import RunResult, run_mission
from gcs.planning.plan import PlannedPath, plan_for_time
from gcs.safety import Violation
from gcs.scenario import Scenario


@dataclass(frozen=True)
class Candidate:
    """One bisection probe: the total time tried and what happened."""

    total_time_s: float
    feasible: bool
    first_violation: Violation | None
    steps_run: int
    wall_time_s: float

    def to_dict(self) -> dict:
        return {
            "total_time_s": self.total_time_s,
            "feasible": self.feasible,
            "first_violation": None
            if self.first_violation is None
            else self.first_violation.to_dict(),
            "steps_run": self.steps_run,
            "wall_time_s": self.wall_time_s,
        }


@dataclass
class TStarResult:
    """T* (None when no T in the range is feasible), the binding condition, every candidate."""

    t_star_s: float | None
    binding_condition: str | None
    reason: str
    t_min_s: float
    t_max_s: float
    tolerance_s: float
    noise_free: bool
    candidates: list[Any] = field(default_factory=list)  # `Candidate`s, or robust ones
    #: whether T* − tolerance was flown and failed (False flags a non-monotone search)
    below_tolerance_infeasible: bool | None = None

    def to_dict(self) -> dict:
        return {
            "t_star_s": self.t_star_s,
            "binding_condition": self.binding_condition,
            "reason": self.reason,
            "t_min_s": self.t_min_s,
            "t_max_s": self.t_max_s,
            "tolerance_s": self.tolerance_s,
            "noise_free": self.noise_free,
            "below_tolerance_infeasible": self.below_tolerance_infeasible,
            "candidates": [c.to_dict() for c in self.candidates],
        }


def fly_candidate(
    scenario: Scenario, path: PlannedPath, total_time_s: float, noise_free: bool
) -> tuple[Candidate, RunResult]:
    """Fly T = ``total_time_s`` once (the scenario's seed), stopping at the first violation."""
    plan = plan_for_time(path, scenario, total_time_s)
    result = run_mission(
        scenario,
        plan.trajectory,
        noise_free=noise_free,
        stop_on_violation=True,
        record=False,
    )
    cand = Candidate(
        total_time_s=total_time_s,
        feasible=result.feasible,
        first_violation=result.first_violation,
        steps_run=result.steps_run,
        wall_time_s=result.wall_time_s,
    )
    return cand, result


def find_tstar(
    scenario: Scenario,
    path: PlannedPath,
    *,
    t_min_s: float | None = None,
    t_max_s: float | None = None,
    tolerance_s: float | None = None,
    noise_free: bool | None = None,
    progress: Callable[[Candidate], None] | None = None,
) -> TStarResult:
    """Bisect T in [t_min, t_max] (scenario's [tstar] table by default) to `tolerance_s`.

    The bracket [infeasible, feasible] comes from t_min and its doublings (capped at t_max);
    bisection then halves it until it is narrower than the tolerance. Returns T* = the smallest
    feasible T found, so that some T ≥ T* − tolerance was infeasible (or T* = t_min when t_min
    is already feasible). If t_max is infeasible the result says so, with no T*.
    """
    spec = scenario.tstar
    lo = spec.t_min_s if t_min_s is None else t_min_s
    hi = spec.t_max_s if t_max_s is None else t_max_s
    tol = spec.tolerance_s if tolerance_s is None else tolerance_s
    nf = spec.noise_free if noise_free is None else noise_free
    res = TStarResult(None, None, "", lo, hi, tol, nf)
    return bisect(res, lambda t: fly_candidate(scenario, path, t, nf)[0], progress)


class Probe(Protocol):
    """What the bisection reads of a candidate (`Candidate`, `gcs.robust_tstar`'s)."""

    total_time_s: float
    feasible: bool
    first_violation: Violation | None


def bisect(
    res: TStarResult, fly: Callable[[float], Probe], progress: Callable[[Any], None] | None
) -> TStarResult:
    """The T* search of `res`'s bracket and tolerance, each candidate T judged by `fly(T)`
    (one seeded run, or many): `res` filled in (T*, reason, binding condition, candidates)."""
    lo, hi, tol = res.t_min_s, res.t_max_s, res.tolerance_s

    def probe(t: float) -> Probe:
        cand = fly(t)
        res.candidates.append(cand)
        if progress is not None:
            progress(cand)
        return cand

    # Bracket first: probe t_min, then double it until a feasible T (capped at t_max). Short
    # infeasible candidates stop at their first violation, so this costs far less than flying
    # t_max first, and it brackets the same T* when feasibility is monotone in T.
    bottom = probe(lo)
    if bottom.feasible:
        res.t_star_s = lo
        res.reason = f"the lower bound T = {lo:g} s is already feasible; lower tstar.t_min_s"
        return res
    infeasible = bottom
    while True:
        t = min(2.0 * lo, hi)
        cand = probe(t)
        if cand.feasible:
            hi = t
            break
        lo, infeasible = t, cand
        if t >= hi:
            v = cand.first_violation
            res.binding_condition = None if v is None else v.condition
            res.reason = (
                f"no feasible T in [{res.t_min_s:g}, {res.t_max_s:g}] s: even T = {hi:g} s fails"
                + ("" if v is None else f" ({v.describe()})")
                + "; raise tstar.t_max_s or relax the safety limits"
            )
            return res
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        cand = probe(mid)
        if cand.feasible:
            hi = mid
        else:
            lo, infeasible = mid, cand
    res.t_star_s = hi
    # T* − tolerance is the claim a user checks: fly it too (it is usually just below `lo`).
    check = probe(max(hi - tol, res.t_min_s))
    res.below_tolerance_infeasible = not check.feasible
    if not check.feasible:
        infeasible = check
    v = infeasible.first_violation
    res.binding_condition = None if v is None else v.condition
    res.reason = f"T* = {hi:.6g} s feasible, T = {infeasible.total_time_s:.6g} s infeasible" + (
        "" if v is None else f" ({v.describe()})"
    )
    if not res.below_tolerance_infeasible:
        res.reason += f"; note: T* − tolerance = {check.total_time_s:.6g} s was feasible again"
    return res
