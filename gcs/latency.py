"""Deterministic link latency in whole steps, and the in-process engine's delay line.

`[latency]` (`gcs.scenario.LatencySpec`) delays every datagram between a vehicle and the
fusion center by one_way_ms + U(−jitter_ms, jitter_ms), drawn from the run's seed. A datagram
sent at step k with delay d s is first usable at step k + ⌈d / Δt⌉ (it lands during that
many steps: at Δt = 10 ms, 20 ± 5 ms gives 2 or 3 steps; 0 ms gives the paper's same-step
loop). One draw per vehicle, step and direction (`delay_steps`), so a run is repeatable.

`DelayLine` is what the links do to the closed loop: step k's measurements reach the fusion
center at their arrival steps (`deliver_up`), and each vehicle flies, at step k, on the newest
answer that has reached it (`send_down` / `deliver_down`), valid for an earlier step: carried
to now when the scenario compensates (`vehicle_sim.dead_reckoning`), as it is if not. The
engine flies its vehicles so (`flown`); the lockstep SITL's fusion center keeps the same line
and sends each vehicle the answer that has reached it, which the vehicle carries itself.
"""

from __future__ import annotations

from collections import defaultdict
from typing import TYPE_CHECKING

import numpy as np

from gcs.scenario import LatencySpec
from mavwire.codec import to_wire_precision
from vehicle_sim.dead_reckoning import InertialHistory, carry_estimate, taylor

if TYPE_CHECKING:
    from gcs.fusion import FusionCenter

#: the latency draws' own stream beside the vehicles' (`vehicle_generators`)
LATENCY_STREAM = 0x1A7E


def delay_steps(
    spec: LatencySpec, dt_s: float, seed: int, n_steps: int, n_agents: int
) -> np.ndarray:
    """(2, n_steps, n_agents) whole-step delays: [0] vehicle → fusion center, [1] back. Each
    direction draws from its own stream, step by step, so that step k's delays are the same
    in a run of any length (every T* candidate sees the same links)."""
    u = np.stack([
        np.random.default_rng([seed, LATENCY_STREAM, way]).uniform(-1.0, 1.0, (n_steps, n_agents))
        for way in (0, 1)
    ])  # fmt: skip
    delay_s = np.maximum(spec.one_way_ms + spec.jitter_ms * u, 0.0) * 1e-3
    return np.ceil(delay_s / dt_s - 1e-9).astype(np.int64)  # 20 ms / 10 ms is 2 steps, not 3


def measurements_by_agent(
    fusion: FusionCenter, y: np.ndarray, mask: np.ndarray
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """The (n_orders, rows, 3) measurement of every agent with a row in (y, mask) of one step,
    and, for those with only some of their rows (a follower whose in-neighbour fell silent),
    which: what `deliver_up` takes, from a step gathered off the wire or a log."""
    taken, partial = {}, {}
    for i, r in enumerate(fusion.row_slices):
        have = mask[r]
        if have.any():
            taken[i] = y[:, :, r].transpose(1, 2, 0)
            if not have.all():
                partial[i] = have.copy()
    return taken, partial


def _rows(
    fusion: FusionCenter, agent: int, z: np.ndarray, have: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """An agent's measurement z (n_orders, rows, 3) as C0 rows and their values (3, n_orders,
    rows), only the rows it has (`have`; None: all), as `FusionCenter.put` lays them out."""
    rows = fusion.rows[agent]
    if have is None:
        return rows, z.transpose(2, 0, 1)
    return rows[have], z[:, have, :].transpose(2, 0, 1)


def max_delay_steps(spec: LatencySpec, dt_s: float) -> int:
    """The most whole steps a datagram can be delayed by (`delay_steps`' largest value)."""
    return int(np.ceil((spec.one_way_ms + spec.jitter_ms) * 1e-3 / dt_s - 1e-9))


class DelayLine:
    """The links of one engine run, both ways, with their step delays (`delay_steps`).

    Until a vehicle's first answer reaches it, it flies on what it was told at launch: hold
    its start position (`start_m`, at rest), which is also its estimate of itself."""

    def __init__(
        self, spec: LatencySpec, delays: np.ndarray, start_m: np.ndarray, dt_s: float
    ) -> None:
        self.spec = spec
        self.delays = delays
        self.dt_s = dt_s
        n = start_m.shape[0]
        # arrival step -> (step taken, agent, measurement, the rows it has; None: all)
        self._up: defaultdict[int, list[tuple]] = defaultdict(list)
        self._filtered_up = np.full(n, -1)  # uncompensated: the newest step filtered, per agent
        self.stale_measurements = 0  # uncompensated: overtaken by a newer one, dropped
        self._down: defaultdict[int, list[tuple[int, int]]] = defaultdict(list)
        self._answers: dict[int, tuple] = {}  # step -> (ref, fb_pos_m, fb_vel_m_s, p_diag)
        # the newest answer each vehicle has: the step it is valid for, setpoint, estimate
        self.valid_step = np.zeros(n, dtype=np.int64)
        self.ref = np.zeros((n, 5, 3))
        self.ref[:, 0] = to_wire_precision(start_m)
        self.fb_pos_m = self.ref[:, 0].copy()
        self.fb_vel_m_s = np.zeros((n, 3))
        self.p_diag = np.zeros((3, 4, n))
        self.stale_answers = 0  # overtaken on the way by a newer one
        self.inertial = InertialHistory(int(delays[1].max(initial=0)), n)

    def send_up(
        self,
        k: int,
        measurements: dict[int, np.ndarray],
        partial: dict[int, np.ndarray] | None = None,
    ) -> None:
        """Step k's measurements by agent index (n_orders, rows, 3); `partial`: for an agent
        with only some of its rows, which (bool per row)."""
        d = self.delays[0, k]
        for agent, z in measurements.items():
            have = None if partial is None else partial.get(agent)
            self._up[k + int(d[agent])].append((k, agent, np.array(z), have))

    def arrivals(self, k: int) -> list[tuple]:
        """(step taken, agent, measurement, its rows or None) of everything reaching the
        fusion center at k."""
        return self._up.pop(k, [])

    def deliver_up(
        self,
        fusion: FusionCenter,
        k: int,
        measurements: dict[int, np.ndarray],
        partial: dict[int, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Step k's measurements by agent onto the uplinks; what reaches the fusion center at
        k, as the (y, mask) of its step k. Compensating, a late one goes to its own step
        (`FusionCenter.put_late_rows`); if not, each agent's newest one is filtered now, as if
        it were of step k, and one older than what was filtered of that agent already is
        dropped (`stale_measurements`). The engine, the lockstep SITL and the replay of
        their logs all take this way."""
        self.send_up(k, measurements, partial)
        y, mask = fusion.empty_measurements()
        newest: dict[int, tuple] = {}
        for j, agent, z, have in self.arrivals(k):
            if self.spec.compensate:
                rows, values = _rows(fusion, agent, z, have)
                if j == k:
                    y[:, :, rows] = values
                    mask[rows] = True
                else:
                    fusion.put_late_rows(j, rows, values)
            elif j < self._filtered_up[agent]:
                self.stale_measurements += 1
            elif agent not in newest or j > newest[agent][0]:
                newest[agent] = (j, z, have)
        for agent, (j, z, have) in newest.items():
            rows, values = _rows(fusion, agent, z, have)
            y[:, :, rows] = values
            mask[rows] = True
            self._filtered_up[agent] = j
        return y, mask

    def send_down(
        self,
        k: int,
        ref: np.ndarray,
        fb_pos_m: np.ndarray,
        fb_vel_m_s: np.ndarray,
        p_diag: np.ndarray | None = None,
    ) -> None:
        """The fusion center's answer of step k (already at wire precision), to every vehicle;
        p_diag (3, 4, N), the posterior variances its ODOMETRY reports (the SITL's)."""
        self._answers[k] = (ref, fb_pos_m, fb_vel_m_s, p_diag)
        d = self.delays[1, k]
        for agent in range(len(d)):
            self._down[k + int(d[agent])].append((k, agent))

    def deliver_down(self, k: int) -> None:
        """The answers reaching their vehicles at step k: each vehicle keeps the newest it has
        (`valid_step`, `ref`, `fb_pos_m`, `fb_vel_m_s`, `p_diag`); an older one that arrives
        after a newer one is counted and dropped."""
        for j, agent in self._down.pop(k, []):
            if j < self.valid_step[agent]:
                self.stale_answers += 1
                continue
            ref, pos, vel, p_diag = self._answers[j]
            self.valid_step[agent] = j
            self.ref[agent] = ref[agent]
            self.fb_pos_m[agent], self.fb_vel_m_s[agent] = pos[agent], vel[agent]
            if p_diag is not None:
                self.p_diag[:, :, agent] = p_diag[:, :, agent]
        oldest = int(self.valid_step.min())
        for j in [j for j in self._answers if j < oldest]:
            del self._answers[j]

    def flown(self, k: int, acc_jerk: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What each vehicle flies at step k: setpoint (N, 5, 3), own position and velocity
        estimate (N, 3). acc_jerk (N, 2, 3): each vehicle's inertial data at step k's start."""
        self.deliver_down(k)
        if not self.spec.compensate:
            self.inertial.push(acc_jerk)
            return self.ref, self.fb_pos_m, self.fb_vel_m_s
        age = k - self.valid_step
        ref = taylor(self.ref, age * self.dt_s)
        pos, vel = carry_estimate(
            self.fb_pos_m, self.fb_vel_m_s, self.inertial.recent(), age, self.dt_s
        )
        self.inertial.push(acc_jerk)
        return ref, pos, vel

    def report(self, fusion: FusionCenter) -> dict:
        """The delays drawn (whole steps) and what `fusion` did with the late measurements,
        for the run's result (`RunResult.latency`)."""
        up, down = self.delays
        ms = 1e3 * self.dt_s
        return {
            "history_steps": fusion.history_steps,
            "late_applied": fusion.late_applied,
            "late_dropped": fusion.late_dropped,
            "steps_refiltered": fusion.steps_refiltered,
            "one_way_ms": self.spec.one_way_ms,
            "jitter_ms": self.spec.jitter_ms,
            "compensate": self.spec.compensate,
            "uplink_steps_mean": float(up.mean()) if up.size else 0.0,
            "uplink_steps_max": int(up.max(initial=0)),
            "downlink_steps_mean": float(down.mean()) if down.size else 0.0,
            "downlink_steps_max": int(down.max(initial=0)),
            "round_trip_ms_mean": float((up.mean() + down.mean()) * ms) if up.size else 0.0,
            "stale_answers": self.stale_answers,
            "stale_measurements": self.stale_measurements,
        }
