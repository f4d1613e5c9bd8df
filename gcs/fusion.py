"""The fusion center's per-step logic, shared by the in-process engine and the SITL process.

Each step it (1) gathers the measurements that arrived into the filter's measurement array,
(2) runs the Kalman filter, (3) computes every vehicle's setpoint: leaders fly the planned
homogeneous-transformation trajectory, followers fly Σ α_ij x̂_j built from the *estimated*
leader states (the paper's follower law), and (4) hands every vehicle its own estimated position
and velocity, which is what its controller feeds back (followers have no GPS).

The fusion center never sees ground truth; it only sees measurements.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numba import njit

from estimator.filters import make_filter
from estimator.formation import N_LEADERS
from estimator.graph import MeasurementGraph
from estimator.network import NetworkModel, build_network
from gcs.membership import SwarmChange, held_plan
from gcs.planning.trajectory import LeaderTrajectory
from gcs.scenario import Scenario
from mavwire.codec import ABSURD_LIMIT

# A vehicle taken back after it was lost: its estimate's σ (m, m/s, …), so that its first
# measurements decide it (the prior keeps a weight of ~R/σ² = 1e-6)
REJOIN_SIGMA_M = 100.0
# What the wire carries per derivative order (m … m/s⁴): the codec's limits, as one array
WIRE_LIMITS = np.asarray(ABSURD_LIMIT, dtype=np.float64)


@dataclass(frozen=True)
class FusionOutput:
    """What one fusion step produced. Arrays are already rounded to wire precision where they
    will cross the wire (ref, fb_pos_m, fb_vel_m_s), so both engines hand vehicles the same bits.
    """

    step: int
    t_s: float
    estimate: np.ndarray  # (3, 4, N) posterior, full precision
    p_diag: np.ndarray  # (3, 4, N) posterior covariance diagonal
    ref: np.ndarray  # (N, 5, 3) setpoint orders 0..4, ENU
    fb_pos_m: np.ndarray  # (N, 3) each vehicle's own estimated position
    fb_vel_m_s: np.ndarray  # (N, 3) each vehicle's own estimated velocity
    lead: np.ndarray  # (3, 5, 3) planned leader reference at t_s


def initial_estimate(lead0: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The filter's starting point (3, 4, N): the swarm hovering at rest on the planned desired
    configuration, from the leaders' reference at t = 0, lead0 (3, 5, 3).

    Only positions come from the plan: the quintic's jerk jumps from 0 to 60·Δ/T_1³ at t = 0,
    while the vehicles start hovering with zero velocity, acceleration and jerk.
    """
    x0 = np.zeros((3, 4, h.shape[0]))
    x0[:, 0, :] = lead0[:, 0, :] @ h.T
    return x0


@njit(cache=True)
def setpoints_kernel(x, lead, alpha):  # pragma: no cover - compiled
    """Every vehicle's setpoint (N, 5, 3) and own estimated position and velocity (2, N, 3),
    rounded to the wire's float32. Leaders: the plan, orders 0..4. Followers: Σ_j α_ij x̂_j
    over the *estimated* leaders for orders 0..3, the planned leaders' snap for order 4.
    x (3, 4, N) estimate, lead (3, 5, 3) plan, alpha (N − 3, 3). One compiled pass: the
    numpy version spent most of its time in call overhead."""
    n = x.shape[2]
    ref = np.empty((n, 5, 3))
    own = np.empty((2, n, 3))
    for a in range(3):
        for i in range(3):
            for o in range(5):
                ref[i, o, a] = np.float32(lead[a, o, i])
        for f in range(n - 3):
            w0, w1, w2 = alpha[f, 0], alpha[f, 1], alpha[f, 2]
            for o in range(4):
                ref[3 + f, o, a] = np.float32(w0 * x[a, o, 0] + w1 * x[a, o, 1] + w2 * x[a, o, 2])
            ref[3 + f, 4, a] = np.float32(
                w0 * lead[a, 4, 0] + w1 * lead[a, 4, 1] + w2 * lead[a, 4, 2]
            )
        for i in range(n):
            own[0, i, a] = np.float32(x[a, 0, i])
            own[1, i, a] = np.float32(x[a, 1, i])
    return ref, own


@njit(cache=True)
def first_beyond_wire(ref, pos_m, vel_m_s, limits):  # pragma: no cover - compiled
    """The lowest vehicle index whose setpoint ref (N, 5, 3) or own estimated position and
    velocity (N, 3 each) is non-finite or beyond the wire's limits (per order, `WIRE_LIMITS`);
    −1 if none is. Such a step cannot be sent: the closed loop diverged, and both engines end
    the run there (the truth's own check comes first, in the vehicles' `observe`)."""
    for i in range(ref.shape[0]):
        for a in range(3):
            for o in range(ref.shape[1]):
                if not abs(ref[i, o, a]) <= limits[o]:  # NaN fails too
                    return i
            if not (abs(pos_m[i, a]) <= limits[0] and abs(vel_m_s[i, a]) <= limits[1]):
                return i
    return -1


def escaped_agent(out: FusionOutput, agents: np.ndarray | None = None) -> int | None:
    """The lowest 0-based agent (among `agents`, default all) whose setpoint or own estimate
    of this step the wire cannot carry (`first_beyond_wire`), or None."""
    if agents is None:
        i = first_beyond_wire(out.ref, out.fb_pos_m, out.fb_vel_m_s, WIRE_LIMITS)
        return None if i < 0 else int(i)
    a = np.asarray(agents, dtype=np.int64)
    i = first_beyond_wire(out.ref[a], out.fb_pos_m[a], out.fb_vel_m_s[a], WIRE_LIMITS)
    return None if i < 0 else int(a[i])


@dataclass
class _Filtered:
    """One step of the fusion center's history: the filter's state before it, and the
    measurements it was filtered with (late ones are added, and the step filtered again)."""

    step: int
    before: dict
    y: np.ndarray  # (3, n_orders, m0)
    mask: np.ndarray  # (m0,) rows in


class FusionCenter:
    """Runs the network Kalman filter and produces setpoints; one instance per run.

    history_steps > 0: the last that many steps are kept (`put_late`): a measurement that
    arrives after its step was filtered is filtered at its own step, and the steps since are
    filtered again, so the estimate of now holds everything that has arrived (docs/wire.md,
    "Latency"). A measurement older than the history is counted in `late_dropped`."""

    def __init__(
        self,
        scenario: Scenario,
        trajectory: LeaderTrajectory,
        n_steps: int,
        history_steps: int = 0,
    ) -> None:
        self.scenario = scenario
        self.trajectory = trajectory
        self.n_steps = n_steps
        # the planned leader input for every step, computed once: (K, 3, 5, 3)
        self.lead_all = trajectory.leader_reference_many(np.arange(n_steps) * scenario.dt_s)
        self.h = np.asarray(scenario.formation.H)  # (N, 3)
        self.alpha = np.asarray(scenario.formation.alpha)  # (N-3, 3)
        self.n_agents = scenario.formation.n_agents
        self.n_orders = len(scenario.measured_orders)
        self._use_graph(scenario.graph)
        x0 = initial_estimate(self.lead_all[0], self.h)
        self.filter = make_filter(self.model, scenario.dt_s, scenario.filter, x0)
        # load the compiled pass now: inside step 0 its first call (0.66 s here) would stall a
        # real-time run while the vehicles fly on
        ref0, own0 = setpoints_kernel(x0, self.lead_all[0], self.alpha)
        first_beyond_wire(ref0, own0[0], own0[1], WIRE_LIMITS)
        self._lead_prev: np.ndarray | None = None
        self.history_steps = int(history_steps)
        self._history: deque[_Filtered] = deque()
        self._rerun_from: int | None = None
        self.late_applied = 0  # agents' measurements filtered at their own, earlier step
        self.late_dropped = 0  # arrived after their step left the history
        self.steps_refiltered = 0
        # who is in the swarm (gcs.membership): only watched when a caller says who it heard
        self.alive = np.ones(self.n_agents, dtype=bool)
        self.silent_steps = np.zeros(self.n_agents, dtype=np.int64)
        self.changes: list[SwarmChange] = []
        self.rejoining = np.zeros(self.n_agents, dtype=bool)  # back, not yet measured
        self._pending_diff: dict = {}
        self.lost_leaders: set[int] = set()  # 0-based; their plan stands in for them
        self.plan_time_s = np.arange(n_steps) * scenario.dt_s  # σ(t): warped by a "hold"
        self.replanned_from: int | None = None  # first step whose plan a "hold" changed

    def _use_graph(self, graph: MeasurementGraph) -> None:
        """Measure by `graph` from now on: the network model and the row bookkeeping."""
        sc = self.scenario
        self.graph = graph
        self.model: NetworkModel = build_network(sc.formation, graph, sc.gains, sc.measured_orders)
        self.n_rows = graph.n_rows
        self.rows = [np.asarray(graph.rows_of(i), dtype=np.int64) for i in range(self.n_agents)]
        # the same rows as slices where they are consecutive (they are, in C0's order):
        # a slice gives a view, ~100× cheaper than indexing with a list
        self.row_slices = [
            slice(int(r[0]), int(r[-1]) + 1) if r.size and (np.diff(r) == 1).all() else r
            for r in self.rows
        ]
        self.edge_row = {e: N_LEADERS + r for r, e in enumerate(graph.edges)}
        self.all_rows = np.ones(self.n_rows, dtype=bool)
        self.all_rows.setflags(write=False)

    def empty_measurements(self) -> tuple[np.ndarray, np.ndarray]:
        """A zeroed measurement array (3, n_orders, m0) and an all-missing row mask."""
        return (
            np.zeros((3, self.n_orders, self.n_rows)),
            np.zeros(self.n_rows, dtype=bool),
        )

    def put(self, y: np.ndarray, mask: np.ndarray, agent: int, z: np.ndarray) -> None:
        """Place agent `agent`'s measurement `z` (n_orders, rows, 3) into y and mark it."""
        rows = self.rows[agent]
        y[:, :, rows] = z.transpose(2, 0, 1)
        mask[rows] = True

    def assemble(self, measurements: Mapping[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Measurements by agent index → (y, mask) for the filter."""
        y, mask = self.empty_measurements()
        for agent, z in measurements.items():
            self.put(y, mask, agent, z)
        return y, mask

    def put_late(self, step: int, agent: int, z: np.ndarray) -> bool:
        """Agent `agent`'s measurement z (n_orders, rows, 3) of an already filtered `step`:
        kept for filtering at that step with the next `step` call if the step is still in the
        history (True), else counted in `late_dropped` (False)."""
        return self.put_late_rows(step, self.rows[agent], z.transpose(2, 0, 1)) == "applied"

    def put_late_rows(self, step: int, rows: np.ndarray, values: np.ndarray) -> str:
        """C0 rows' values (3, n_orders, len(rows)) of an already filtered `step`: "applied"
        (filtered at that step with the next `step` call), "duplicate" (those rows are in
        already) or "dropped" (older than the history, counted in `late_dropped`)."""
        hist = self._history
        if not hist or not hist[0].step <= step <= hist[-1].step:
            self.late_dropped += 1
            return "dropped"
        slot = hist[step - hist[0].step]
        if slot.mask[rows].all():
            return "duplicate"
        slot.y[:, :, rows] = values
        slot.mask[rows] = True
        self.late_applied += 1
        if self._rerun_from is None or step < self._rerun_from:
            self._rerun_from = step
        return "applied"

    def _refilter(self) -> None:
        """Filter again from the earliest step that got a late measurement up to the last one
        filtered, from the filter's state before it."""
        hist = self._history
        i0 = self._rerun_from - hist[0].step
        self._rerun_from = None
        self.filter.restore(hist[i0].before)
        for i in range(i0, len(hist)):
            slot = hist[i]
            slot.before = self.filter.checkpoint()
            lead_prev = self.lead_all[slot.step - 1] if slot.step > 0 else None
            self.filter.step(lead_prev, slot.y, slot.mask)
            self.steps_refiltered += 1

    def advance_to(self, k: int) -> None:
        """Steps before k were taken outside `step` (`gcs.compiled_loop`, with the filter told
        through `commit_fixed_steps`): the next `step` is k."""
        self._lead_prev = self.lead_all[k - 1]

    def step(
        self,
        k: int,
        y: np.ndarray,
        mask: np.ndarray | None,
        heard: np.ndarray | None = None,
    ) -> FusionOutput:
        """Filter step k (time k·Δt) on the rows that arrived (mask; None: all of them), then
        every vehicle's setpoint.

        heard (N,) bool: the vehicles heard this step; with it, a vehicle silent for the
        scenario's `loss_timeout_steps` is lost, and a lost one heard again is taken back
        (gcs.membership): `answered` says whom this step's setpoints are for. None: nobody
        is watched.

        Steps must come in order 0, 1, 2, … (the filter predicts with step k−1's input)."""
        t_s = k * self.scenario.dt_s
        if heard is not None and not self.alive.all():
            # a lost leader's row is still in C0: what it sends is not used until it is back
            mask = self.all_rows.copy() if mask is None else np.array(mask)
            for i in np.flatnonzero(~self.alive):
                mask[self.rows[i]] = False
        if self.history_steps:
            if self._rerun_from is not None:
                self._refilter()
            keep = _Filtered(
                k,
                self.filter.checkpoint(),
                np.array(y),
                self.all_rows.copy() if mask is None else np.array(mask),
            )
            self._history.append(keep)
            if len(self._history) > self.history_steps:
                self._history.popleft()
        x = self.filter.step(self._lead_prev, y, mask)  # a fresh (3, 4, N) array
        if heard is not None:
            self._membership(k, mask, np.asarray(heard, dtype=bool))
        lead = self.lead_all[k]
        flown = x
        if self.lost_leaders:  # a lost leader's plan stands in for its estimate
            flown = x.copy()
            for j in self.lost_leaders:
                flown[:, :, j] = lead[:, :4, j]
        ref, own = setpoints_kernel(flown, lead, self.alpha)
        self._lead_prev = lead
        return FusionOutput(
            step=k,
            t_s=t_s,
            estimate=x,
            p_diag=self.filter.p_diag,
            ref=ref,
            fb_pos_m=own[0],
            fb_vel_m_s=own[1],
            lead=lead,
        )

    # ----- membership (gcs.membership) ---------------------------------------------------
    @property
    def answered(self) -> np.ndarray:
        """(N,) bool: the vehicles this step's setpoints are for (in the swarm, and not
        rejoining: a vehicle taken back is answered once its first measurement is filtered)."""
        return self.alive & ~self.rejoining

    def _membership(self, k: int, mask: np.ndarray | None, heard: np.ndarray) -> None:
        """Step k's losses and rejoins, and the graph re-selected for them (callers tell each
        vehicle its new neighbours: `graph`)."""
        spec = self.scenario.membership
        events: list[tuple[str, int]] = []
        for i in np.flatnonzero(self.rejoining):
            rows = self.rows[i]
            if mask is None or (rows.size and mask[rows].any()):
                self.rejoining[i] = False  # its measurement is in this step's estimate
                events.append(("rejoined", int(i)))
        back = np.flatnonzero(~self.alive & heard)
        self.silent_steps[heard] = 0
        self.silent_steps[~heard & self.alive] += 1
        lost = np.flatnonzero(self.alive & (self.silent_steps >= spec.loss_timeout_steps))
        for i in lost:
            self.alive[i] = False
            self.rejoining[i] = False
            events.append(("lost", int(i)))
        for i in back:  # in the graph again, its estimate forgotten: answered once measured
            self.alive[i] = True
            self.rejoining[i] = True
        if back.size or lost.size:
            self._reselect(back)
        for kind, i in events:
            self._record(k, kind, i)

    def _reselect(self, back: np.ndarray) -> None:
        """The graph among the living, the filter re-formed for it (rejoining agents'
        estimates forgotten), and what changed for each follower, for the record."""
        before = self.graph
        graph = before.among(self.alive, reselect=self.scenario.membership.reselect)
        self._use_graph(graph)
        self.filter = self.filter.remodel(self.model)
        for i in back:
            self.filter.forget_agent(int(i), REJOIN_SIGMA_M)
        self._history.clear()  # its rows are the old graph's
        self._rerun_from = None
        self._pending_diff.update(
            {
                i + 1: (
                    tuple(j + 1 for j in before.in_neighbours[i]),
                    tuple(j + 1 for j in graph.in_neighbours[i]),
                )
                for i in range(N_LEADERS, self.n_agents)
                if self.alive[i]
                and i not in back
                and graph.in_neighbours[i] != before.in_neighbours[i]
            }
        )

    def _record(self, k: int, kind: str, i: int) -> None:
        """A change of step k into `changes`, with what the re-selection did (once a step)."""
        policy = self._leader_policy(k, kind, i) if i < N_LEADERS else None
        diff, self._pending_diff = self._pending_diff, {}
        unanchored = tuple(a + 1 for a in self.graph.unanchored)
        self.changes.append(
            SwarmChange(kind, i + 1, k, k * self.scenario.dt_s, diff, unanchored, policy)
        )

    def _leader_policy(self, k: int, kind: str, i: int) -> str:
        """A leader lost or back: its plan stands in for it while it is lost; "hold" brings
        the whole formation to rest along its path from the first loss on."""
        spec = self.scenario.membership
        if kind == "rejoined":
            self.lost_leaders.discard(i)
            return spec.lost_leader
        self.lost_leaders.add(i)
        if spec.lost_leader == "hold" and self.replanned_from is None and k + 1 < self.n_steps:
            lead, plan_t = held_plan(
                self.trajectory, k, self.n_steps, self.scenario.dt_s, spec.hold_stop_s
            )
            self.lead_all[k + 1 :], self.plan_time_s[k + 1 :] = lead, plan_t
            self.replanned_from = k + 1
        return spec.lost_leader
