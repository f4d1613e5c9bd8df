"""A scenario's `[[faults]]` flown by the in-process engine, as the lockstep SITL flies them.

- `vehicle_loss`: at its step the vehicle dies: its true state of that step is the last one
  (its out-neighbours still see it then, as the SITL's dying process has just published it),
  and from that step on it senses, sends and flies no more, out of every check.
- `link_cut`: for its steps the vehicle's radio is quiet both ways. It still senses and flies:
  its measurements do not reach the fusion center, and it flies the last answer it had,
  carried to now (the setpoint along its own derivatives, its own estimate by dead reckoning,
  `vehicle_sim.dead_reckoning`), as a vehicle that hears nothing does.

Each vehicle measures the in-neighbours it was last told (`told`), not the fusion center's
graph: a vehicle cut off when the sets changed keeps its old set until it is heard again and
told anew. The fusion center hears what arrives (`gcs.membership` does the rest).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from estimator.formation import N_LEADERS
from gcs.fusion import FusionCenter, FusionOutput
from gcs.scenario import Scenario
from vehicle_sim.dead_reckoning import taylor


class FaultSchedule:
    """Which vehicles are dead or cut off at each step, from the scenario's faults."""

    def __init__(self, scenario: Scenario, n_steps: int) -> None:
        n = scenario.n_agents
        self.dead_from = np.full(n, n_steps, dtype=np.int64)
        self.cuts: list[tuple[int, int, int]] = []  # (agent index, first step, first after)
        for f in scenario.faults:
            k0, k1 = f.steps(scenario.dt_s)
            if f.kind == "vehicle_loss":
                self.dead_from[f.agent_id - 1] = min(k0, n_steps)
            else:
                self.cuts.append((f.agent_id - 1, k0, k1))

    def dead(self, k: int) -> np.ndarray:
        return self.dead_from <= k

    def died_by(self, steps: int) -> list[int]:
        """Agent ids whose process died within the first `steps` steps."""
        return [int(i) + 1 for i in np.flatnonzero(self.dead_from < steps)]

    def cut(self, k: int) -> np.ndarray:
        out = np.zeros(len(self.dead_from), dtype=bool)
        for i, k0, k1 in self.cuts:
            out[i] |= k0 <= k < k1
        return out


class FaultedSwarm:
    """The engine's side of a faulted run: what each vehicle senses and what reaches the
    fusion center, and what each vehicle flies when no answer reaches it."""

    def __init__(self, scenario: Scenario, fusion: FusionCenter, n_steps: int, start_m) -> None:
        self.sc = scenario
        self.schedule = FaultSchedule(scenario, n_steps)
        n = scenario.n_agents
        self.told = [tuple(s) for s in scenario.graph.in_neighbours]  # what each vehicle knows
        self.plan_edges: tuple[tuple[int, int], ...] | None = None
        self.orders = list(scenario.measured_orders)
        # the last answer each vehicle got: step, setpoint, own estimate carried to now
        self.answer_step = np.full(n, -1, dtype=np.int64)
        self.ref = np.zeros((n, 5, 3))
        self.ref[:, 0] = start_m
        self.pos = np.array(start_m, dtype=float)
        self.vel = np.zeros((n, 3))
        self.dead = np.zeros(n, dtype=bool)
        self.gone = np.zeros(n, dtype=bool)
        self.cut = np.zeros(n, dtype=bool)

    def edges(self, dead: np.ndarray, gone: np.ndarray) -> tuple[tuple[int, int], ...]:
        """What the living vehicles sense: each its told in-neighbours still there."""
        n = self.sc.n_agents
        return tuple(
            (i, j) for i in range(N_LEADERS, n) if not dead[i] for j in self.told[i] if not gone[j]
        )

    def begin(self, k: int) -> bool:
        """Step k's dead and cut vehicles; True if the sensing plan changed."""
        self.dead = self.schedule.dead(k)
        self.gone = self.schedule.dead(k - 1)  # died before this step: nothing to see
        self.cut = self.schedule.cut(k)
        edges = self.edges(self.dead, self.gone)
        changed = edges != self.plan_edges
        self.plan_edges = edges
        return changed

    def deliver(
        self, fusion: FusionCenter, meas: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """meas (orders, 3 + len(plan_edges), 3), rows as sensed → the fusion center's
        (y, mask) (what reached it, in its graph's rows) and whom it heard."""
        y, mask = fusion.empty_measurements()
        reach = ~self.dead & ~self.cut
        for i in range(N_LEADERS):
            if reach[i] and fusion.alive[i]:
                y[:, :, i] = meas[:, i, :].T
                mask[i] = True
        for r, (i, j) in enumerate(self.plan_edges, start=N_LEADERS):
            row = fusion.edge_row.get((i, j)) if reach[i] else None
            if row is not None:
                y[:, :, row] = meas[:, r, :].T
                mask[row] = True
        return y, mask, reach

    def tell(self, fusion: FusionCenter) -> None:
        """Every follower the fusion center reaches (in its graph, radio up; answered or only
        taken back) learns its in-neighbours if they are not what it last learnt (SITL:
        MQS_NEIGHBOURS with this step's answer); it measures them from the next step on."""
        reach = ~self.dead & ~self.cut & fusion.alive
        for i in range(N_LEADERS, self.sc.n_agents):
            if reach[i]:
                self.told[i] = fusion.graph.in_neighbours[i]

    def flown(self, k: int, out: FusionOutput, fusion: FusionCenter) -> FusionOutput:
        """`out` with what each vehicle flies at step k: its answer if one reached it, else
        its last one carried to now (then `carry` moves every own estimate on one step)."""
        answered = ~self.dead & ~self.cut & fusion.answered
        self.tell(fusion)
        a = np.flatnonzero(answered)
        self.answer_step[a] = k
        self.ref[a] = out.ref[a]
        self.pos[a] = out.fb_pos_m[a]
        self.vel[a] = out.fb_vel_m_s[a]
        ref = self.ref.copy()
        quiet = np.flatnonzero(~answered)
        if quiet.size:
            age = (k - self.answer_step[quiet]) * self.sc.dt_s
            ref[quiet] = taylor(self.ref[quiet], age)
        pos, vel = self.pos.copy(), self.vel.copy()
        return dataclasses.replace(out, ref=ref, fb_pos_m=pos, fb_vel_m_s=vel)

    def carry(self, acc_jerk: np.ndarray) -> None:
        """Every vehicle's own estimate moved on one step by dead reckoning on its acceleration
        and jerk at the step's start, acc_jerk (N, 2, 3) (exact for constant jerk over the
        step, as `vehicle_sim.dead_reckoning.carry_estimate`); an answer replaces it."""
        dt = self.sc.dt_s
        h2, h3 = dt * dt / 2.0, dt * dt * dt / 6.0
        acc, jerk = acc_jerk[:, 0], acc_jerk[:, 1]
        self.pos = self.pos + self.vel * dt + acc * h2 + jerk * h3
        self.vel = self.vel + acc * dt + jerk * h2
