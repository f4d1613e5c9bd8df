"""What every view is built from: the static scene and the run's time series.

`SceneInfo` holds what does not change during a run (reference configuration, α weights,
sensing graph, obstacles, waypoints, safety limits); `VizInputs` adds the run's `RunSeries`,
optionally the posterior position standard deviations, and the run's result dictionary.
`inputs_from_run` makes them from an in-memory run; a log reader makes the same objects from an
MCAP file, so the Rerun recording, the figures and the report never know where data came from.

Indices are 0-based array indices (docs/conventions.md); agent ids (index + 1) appear only in
labels. World frame ENU, SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimator.formation import N_LEADERS
from gcs.engine import RunResult, RunSeries, StepData
from gcs.planning.obstacles import Box, Cylinder
from gcs.planning.plan import inflation_radius_m
from gcs.safety import reference_min_distance_m
from gcs.viz.errors import VizError

#: RunSeries fields with a per-agent axis 1 and their trailing shape
_SERIES_AGENT_FIELDS: dict[str, tuple[int, ...]] = {
    "pos_true_m": (3,),
    "pos_desired_m": (3,),
    "pos_est_m": (3,),
    "rotor_speed_rad_s": (4,),
    "euler_rad": (3,),
    "tracking_error_m": (),
    "estimation_error_m": (),
}
_SERIES_SCALAR_FIELDS = ("min_separation_m", "obstacle_clearance_m", "certificate_m")


def _frozen(array: Any, dtype: type = float) -> np.ndarray:
    out = np.array(array, dtype=dtype)
    out.setflags(write=False)
    return out


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise VizError(f"scene {name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True, eq=False)
class SceneInfo:
    """The static part of a run (world frame ENU, m, s, rad/s).

    ref_xy_m (N, 2): reference configuration; alpha (N−3, 3): α_{i,1..3} of each follower;
    edges: (follower i, in-neighbour j) pairs, 0-based, in C0 row order (i measures r_j − r_i);
    obstacles: boxes and vertical cylinders; waypoints_m (n, 3): formation-point waypoints
    Γ_1..Γ_n; delta_m δ, omega_max_rad_s ω_max, vehicle_radius_m ε; d_min_m: smallest pairwise
    distance of the reference configuration; dt_s Δt; total_time_s T of the trajectory.
    """

    ref_xy_m: np.ndarray
    alpha: np.ndarray
    edges: tuple[tuple[int, int], ...]
    obstacles: tuple[Box | Cylinder, ...]
    waypoints_m: np.ndarray
    delta_m: float
    omega_max_rad_s: float
    vehicle_radius_m: float
    d_min_m: float
    dt_s: float
    total_time_s: float
    #: how far the planner inflated each obstacle (footprint + δ + ε), m; 0: not known
    inflation_radius_m: float = 0.0

    def __post_init__(self) -> None:
        ref = np.asarray(self.ref_xy_m, dtype=float)
        if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < N_LEADERS:
            raise VizError(f"scene ref_xy_m must have shape (N >= 3, 2), got {ref.shape}")
        n = ref.shape[0]
        alpha = np.asarray(self.alpha, dtype=float)
        if alpha.shape != (n - N_LEADERS, 3):
            raise VizError(
                f"scene alpha must have shape ({n - N_LEADERS}, 3) for N = {n}, got {alpha.shape}"
            )
        for r, (i, j) in enumerate(self.edges):
            if not (N_LEADERS <= i < n and 0 <= j < n and i != j):
                raise VizError(
                    f"scene edges[{r}] = ({i}, {j}) is not (follower 3..{n - 1}, other agent "
                    f"0..{n - 1})"
                )
        wp = np.asarray(self.waypoints_m, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] < 2:
            raise VizError(f"scene waypoints_m must have shape (n >= 2, 3), got {wp.shape}")
        for ob in self.obstacles:
            if not isinstance(ob, Box | Cylinder):
                raise VizError(f"scene obstacle {ob!r} is neither a Box nor a Cylinder")
        for name in ("delta_m", "omega_max_rad_s", "dt_s", "total_time_s", "d_min_m"):
            _positive(name, float(getattr(self, name)))
        if not (math.isfinite(self.vehicle_radius_m) and self.vehicle_radius_m >= 0):
            raise VizError(f"scene vehicle_radius_m must be >= 0, got {self.vehicle_radius_m!r}")
        object.__setattr__(self, "ref_xy_m", _frozen(ref))
        object.__setattr__(self, "alpha", _frozen(alpha))
        object.__setattr__(self, "waypoints_m", _frozen(wp))
        object.__setattr__(self, "edges", tuple((int(i), int(j)) for i, j in self.edges))
        object.__setattr__(self, "obstacles", tuple(self.obstacles))

    @property
    def n_agents(self) -> int:
        return int(self.ref_xy_m.shape[0])

    @property
    def certificate_limit_m(self) -> float:
        """2(δ + ε): σ_min(Q)·d_min must stay above it."""
        return 2.0 * (self.delta_m + self.vehicle_radius_m)

    @property
    def segment_start_s(self) -> np.ndarray:
        """Arrival times t_1..t_n at Γ_1..Γ_n (s): time allotted in proportion to leg length."""
        lengths = np.linalg.norm(np.diff(self.waypoints_m, axis=0), axis=1)
        starts = np.concatenate([[0.0], np.cumsum(lengths) / lengths.sum() * self.total_time_s])
        starts[-1] = self.total_time_s
        return starts


@dataclass(frozen=True, eq=False)
class VizInputs:
    """A run as the views see it.

    series: the run's `RunSeries` (row k = step k, t = k·Δt); pos_std_m (K, N, 3) or None: the
    posterior standard deviation of each estimated position (m, from the filter's covariance
    diagonal); result: `RunResult.to_dict()` (or the same keys read from a log), or None.
    """

    scene: SceneInfo
    series: RunSeries
    pos_std_m: np.ndarray | None = None
    result: dict | None = field(default=None)

    def __post_init__(self) -> None:
        check_series(self.series, self.scene.n_agents)
        if self.pos_std_m is not None:
            std = np.asarray(self.pos_std_m, dtype=float)
            want = (self.n_steps, self.scene.n_agents, 3)
            if std.shape != want:
                raise VizError(f"pos_std_m must have shape {want}, got {std.shape}")
            if not np.all(std >= 0):
                raise VizError("pos_std_m must be >= 0 (standard deviations, m)")
            object.__setattr__(self, "pos_std_m", std)

    @property
    def n_steps(self) -> int:
        return int(self.series.t_s.shape[0])


def check_series(series: RunSeries, n_agents: int) -> None:
    """Raise VizError unless every field of `series` has K rows and N agents."""
    t = np.asarray(series.t_s)
    if t.ndim != 1 or t.size < 1:
        raise VizError(f"series t_s must have shape (K >= 1,), got {t.shape}")
    if np.any(np.diff(t) <= 0):
        raise VizError("series t_s must be strictly increasing (row k is step k)")
    k = t.size
    for name, tail in _SERIES_AGENT_FIELDS.items():
        shape = np.shape(getattr(series, name))
        if shape != (k, n_agents, *tail):
            raise VizError(f"series {name} must have shape {(k, n_agents, *tail)}, got {shape}")
    for name in _SERIES_SCALAR_FIELDS:
        shape = np.shape(getattr(series, name))
        if shape != (k,):
            raise VizError(f"series {name} must have shape ({k},), got {shape}")


def scene_from_scenario(scenario: Any, waypoints_m: np.ndarray, total_time_s: float) -> SceneInfo:
    """The static scene of `scenario` (a `gcs.scenario.Scenario`) flown through `waypoints_m`
    (n, 3) in `total_time_s` (s)."""
    ref = np.asarray(scenario.formation.ref_xy_m, dtype=float)
    return SceneInfo(
        ref_xy_m=ref,
        alpha=np.asarray(scenario.formation.alpha, dtype=float),
        edges=tuple(scenario.graph.edges),
        obstacles=tuple(scenario.obstacles),
        waypoints_m=np.asarray(waypoints_m, dtype=float),
        delta_m=float(scenario.safety.delta_m),
        omega_max_rad_s=float(scenario.safety.omega_max_rad_s),
        vehicle_radius_m=float(scenario.safety.vehicle_radius_m),
        d_min_m=reference_min_distance_m(ref),
        dt_s=float(scenario.dt_s),
        total_time_s=float(total_time_s),
        inflation_radius_m=inflation_radius_m(scenario),
    )


def _waypoints_of(plan: Any) -> np.ndarray:
    """Waypoints of a `MissionPlan` (plan.path.waypoints_m) or of a planned path itself."""
    path = getattr(plan, "path", plan)
    wp = getattr(path, "waypoints_m", None)
    if wp is None:
        raise VizError(
            f"plan {type(plan).__name__} has no waypoints_m (expected a MissionPlan or a "
            "PlannedPath)"
        )
    return np.asarray(wp, dtype=float)


def inputs_from_run(
    result: RunResult,
    scenario: Any,
    plan: Any,
    *,
    pos_std_m: np.ndarray | None = None,
) -> VizInputs:
    """VizInputs of an in-memory run: `result` must have been recorded (`record=True`)."""
    if result.series is None:
        raise VizError("the run has no time series: run it with record=True to view it")
    scene = scene_from_scenario(scenario, _waypoints_of(plan), result.total_time_s)
    return VizInputs(scene, result.series, pos_std_m=pos_std_m, result=result.to_dict())


class PositionSigmaRecorder:
    """Observer that keeps each step's posterior position standard deviation (K, N, 3), in m.

    The engine's `RunSeries` has no covariance; pass this observer to the run and its
    `pos_std_m` to `inputs_from_run` to get the estimate ellipsoids in a saved recording.
    """

    def __init__(self) -> None:
        self._rows: list[np.ndarray] = []

    def on_step(self, data: StepData) -> None:
        # p_diag is (3 axes, 4 orders, N); order 0 is position.
        self._rows.append(np.sqrt(np.maximum(data.fusion.p_diag[:, 0, :].T, 0.0)))

    @property
    def pos_std_m(self) -> np.ndarray:
        if not self._rows:
            raise VizError("PositionSigmaRecorder saw no steps")
        return np.stack(self._rows)
