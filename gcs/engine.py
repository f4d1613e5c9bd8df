"""The in-process engine: the whole closed loop of the paper in one process.

It runs the same vehicle code (`vehicle_sim`, batched over all N vehicles) and the same fusion
center (`gcs.fusion`) as the multi-process SITL, in the step order of docs/conventions.md, with
the wire's float32 rounding applied where values would cross the wire. It is the reference the
SITL must reproduce and the workhorse for T* searches.

Observers (logbook, Rerun) watch a run through `RunObserver`; the loop does not know them.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from estimator.formation import N_LEADERS
from gcs.compiled_loop import CompiledLoop
from gcs.engine_faults import FaultedSwarm
from gcs.errors import MqsError
from gcs.fusion import FusionCenter, FusionOutput, escaped_agent
from gcs.latency import DelayLine, delay_steps
from gcs.limits import MAX_TOTAL_TIME_S
from gcs.planning.trajectory import LeaderTrajectory
from gcs.safety import (
    SafetyMonitor,
    Violation,
    certificate_margin_m,
    reference_min_distance_m,
)
from gcs.scenario import Scenario
from mavwire.codec import ABSURD_LIMIT
from vehicle_sim.dynamics import output_derivatives
from vehicle_sim.numba_swarm import SwarmKernels
from vehicle_sim.onboard import act, sense, vehicle_generators
from vehicle_sim.state import EULER, hover_state
from vehicle_sim.swarm_sensing import SensingPlan

#: per derivative order (position … jerk), the largest magnitude the wire carries
TRUTH_LIMIT = np.asarray(ABSURD_LIMIT[:4])[None, :, None]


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

    def view_fields(self) -> dict[str, Any]:
        """What a live view draws of this step (`LiveView.add`, `FoxgloveLive.add` keywords):
        positions (N, 3) ENU m, rotor speeds (N, 4), φ θ ψ (N, 3), position variances (N, 3)."""
        return {
            "step": self.step,
            "t_s": self.t_s,
            "pos_true_m": self.state[:, :3],
            "desired_m": self.desired,
            "pos_est_m": self.fusion.estimate[:, 0, :].T,
            "rotor_speed_rad_s": self.rotor_speed_rad_s,
            "euler_rad": self.state[:, EULER],
            "pos_var_m2": self.fusion.p_diag[:, 0, :].T,
        }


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
    #: `[latency]` runs: the delays drawn and what the fusion center did with late data
    latency: dict | None = None
    #: vehicles lost and rejoined, and what each re-selected (`SwarmChange.to_dict`)
    changes: list = field(default_factory=list)
    #: agent ids lost during the run: declared lost, or dead too late in it to be declared
    lost: list = field(default_factory=list)

    @property
    def feasible(self) -> bool:
        """Both of the paper's conditions (and the collision checks) held over the whole run."""
        return self.first_violation is None and self.steps_run == self.n_steps

    @property
    def sim_time_s(self) -> float:
        return self.steps_run * self.dt_s

    @classmethod
    def from_dict(cls, d: dict) -> RunResult:
        """The result :meth:`to_dict` gave (without its time series): how a SITL run's
        result, which crosses processes as JSON, comes back as the engine's type."""
        v = d["first_violation"]
        return cls(
            total_time_s=d["total_time_s"],
            dt_s=d["dt_s"],
            n_steps=d["n_steps"],
            steps_run=d["steps_run"],
            noise_free=d["noise_free"],
            first_violation=None if v is None else Violation(**v),
            safety=d["safety"],
            wall_time_s=d["wall_time_s"],
            max_estimation_error_m=list(d["max_estimation_error_m"]),
            rms_estimation_error_m=list(d["rms_estimation_error_m"]),
            latency=d.get("latency"),
            changes=list(d.get("changes", [])),
            lost=list(d.get("lost", [])),
        )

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
            "latency": self.latency,
            "changes": self.changes,
            "lost": self.lost,
            "speed_vs_real_time": self.sim_time_s / self.wall_time_s if self.wall_time_s else None,
        }


def n_steps_for(total_time_s: float, dt_s: float, settle_s: float) -> int:
    """Steps covering t ∈ [0, T + settle] inclusive of t = 0; MqsError beyond
    `gcs.limits.MAX_TOTAL_TIME_S` (a run keeps every step's arrays)."""
    span_s = total_time_s + settle_s
    if not (math.isfinite(span_s) and 0.0 <= span_s <= MAX_TOTAL_TIME_S):
        raise MqsError(
            f"total time {total_time_s:g} s + settling {settle_s:g} s: must be finite and at "
            f"most {MAX_TOTAL_TIME_S:g} s (one day of sim time: a run keeps every step)"
        )
    return int(round(span_s / dt_s)) + 1


class _NumpyVehicles:
    """The reference backend: each vehicle through `vehicle_sim.onboard`, exactly as a vehicle
    process runs it (batch of one per call)."""

    def __init__(self, scenario: Scenario, rngs: Sequence[np.random.Generator]) -> None:
        self.sc = scenario
        self.rngs = rngs
        self.nbrs = [list(n) for n in scenario.graph.in_neighbours]

    def use_edges(self, edges: Sequence[tuple[int, int]]) -> None:
        """Sense these (follower, neighbour) pairs from now on (a fault changed who flies)."""
        self.nbrs = [[] for _ in range(self.sc.n_agents)]
        for i, j in edges:
            self.nbrs[i].append(j)

    def observe(
        self, x: np.ndarray, sigma: float, sigma_d: float
    ) -> tuple[np.ndarray, dict[int, np.ndarray] | None, np.ndarray]:
        """(truth (N, 4, 3), measurements by agent, vehicles beyond the wire's reach (N,))."""
        truth = output_derivatives(x, self.sc.quad)
        gone = ~(np.abs(truth) <= TRUTH_LIMIT).all(axis=(1, 2))
        if gone.any():
            return truth, None, gone
        orders = self.sc.measured_orders
        meas = {
            i: sense(truth[i], truth[nb] if i >= N_LEADERS else None, orders, sigma, self.rngs[i])
            for i, nb in enumerate(self.nbrs)
            if nb or i < N_LEADERS  # a follower whose in-neighbours are all gone senses nothing
        }
        return truth, meas, gone

    def act(
        self, x: np.ndarray, out: FusionOutput, sigma_d: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(next state (N, 14), rotor speeds squared (N, 4), singular (N,))."""
        sc = self.sc
        rows = [
            act(
                x[i : i + 1],
                out.ref[i : i + 1],
                out.fb_pos_m[i : i + 1],
                out.fb_vel_m_s[i : i + 1],
                sc.quad,
                sc.gains,
                sc.yaw_gains,
                sc.dt_s,
                sigma_d,
                self.rngs[i : i + 1],
                snap_feedforward=sc.snap_feedforward,
            )
            for i in range(len(x))
        ]
        return (
            np.concatenate([r.next_state for r in rows]),
            np.concatenate([r.control.rotor_speed_sq for r in rows]),
            np.concatenate([r.control.singular for r in rows]),
        )


class _NumbaVehicles:
    """The fast backend: the whole batch in two compiled calls a step, same numbers and same
    draws (`vehicle_sim.numba_swarm`)."""

    def __init__(self, scenario: Scenario, rngs: Sequence[np.random.Generator]) -> None:
        self.sc, self.rngs = scenario, rngs
        self.use_edges(scenario.graph.edges)
        self._dist: np.ndarray | None = None

    def use_edges(self, edges: Sequence[tuple[int, int]]) -> None:
        """Sense these (follower, neighbour) pairs from now on (a fault changed who flies);
        the generators go on where they were."""
        sc = self.sc
        plan = SensingPlan(sc.n_agents, tuple(edges), sc.measured_orders)
        self.kernels = SwarmKernels(
            plan, self.rngs, sc.quad, sc.gains, sc.yaw_gains, sc.snap_feedforward, sc.dt_s,
            ABSURD_LIMIT[:4],
        )  # fmt: skip

    def observe(
        self, x: np.ndarray, sigma: float, sigma_d: float
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """(truth, measurements (len(orders), m0, 3) in C0 row order, gone (N,))."""
        truth, meas, self._dist, gone, any_gone = self.kernels.observe(x, sigma, sigma_d)
        return truth, (None if any_gone else meas), gone

    def act(
        self, x: np.ndarray, out: FusionOutput, sigma_d: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.kernels.act(x, out.ref, out.fb_pos_m, out.fb_vel_m_s, self._dist)


BACKENDS = ("numba", "numpy")


def run_mission(
    scenario: Scenario,
    trajectory: LeaderTrajectory,
    *,
    noise_free: bool = False,
    stop_on_violation: bool = False,
    record: bool = True,
    settle_s: float | None = None,
    backend: str = "numba",
    observers: Sequence[RunObserver] = (),
    progress: Callable[[int, int], None] | None = None,
    block_steps: int = 250,
    delivery: Callable[[int, np.ndarray], np.ndarray] | None = None,
) -> RunResult:
    """Fly the mission of `trajectory` on `scenario` in one process and check its safety.

    noise_free: no sensor noise and no disturbance (the filter keeps its Q and R).
    stop_on_violation: end the run soon after the first violated condition (T* search): the
      monitors run on blocks of `block_steps` steps, so up to one block more is flown.
    record: keep the time series in the result (memory ∝ steps × agents).
    settle_s: how long to fly on after the trajectory ends (holding its goal configuration),
      still monitored; None: the scenario's `[safety] settle_s`.
    backend: "numba" (compiled batch kernels) or "numpy" (the per-vehicle reference path a
      vehicle process runs); both give the same numbers.
    delivery: (step, arrived-rows mask (m0,)) → the rows the fusion center receives, to emulate
      a lossy link (e.g. `bench/loss_table.py`); the filter uses only the rows left True.

    The scenario's `[latency]` delays measurements and answers by whole steps (`gcs.latency`).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    lat = scenario.latency
    if lat.active and delivery is not None:
        raise ValueError("delivery (emulated loss) and [latency] together are not modelled")
    if scenario.faults and delivery is not None:
        raise ValueError("delivery (emulated loss) and [[faults]] together are not modelled")
    dt_s = scenario.dt_s
    n = scenario.n_agents
    h = np.asarray(scenario.formation.H)
    if settle_s is None:
        settle_s = scenario.safety.settle_s
    n_steps = n_steps_for(trajectory.total_time_s, dt_s, settle_s)
    sigma = 0.0 if noise_free else scenario.noise.measurement_sigma
    sigma_d = 0.0 if noise_free else scenario.noise.disturbance_accel_sigma_m_s2
    rngs = vehicle_generators(scenario.seed, n)
    vehicles = (_NumbaVehicles if backend == "numba" else _NumpyVehicles)(scenario, rngs)

    fusion = FusionCenter(
        scenario, trajectory, n_steps, history_steps=lat.fusion_history_steps(dt_s)
    )
    t_all = np.arange(n_steps) * dt_s
    desired_all = np.einsum("nl,kal->kna", h, fusion.lead_all[:, :, 0, :])  # (K, N, 3)
    d_min = reference_min_distance_m(scenario.ref_xy_m)
    cert_all = certificate_margin_m(trajectory.q_derivatives_many(t_all)[:, 0], d_min)
    monitor = SafetyMonitor.for_scenario(scenario, d_min, trajectory.total_time_s)
    series = RunSeries.allocate(n_steps, n)
    series.t_s[:] = t_all
    series.pos_desired_m[:] = desired_all
    series.certificate_m[:] = cert_all
    w2 = np.zeros((n_steps, n, 4))
    singular = np.zeros((n_steps, n), dtype=bool)
    x = hover_state(desired_all[0], scenario.quad)  # start hovering on the desired configuration
    line = (
        DelayLine(lat, delay_steps(lat, dt_s, scenario.seed, n_steps, n), desired_all[0], dt_s)
        if lat.active
        else None
    )
    faulted = FaultedSwarm(scenario, fusion, n_steps, desired_all[0]) if scenario.faults else None
    if faulted is not None:  # a dead vehicle is out of every check from its loss on
        dead = np.flatnonzero(faulted.schedule.dead_from < n_steps)
        monitor.mark_lost(dead, faulted.schedule.dead_from[dead] * dt_s)
    # nothing watches single steps: stretches with a held filter gain fly in compiled code
    loop = (
        CompiledLoop(
            vehicles.kernels,
            fusion,
            sigma,
            sigma_d,
            series.pos_true_m,
            series.pos_est_m,
            series.euler_rad,
            w2,
            singular,
        )  # fmt: skip
        if isinstance(vehicles, _NumbaVehicles)
        and not observers
        and delivery is None
        and line is None
        and faulted is None
        else None
    )
    wall0 = time.perf_counter()
    steps_run = 0
    block0 = 0
    stop = False
    k = 0
    while k < n_steps:
        block_end = min(block0 + block_steps, n_steps)
        if loop is not None:
            k, x, escaped = loop.fly(k, block_end, x)
            steps_run = k
            if escaped is not None:  # as the per-step check below
                monitor.flag_divergence(k * dt_s, escaped)
                stop = True
        if k < block_end and not stop and faulted is not None:
            k, x, stop = _faulted_step(
                k, x, scenario, vehicles, fusion, faulted, monitor, series, w2, singular,
                desired_all, cert_all, trajectory, sigma, sigma_d, observers,
            )  # fmt: skip
            steps_run = k
        elif k < block_end and not stop:
            truth, meas, gone = vehicles.observe(x, sigma, sigma_d)
            # a state the wire could not carry (non-finite, or beyond the codec's limits) means
            # the closed loop diverged: the SITL would refuse to send it, so the run ends here
            if meas is None:
                monitor.flag_divergence(k * dt_s, int(np.argmax(gone)))
                stop = True
            else:
                if line is not None:
                    y, mask = line.deliver_up(fusion, k, _by_agent(fusion, meas))
                elif isinstance(meas, dict):
                    y, mask = fusion.assemble(meas)
                else:
                    y, mask = meas.transpose(2, 0, 1), None  # None: every row arrived
                if delivery is not None:
                    mask = delivery(k, fusion.all_rows.copy() if mask is None else mask.copy())
                out = fusion.step(k, y, mask)
                escaped = escaped_agent(out)
                if escaped is not None:  # a setpoint or estimate the wire could not carry
                    monitor.flag_divergence(k * dt_s, escaped)
                    stop = True
                else:
                    flown = out
                    if line is not None:  # each vehicle flies the newest answer it has
                        line.send_down(k, out.ref, out.fb_pos_m, out.fb_vel_m_s)
                        inertial = output_derivatives(x, scenario.quad)[:, 2:4]
                        ref, pos, vel = line.flown(k, inertial)
                        flown = dataclasses.replace(out, ref=ref, fb_pos_m=pos, fb_vel_m_s=vel)
                    x_next, w2[k], singular[k] = vehicles.act(x, flown, sigma_d)
                    series.pos_true_m[k] = x[:, :3]
                    series.pos_est_m[k] = out.estimate[:, 0, :].T
                    series.euler_rad[k] = x[:, EULER]
                    if observers:
                        data = StepData(
                            k, k * dt_s, _by_agent(fusion, meas), out, truth, x,
                            np.sqrt(np.maximum(w2[k], 0.0)), desired_all[k],
                        )  # fmt: skip
                        for ob in observers:
                            ob.on_step(data)
                    x = x_next
                    k += 1
                    steps_run = k
        if stop or k == block_end:
            judged = copy.deepcopy(monitor) if stop_on_violation else None
            hit = monitor_block(scenario, monitor, series, w2, singular, block0, steps_run)
            if hit is not None and judged is not None and block0 + hit + 1 < steps_run:
                # the run stops at its first violation: it counts (and is judged on) the
                # steps up to it, not the rest of the compiled block it was found in
                steps_run = block0 + hit + 1
                monitor = judged
                monitor_block(scenario, monitor, series, w2, singular, block0, steps_run)
            block0 = steps_run
            if progress is not None:
                progress(steps_run, n_steps)
            if stop or (hit is not None and stop_on_violation):
                break

    wall = time.perf_counter() - wall0
    series.rotor_speed_rad_s[:] = np.sqrt(np.maximum(w2, 0.0))
    est_max, est_rms = estimation_error_summary(
        series.estimation_error_m[:steps_run], monitor.lost_mask(series.t_s[:steps_run])
    )
    return RunResult(
        total_time_s=trajectory.total_time_s,
        dt_s=dt_s,
        n_steps=n_steps,
        steps_run=steps_run,
        noise_free=noise_free,
        first_violation=monitor.first,
        safety=monitor.summary(),
        wall_time_s=wall,
        max_estimation_error_m=est_max,
        rms_estimation_error_m=est_rms,
        series=series.truncate(steps_run) if record else None,
        latency=None if line is None else line.report(fusion),
        changes=[c.to_dict() for c in fusion.changes],
        lost=sorted(
            {c.agent_id for c in fusion.changes if c.kind == "lost"}
            | set(() if faulted is None else faulted.schedule.died_by(steps_run))
        ),
    )


def estimation_error_summary(err_m: np.ndarray, out: np.ndarray) -> tuple[list, list]:
    """Per agent, the largest and the RMS estimation error (K, N) over the steps it was in
    the swarm (not ``out``, not NaN); 0 for an agent never in it."""
    e = np.where(out, np.nan, err_m)
    seen = ~np.isnan(e)
    sq = np.where(seen, e, 0.0)
    n_seen = np.maximum(seen.sum(axis=0), 1)
    return sq.max(axis=0, initial=0.0).tolist(), np.sqrt((sq**2).sum(axis=0) / n_seen).tolist()


def _faulted_step(
    k, x, sc, vehicles, fusion, faulted, monitor, series, w2, singular, desired_all, cert_all,
    trajectory, sigma, sigma_d, observers,
):  # fmt: skip
    """One step of a run with `[[faults]]` (gcs.engine_faults): (next step, next state, stop)."""
    if faulted.begin(k):
        vehicles.use_edges(faulted.plan_edges)
    truth, meas, gone = vehicles.observe(x, sigma, sigma_d)
    if meas is None:  # (a dead vehicle's state is kept as it was: always within reach)
        monitor.flag_divergence(k * sc.dt_s, int(np.argmax(gone)))
        return k, x, True
    if isinstance(meas, dict):  # the numpy backend's, by agent: in row order
        meas = np.concatenate([meas[i] for i in sorted(meas)], axis=1)
    rows = meas
    y, mask, heard = faulted.deliver(fusion, rows)
    n_changes = len(fusion.changes)
    out = fusion.step(k, y, mask, heard=heard)
    for c in fusion.changes[n_changes:]:
        monitor.note_change(c.kind, c.agent_id - 1, c.t_s)
    if fusion.replanned_from is not None and fusion.replanned_from == k + 1:
        _replan_series(fusion, trajectory, desired_all, cert_all, series, k + 1)
    flying = np.flatnonzero(~faulted.dead & fusion.answered)
    escaped = escaped_agent(out, flying)
    if escaped is not None:
        monitor.flag_divergence(k * sc.dt_s, escaped)
        return k, x, True
    flown = faulted.flown(k, out, fusion)
    inertial = output_derivatives(x, sc.quad)[:, 2:4]
    x_next, w2[k], singular[k] = vehicles.act(x, flown, sigma_d)
    faulted.carry(inertial)
    dead = faulted.dead
    x_next[dead] = x[dead]
    w2[k, dead] = np.nan
    singular[k, dead] = False
    series.pos_true_m[k] = np.where(faulted.gone[:, None], np.nan, x[:, :3])
    series.pos_est_m[k] = out.estimate[:, 0, :].T
    series.euler_rad[k] = x[:, EULER]
    if observers:
        data = StepData(
            k, k * sc.dt_s, rows_to_agents(fusion, y, mask), out, truth, x,
            np.sqrt(np.maximum(w2[k], 0.0)), desired_all[k],
        )  # fmt: skip
        for ob in observers:
            ob.on_step(data)
    return k + 1, x_next, False


def rows_to_agents(fusion: FusionCenter, y: np.ndarray, mask: np.ndarray) -> dict:
    """The measurements that arrived, by agent, in the (orders, rows, 3) layout."""
    return {
        i: y[:, :, r].transpose(1, 2, 0)
        for i, r in enumerate(fusion.rows)
        if r.size and mask[r].all()
    }


def _replan_series(fusion, trajectory, desired_all, cert_all, series, k0: int) -> None:
    """A "hold" changed the plan from step k0: the desired positions and the certificate."""
    h = fusion.h
    desired_all[k0:] = np.einsum("nl,kal->kna", h, fusion.lead_all[k0:, :, 0, :])
    series.pos_desired_m[k0:] = desired_all[k0:]
    d_min = reference_min_distance_m(fusion.scenario.ref_xy_m)
    q = trajectory.q_derivatives_many(fusion.plan_time_s[k0:])[:, 0]
    cert_all[k0:] = certificate_margin_m(q, d_min)
    series.certificate_m[k0:] = cert_all[k0:]


def _by_agent(fusion: FusionCenter, meas: dict[int, np.ndarray] | np.ndarray) -> dict:
    """Measurements by agent index, whichever form the backend produced."""
    if isinstance(meas, dict):
        return meas
    return {i: meas[:, rows, :] for i, rows in enumerate(fusion.row_slices)}


def monitor_block(
    scenario: Scenario,
    monitor: SafetyMonitor,
    series: RunSeries,
    w2: np.ndarray,
    singular: np.ndarray,
    a: int,
    b: int,
) -> int | None:
    """Derived errors for steps [a, b) and the safety monitors on them."""
    if b <= a:
        return None
    sl = slice(a, b)
    pos = series.pos_true_m[sl]
    series.tracking_error_m[sl] = np.linalg.norm(pos - series.pos_desired_m[sl], axis=2)
    series.estimation_error_m[sl] = np.linalg.norm(series.pos_est_m[sl] - pos, axis=2)
    flat = pos.reshape(-1, 3)
    if scenario.obstacles:
        clear = np.min([ob.distance_m(flat) for ob in scenario.obstacles], axis=0)
    else:
        clear = np.full(len(flat), np.inf)
    clear = clear.reshape(pos.shape[:2])
    series.obstacle_clearance_m[sl] = clear.min(axis=1)
    hit = monitor.observe(
        series.t_s[sl],
        series.tracking_error_m[sl],
        w2[sl],
        singular[sl],
        pos,
        clear,
        series.certificate_m[sl],
    )
    series.min_separation_m[sl] = monitor.block_separation_m
    return hit
