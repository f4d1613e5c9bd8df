"""The in-process engine: the whole closed loop of the paper in one process.

It runs the same vehicle code (`vehicle_sim`, batched over all N vehicles) and the same fusion
center (`gcs.fusion`) as the multi-process SITL, in the step order of docs/conventions.md, with
the wire's float32 rounding applied where values would cross the wire. It is the reference the
SITL must reproduce and the workhorse for T* searches.

Observers (logbook, Rerun) watch a run through `RunObserver`; the loop does not know them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from gcs.fusion import FusionCenter, FusionOutput
from gcs.planning.trajectory import LeaderTrajectory
from gcs.safety import (
    SafetyMonitor,
    Violation,
    certificate_margin_m,
    pairwise_min_distance_m,
    reference_min_distance_m,
)
from gcs.scenario import Scenario
from vehicle_sim.dynamics import output_derivatives
from vehicle_sim.onboard import act, sense
from vehicle_sim.state import EULER, hover_state

N_LEADERS = 3


@dataclass(frozen=True)
class StepData:
    """What an observer sees of one step: time, the measurements the fusion center received
    (by agent index, wire precision), its output, and the truth (for evaluation only)."""

    step: int
    t_s: float
    measurements: dict[int, np.ndarray]
    fusion: FusionOutput
    truth: np.ndarray  # (N, 4, 3) true position … jerk, ENU
    state: np.ndarray  # (N, 14) vehicle states
    rotor_speed_rad_s: np.ndarray  # (N, 4)
    desired: np.ndarray  # (N, 3) planned desired position


class RunObserver(Protocol):
    def on_step(self, data: StepData) -> None: ...


@dataclass
class RunSeries:
    """Time series for figures; row k is step k (t = k·Δt)."""

    t_s: np.ndarray
    pos_true_m: np.ndarray  # (K, N, 3)
    pos_desired_m: np.ndarray  # (K, N, 3) planned r_i,d = H S_L
    pos_est_m: np.ndarray  # (K, N, 3)
    rotor_speed_rad_s: np.ndarray  # (K, N, 4)
    euler_rad: np.ndarray  # (K, N, 3) φ, θ, ψ
    tracking_error_m: np.ndarray  # (K, N)
    estimation_error_m: np.ndarray  # (K, N)
    min_separation_m: np.ndarray  # (K,)
    obstacle_clearance_m: np.ndarray  # (K,)
    certificate_m: np.ndarray  # (K,)

    @classmethod
    def allocate(cls, n_steps: int, n_agents: int) -> RunSeries:
        z = np.zeros
        return cls(
            t_s=z(n_steps),
            pos_true_m=z((n_steps, n_agents, 3)),
            pos_desired_m=z((n_steps, n_agents, 3)),
            pos_est_m=z((n_steps, n_agents, 3)),
            rotor_speed_rad_s=z((n_steps, n_agents, 4)),
            euler_rad=z((n_steps, n_agents, 3)),
            tracking_error_m=z((n_steps, n_agents)),
            estimation_error_m=z((n_steps, n_agents)),
            min_separation_m=z(n_steps),
            obstacle_clearance_m=z(n_steps),
            certificate_m=z(n_steps),
        )

    def truncate(self, n: int) -> RunSeries:
        return RunSeries(**{k: v[:n] for k, v in self.__dict__.items()})


@dataclass
class RunResult:
    """The outcome of one run: safety summary, first violation, and (optionally) time series."""

    total_time_s: float
    dt_s: float
    n_steps: int
    steps_run: int
    noise_free: bool
    first_violation: Violation | None
    safety: dict
    wall_time_s: float
    max_estimation_error_m: list[float]
    rms_estimation_error_m: list[float]
    series: RunSeries | None = field(default=None, repr=False)

    @property
    def feasible(self) -> bool:
        """Both of the paper's conditions (and the collision checks) held over the whole run."""
        return self.first_violation is None and self.steps_run == self.n_steps

    @property
    def sim_time_s(self) -> float:
        return self.steps_run * self.dt_s

    def to_dict(self) -> dict:
        return {
            "total_time_s": self.total_time_s,
            "dt_s": self.dt_s,
            "n_steps": self.n_steps,
            "steps_run": self.steps_run,
            "noise_free": self.noise_free,
            "feasible": self.feasible,
            "first_violation": None
            if self.first_violation is None
            else self.first_violation.to_dict(),
            "safety": self.safety,
            "max_estimation_error_m": self.max_estimation_error_m,
            "rms_estimation_error_m": self.rms_estimation_error_m,
            "wall_time_s": self.wall_time_s,
            "speed_vs_real_time": self.sim_time_s / self.wall_time_s if self.wall_time_s else None,
        }


def vehicle_generators(seed: int, n_agents: int) -> list[np.random.Generator]:
    """One generator per vehicle from the scenario seed (docs/conventions.md)."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n_agents)]


def sense_all(
    scenario: Scenario,
    truth: np.ndarray,
    sigma: float,
    rngs: Sequence[np.random.Generator],
) -> dict[int, np.ndarray]:
    """Every vehicle's measurement of this step, rounded as the wire would: {agent: z}."""
    orders = scenario.measured_orders
    return {
        i: sense(truth[i], truth[list(nbrs)] if i >= N_LEADERS else None, orders, sigma, rngs[i])
        for i, nbrs in enumerate(scenario.graph.in_neighbours)
    }


def obstacle_clearance(scenario: Scenario, pos_m: np.ndarray) -> tuple[float, int]:
    """Smallest signed distance of any agent to any obstacle, and that agent (0-based)."""
    if not scenario.obstacles:
        return math.inf, 0
    d = np.min([ob.distance_m(pos_m) for ob in scenario.obstacles], axis=0)
    i = int(np.argmin(d))
    return float(d[i]), i


def n_steps_for(total_time_s: float, dt_s: float, settle_s: float) -> int:
    """Steps covering t ∈ [0, T + settle] inclusive of t = 0."""
    return int(round((total_time_s + settle_s) / dt_s)) + 1


def run_mission(
    scenario: Scenario,
    trajectory: LeaderTrajectory,
    *,
    noise_free: bool = False,
    stop_on_violation: bool = False,
    record: bool = True,
    settle_s: float = 0.0,
    observers: Sequence[RunObserver] = (),
    progress: Callable[[int, int], None] | None = None,
) -> RunResult:
    """Fly the mission of `trajectory` on `scenario` in one process and check its safety.

    noise_free: no sensor noise and no disturbance (the filter keeps its Q and R).
    stop_on_violation: end the run at the first violated condition (T* search).
    record: keep the time series in the result (memory ∝ steps × agents).
    settle_s: extra hover time after the trajectory ends, still monitored.
    """
    params = scenario.quad
    dt_s = scenario.dt_s
    n = scenario.formation.n_agents
    h = np.asarray(scenario.formation.H)
    n_steps = n_steps_for(trajectory.total_time_s, dt_s, settle_s)
    sigma = 0.0 if noise_free else scenario.noise.measurement_sigma
    sigma_d = 0.0 if noise_free else scenario.noise.disturbance_accel_sigma_m_s2
    rngs = vehicle_generators(scenario.seed, n)

    fusion = FusionCenter(scenario, trajectory)
    lead0 = trajectory.leader_reference(0.0)
    x = hover_state(h @ lead0[:, 0, :].T, params)  # start hovering on the desired configuration
    monitor = SafetyMonitor(
        n_agents=n,
        delta_m=scenario.safety.delta_m,
        omega_max_rad_s=scenario.safety.omega_max_rad_s,
        vehicle_radius_m=scenario.safety.vehicle_radius_m,
        d_min_m=reference_min_distance_m(scenario.ref_xy_m),
    )
    series = RunSeries.allocate(n_steps, n) if record else None
    est_err_max = np.zeros(n)
    est_err_sq = np.zeros(n)
    wall0 = time.perf_counter()
    steps_run = 0
    for k in range(n_steps):
        t_s = k * dt_s
        truth = output_derivatives(x, params)  # (N, 4, 3)
        meas = sense_all(scenario, truth, sigma, rngs)
        y, mask = fusion.assemble(meas)
        out = fusion.step(k, y, mask)
        step = act(
            x,
            out.ref,
            out.fb_pos_m,
            out.fb_vel_m_s,
            params,
            scenario.gains,
            scenario.yaw_gains,
            dt_s,
            sigma_d,
            rngs,
            snap_feedforward=scenario.snap_feedforward,
        )
        ctrl = step.control
        omega = np.sqrt(np.maximum(ctrl.rotor_speed_sq, 0.0))

        pos = x[:, :3]
        desired = h @ out.lead[:, 0, :].T  # (N, 3) planned r_i,d
        track = np.linalg.norm(pos - desired, axis=1)
        est_err = np.linalg.norm(out.estimate[:, 0, :].T - pos, axis=1)
        np.maximum(est_err_max, est_err, out=est_err_max)
        est_err_sq += est_err**2
        sep = pairwise_min_distance_m(pos)
        clear = obstacle_clearance(scenario, pos)
        cert = certificate_margin_m(trajectory.q_of_t(t_s), monitor.d_min_m)
        failed = monitor.observe(t_s, track, ctrl.rotor_speed_sq, ctrl.singular, sep, clear, cert)
        if series is not None:
            series.t_s[k] = t_s
            series.pos_true_m[k] = pos
            series.pos_desired_m[k] = desired
            series.pos_est_m[k] = out.estimate[:, 0, :].T
            series.rotor_speed_rad_s[k] = omega
            series.euler_rad[k] = x[:, EULER]
            series.tracking_error_m[k] = track
            series.estimation_error_m[k] = est_err
            series.min_separation_m[k] = sep[0]
            series.obstacle_clearance_m[k] = clear[0]
            series.certificate_m[k] = cert
        if observers:
            data = StepData(k, t_s, meas, out, truth, x, omega, desired)
            for ob in observers:
                ob.on_step(data)
        steps_run = k + 1
        if progress is not None and (k % 1000 == 0 or k == n_steps - 1):
            progress(k + 1, n_steps)
        if failed and stop_on_violation:
            break
        x = step.next_state

    wall = time.perf_counter() - wall0
    if series is not None and steps_run < n_steps:
        series = series.truncate(steps_run)
    return RunResult(
        total_time_s=trajectory.total_time_s,
        dt_s=dt_s,
        n_steps=n_steps,
        steps_run=steps_run,
        noise_free=noise_free,
        first_violation=monitor.first,
        safety=monitor.summary(),
        wall_time_s=wall,
        max_estimation_error_m=est_err_max.tolist(),
        rms_estimation_error_m=np.sqrt(est_err_sq / max(steps_run, 1)).tolist(),
        series=series,
    )
