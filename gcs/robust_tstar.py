"""Robust T*: the shortest T whose probability of a safe flight is shown to be at least p.

One seeded run per candidate T is one sample of the noise; `mqs plan --seeds M` flies M runs
of each candidate instead, with seeds derived from the scenario's (`numpy.random.SeedSequence`:
a campaign is reproducible), and calls T safe when the one-sided Clopper–Pearson lower bound of
its success rate, at confidence c, reaches p. The bisection is `gcs.tstar.bisect`, as for one
seed. With no failure in M runs the bound is (1 − c)^(1/M), so showing p at confidence c needs
M ≥ ln(1 − c) / ln p: 59 runs for c = p = 0.95 (60/60 gives 0.951, 50/50 only 0.942).

A candidate stops flying seeds as soon as its failures already rule it out (its bound could no
longer reach p), so infeasible candidates cost a few runs; a feasible one costs all M.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import beta

from gcs.errors import MqsError
from gcs.planning.plan import PlannedPath
from gcs.safety import Violation
from gcs.scenario import Scenario
from gcs.tstar import TStarResult, bisect, fly_candidate


def lower_bound(successes: int, runs: int, confidence: float) -> float:
    """One-sided Clopper–Pearson lower bound of a success probability at ``confidence``."""
    if successes <= 0:
        return 0.0
    return float(beta.ppf(1.0 - confidence, successes, runs - successes + 1))


def upper_bound(successes: int, runs: int, confidence: float) -> float:
    """One-sided Clopper–Pearson upper bound of a success probability at ``confidence``."""
    if successes >= runs:
        return 1.0
    return float(beta.ppf(confidence, successes + 1, runs - successes))


def min_runs(confidence: float, success: float) -> int:
    """The fewest runs whose all-safe outcome shows ``success`` at ``confidence``."""
    m = max(1, math.ceil(math.log(1.0 - confidence) / math.log(success)))
    while lower_bound(m, m, confidence) < success:  # the ceiling's rounding, at the boundary
        m += 1
    return m


def seeds(scenario_seed: int, runs: int) -> list[int]:
    """``runs`` seeds derived from the scenario's: the same campaign every time."""
    children = np.random.SeedSequence(scenario_seed).spawn(runs)
    return [int(c.generate_state(1)[0]) for c in children]


@dataclass(frozen=True)
class RobustCandidate:
    """One candidate T flown over seeds: ``successes`` of ``runs`` flown (of ``of`` planned;
    fewer once its failures ruled it out), the bounds of its success rate at the search's
    confidence, and which condition failed how often."""

    total_time_s: float
    feasible: bool
    successes: int
    runs: int
    of: int
    lower: float
    upper: float
    failed_by: dict[str, int]
    first_violation: Violation | None
    wall_time_s: float

    def to_dict(self) -> dict:
        return {
            "total_time_s": self.total_time_s,
            "feasible": self.feasible,
            "successes": self.successes,
            "runs": self.runs,
            "of": self.of,
            "success_lower_bound": self.lower,
            "success_upper_bound": self.upper,
            "failed_by": dict(self.failed_by),
            "first_violation": None
            if self.first_violation is None
            else self.first_violation.to_dict(),
            "wall_time_s": self.wall_time_s,
        }

    def describe(self) -> str:
        cut = "" if self.runs == self.of else f" (decided after {self.runs})"
        failed = ", ".join(f"{c} {n}" for c, n in sorted(self.failed_by.items()))
        return (
            f"{self.successes}/{self.runs} safe{cut}, success rate in "
            f"[{self.lower:.3f}, {self.upper:.3f}]: "
            + ("feasible" if self.feasible else "infeasible")
            + (f"; failed: {failed}" if failed else "")
        )


@dataclass
class RobustTStarResult(TStarResult):
    """`TStarResult` of a search over seeds: M runs a candidate, confidence c, success p."""

    runs: int = 0
    confidence: float = 0.95
    success: float = 0.95
    seeds: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        return super().to_dict() | {
            "runs": self.runs,
            "confidence": self.confidence,
            "success": self.success,
            "min_runs": min_runs(self.confidence, self.success),
            "seeds": list(self.seeds),
        }


def fly_over_seeds(
    scenario: Scenario,
    path: PlannedPath,
    total_time_s: float,
    run_seeds: list[int],
    confidence: float,
    success: float,
) -> RobustCandidate:
    """Fly T = ``total_time_s`` once per seed until all are flown or the failures rule it out."""
    m = len(run_seeds)
    t0 = time.perf_counter()
    ok, failed, first = 0, Counter(), None
    for n, s in enumerate(run_seeds, start=1):
        cand, _ = fly_candidate(dataclasses.replace(scenario, seed=s), path, total_time_s, False)
        if cand.feasible:
            ok += 1
        else:
            v = cand.first_violation
            failed[v.condition if v is not None else "incomplete"] += 1
            first = first if first is not None else v
            if lower_bound(m - (n - ok), m, confidence) < success:  # cannot reach p any more
                break
    runs = n
    feasible = runs == m and lower_bound(ok, m, confidence) >= success
    return RobustCandidate(
        total_time_s=total_time_s,
        feasible=feasible,
        successes=ok,
        runs=runs,
        of=m,
        lower=lower_bound(ok, runs, confidence),
        upper=upper_bound(ok, runs, confidence),
        failed_by=dict(failed),
        first_violation=first,
        wall_time_s=time.perf_counter() - t0,
    )


def find_robust_tstar(
    scenario: Scenario,
    path: PlannedPath,
    runs: int,
    *,
    confidence: float = 0.95,
    success: float = 0.95,
    progress: Callable[[RobustCandidate], None] | None = None,
) -> RobustTStarResult:
    """The T* search of the scenario's [tstar] bracket, each candidate flown over ``runs``
    seeds and feasible when its success rate is shown ≥ ``success`` at ``confidence``."""
    if not (isinstance(runs, int) and runs >= 1):
        raise MqsError(f"--seeds {runs!r}: valid: a whole number of runs >= 1")
    for name, v in (("--confidence", confidence), ("--success", success)):
        if not 0.0 < v < 1.0:
            raise MqsError(f"{name} {v!r}: valid: a probability strictly between 0 and 1")
    need = min_runs(confidence, success)
    if runs < need:
        raise MqsError(
            f"--seeds {runs}: even {runs}/{runs} safe runs show a success rate of only "
            f"{lower_bound(runs, runs, confidence):.3f} at confidence {confidence:g}, below "
            f"--success {success:g}; that takes --seeds {need} or more"
        )
    spec = scenario.tstar
    res = RobustTStarResult(
        None, None, "", spec.t_min_s, spec.t_max_s, spec.tolerance_s, False,
        runs=runs, confidence=confidence, success=success, seeds=seeds(scenario.seed, runs),
    )  # fmt: skip
    fly = lambda t: fly_over_seeds(scenario, path, t, res.seeds, confidence, success)  # noqa: E731
    return bisect(res, fly, progress)
