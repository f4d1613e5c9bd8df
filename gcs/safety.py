"""Safety monitors: the paper's two conditions and the collision checks around them.

The paper requires, for every agent i, rotor j and time t ≥ t0,
  (5)  0 < ω_r,ij(t) ≤ ω_max            (rotor speeds bounded)
  (6)  ‖r_i(t) − r_i,d(t)‖ < δ           (tracking error bounded)
and, for collision avoidance under a homogeneous transformation, every pairwise distance is at
least σ_min(Q(t))·d_min of the reference configuration, so σ_min(Q(t))·d_min > 2(δ + ε)
certifies no collision while (6) holds. We check that certificate a priori, and also monitor
the actual minimum inter-agent distance (> 2ε) and the obstacle clearance (> ε).

A monitor is fed one step at a time and keeps per-agent maxima and the first violation; it
never stops the run itself (the engine decides).

A vehicle *lost* mid-run (its process died; the fusion center heard nothing within its loss
timeout) is not a violation of its own: from its loss on it is left out of every check (its
truth is unknown), and `LostVehicle` records when it was lost and what that did to the
measurement graph of the survivors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from estimator.graph import MeasurementGraph, unanchored_agents

if TYPE_CHECKING:
    from gcs.scenario import Scenario

#: condition names, as they appear in results, logs and the CLI
ROTOR = "rotor_speed"
TRACKING = "tracking_error"
SEPARATION = "separation"
OBSTACLE = "obstacle_clearance"
CERTIFICATE = "certificate"
SINGULAR = "singularity"
DIVERGED = "diverged"
CONDITIONS = (ROTOR, TRACKING, SEPARATION, OBSTACLE, CERTIFICATE, SINGULAR, DIVERGED)
LOST = "lost"  # a vehicle that fell silent: reported apart from the conditions above

#: exit statuses of a run (`mqs run`, `mqs gcs`); 2 is bad input, 130 Ctrl-C
EXIT_SAFE = 0
EXIT_UNSAFE = 1  # a condition above failed (the run may have ended early: `diverged`)
EXIT_LOST = 3  # safe among the survivors, but a vehicle was lost
EXIT_STOPPED = 4  # the SITL could not finish (a process died with --stop-on-loss, a timeout)


def exit_status(feasible: bool, n_lost: int) -> int:
    """The exit status of a finished run."""
    if not feasible:
        return EXIT_UNSAFE
    return EXIT_LOST if n_lost else EXIT_SAFE


@dataclass(frozen=True)
class Violation:
    """The first time a condition failed: which agent (id, 1-based; 0 = the whole swarm)."""

    condition: str
    agent_id: int
    t_s: float
    value: float
    limit: float
    detail: str = ""

    def describe(self) -> str:
        who = f"agent {self.agent_id}" if self.agent_id else "swarm"
        extra = f" ({self.detail})" if self.detail else ""
        return (
            f"{self.condition} violated by {who} at t = {self.t_s:.2f} s: "
            f"value {self.value:.6g}, limit {self.limit:.6g}{extra}"
        )

    def to_dict(self) -> dict:
        return {
            "condition": self.condition,
            "agent_id": self.agent_id,
            "t_s": self.t_s,
            "value": self.value,
            "limit": self.limit,
            "detail": self.detail,
        }


@dataclass(frozen=True)
class LostVehicle:
    """A vehicle lost at ``step`` (t = ``t_s``), agent ids 1-based. ``followers`` lost it as
    an in-neighbour: follower id -> the in-neighbours it still measures. ``unanchored``: the
    survivors left without a chain of measurements to a living leader (the filter only
    predicts them from then on)."""

    agent_id: int
    step: int
    t_s: float
    followers: dict[int, tuple[int, ...]]
    unanchored: tuple[int, ...]

    def describe(self) -> str:
        what = [f"agent {self.agent_id} lost at t = {self.t_s:.2f} s (step {self.step})"]
        for f, left in self.followers.items():
            still = ", ".join(map(str, left)) if left else "nobody"
            what.append(f"follower {f} lost an in-neighbour (still measures {still})")
        if self.unanchored:
            what.append(f"no longer anchored to a leader: {', '.join(map(str, self.unanchored))}")
        return "; ".join(what)

    def to_dict(self) -> dict:
        return {
            "condition": LOST,
            "agent_id": self.agent_id,
            "step": self.step,
            "t_s": self.t_s,
            "followers": {str(f): list(left) for f, left in self.followers.items()},
            "unanchored": list(self.unanchored),
            "detail": self.describe(),
        }


def lost_vehicles(graph: MeasurementGraph, lost_at_step: dict[int, int], dt_s: float) -> list:
    """`LostVehicle` records, in order of loss, for ``lost_at_step`` (agent id -> step); each
    describes the graph with every vehicle lost up to then taken out."""
    out: list[LostVehicle] = []
    gone: set[int] = set()  # 0-based
    n = len(graph.in_neighbours)
    for agent_id, step in sorted(lost_at_step.items(), key=lambda kv: (kv[1], kv[0])):
        a = agent_id - 1
        gone.add(a)
        followers = {
            f + 1: tuple(j + 1 for j in nbrs if j not in gone)
            for f, nbrs in enumerate(graph.in_neighbours)
            if a in nbrs and f not in gone
        }
        edges = [(i, j) for i, j in graph.edges if i not in gone and j not in gone]
        loose = tuple(i + 1 for i in unanchored_agents(n, edges) if i not in gone)
        out.append(LostVehicle(agent_id, int(step), step * dt_s, followers, loose))
    return out


def reference_min_distance_m(ref_xy_m: np.ndarray) -> float:
    """d_min: the smallest pairwise distance of the reference configuration (N,2)."""
    diff = ref_xy_m[:, None, :] - ref_xy_m[None, :, :]
    dist = np.sqrt((diff**2).sum(axis=2))
    np.fill_diagonal(dist, np.inf)
    return float(dist.min())


def certificate_margin_m(q: np.ndarray, d_min_m: float) -> np.ndarray:
    """σ_min(Q)·d_min for Q (..., 3, 3): the guaranteed pairwise distance under the map Q.

    The reference configuration is planar (z = 0), so only Q's first two columns act on it and
    ‖Q(r_i,0 − r_j,0)‖ ≥ σ_min(Q[:, :2])·d_min.
    """
    return np.linalg.svd(q[..., :, :2], compute_uv=False)[..., -1] * d_min_m


@dataclass
class SafetyMonitor:
    """Accumulates the safety conditions over a run; `first` is the first violation or None."""

    n_agents: int
    delta_m: float
    omega_max_rad_s: float
    vehicle_radius_m: float
    d_min_m: float
    max_tracking_error_m: np.ndarray = field(init=False)
    max_rotor_speed_rad_s: np.ndarray = field(init=False)
    min_rotor_speed_sq: np.ndarray = field(init=False)
    min_separation_m: float = field(init=False, default=np.inf)
    min_obstacle_clearance_m: float = field(init=False, default=np.inf)
    min_certificate_m: float = field(init=False, default=np.inf)
    first: Violation | None = field(init=False, default=None)
    block_separation_m: np.ndarray | None = field(init=False, default=None)
    counts: dict[str, int] = field(init=False)
    #: (agent, lost from s, back from s): the stretches each vehicle was out of the checks
    lost_spans: list[tuple[int, float, float]] = field(init=False)
    #: the run's T: the steps after it (the settling tail) also have maxima of their own
    tail_from_s: float = np.inf
    tail_max_tracking_error_m: np.ndarray = field(init=False)
    tail_max_rotor_speed_rad_s: np.ndarray = field(init=False)

    @classmethod
    def for_scenario(cls, scenario: Scenario, d_min_m: float, total_time_s: float) -> SafetyMonitor:
        """The monitor of a run of ``scenario`` whose trajectory ends at ``total_time_s``."""
        sp = scenario.safety
        return cls(
            n_agents=scenario.n_agents,
            delta_m=sp.delta_m,
            omega_max_rad_s=sp.omega_max_rad_s,
            vehicle_radius_m=sp.vehicle_radius_m,
            d_min_m=d_min_m,
            tail_from_s=total_time_s,
        )

    def __post_init__(self) -> None:
        self.lost_spans = []
        self.max_tracking_error_m = np.zeros(self.n_agents)
        self.max_rotor_speed_rad_s = np.zeros(self.n_agents)
        self.tail_max_tracking_error_m = np.zeros(self.n_agents)
        self.tail_max_rotor_speed_rad_s = np.zeros(self.n_agents)
        self.min_rotor_speed_sq = np.full(self.n_agents, np.inf)
        self.counts = dict.fromkeys(CONDITIONS, 0)

    @property
    def separation_limit_m(self) -> float:
        return 2.0 * self.vehicle_radius_m

    @property
    def certificate_limit_m(self) -> float:
        return 2.0 * (self.delta_m + self.vehicle_radius_m)

    def mark_lost(self, agents: Sequence[int], t_s: Sequence[float]) -> None:
        """Leave ``agents`` (0-based) out of every check from ``t_s`` on (lost vehicles; inf:
        never)."""
        ids = np.asarray(agents, dtype=int).tolist()
        for a, t in zip(ids, np.broadcast_to(np.asarray(t_s, dtype=float), len(ids)), strict=True):
            if np.isfinite(t):
                self.note_change("lost", a, float(t))

    def note_change(self, kind: str, agent: int, t_s: float) -> None:
        """A vehicle (0-based) lost at t_s (out of the checks from then; lost already: from
        the earlier time) or rejoined at t_s (in them again from then)."""
        spans = self.lost_spans
        last = next((j for j in range(len(spans) - 1, -1, -1) if spans[j][0] == agent), None)
        open_ = last is not None and spans[last][2] == np.inf
        if kind == "lost":
            if open_:
                spans[last] = (agent, min(spans[last][1], t_s), np.inf)
            else:
                spans.append((agent, t_s, np.inf))
        elif open_:
            spans[last] = (agent, spans[last][1], t_s)

    def lost_mask(self, t_s: np.ndarray) -> np.ndarray:
        """(len(t_s), N): the steps on which each vehicle was out of the checks (lost)."""
        t = np.asarray(t_s, dtype=float)
        out = np.zeros((t.size, self.n_agents), dtype=bool)
        for a, t0, t1 in self.lost_spans:
            out[:, a] |= (t >= t0) & (t < t1)
        return out

    def _flag(self, v: Violation) -> None:
        self.counts[v.condition] += 1
        if self.first is None:
            self.first = v

    def observe(
        self,
        t_s: np.ndarray,
        tracking_error_m: np.ndarray,
        rotor_speed_sq: np.ndarray,
        singular: np.ndarray,
        pos_m: np.ndarray,
        obstacle_clearance_m: np.ndarray,
        certificate_m: np.ndarray,
    ) -> int | None:
        """Feed a block of C consecutive steps; returns the block index of the first step on
        which any condition failed, or None.

        t_s (C,), tracking_error_m (C,N), rotor_speed_sq (C,N,4) (ω², ≤ 0 when infeasible),
        singular (C,N) bool, pos_m (C,N,3) true positions, obstacle_clearance_m (C,N) signed
        distance of every agent to the nearest obstacle, certificate_m (C,) σ_min(Q)·d_min.
        """
        gone = self.lost_mask(t_s)  # (C, N) lost vehicles, left out
        lost = bool(gone.any())
        if lost:  # values that pass every check and move no extremum
            tracking_error_m = np.where(gone, 0.0, tracking_error_m)
            rotor_speed_sq = np.where(gone[:, :, None], np.inf, rotor_speed_sq)
            singular = singular & ~gone
            obstacle_clearance_m = np.where(gone, np.inf, obstacle_clearance_m)
        omega = np.sqrt(np.maximum(rotor_speed_sq, 0.0))
        if lost:
            omega = np.where(gone[:, :, None], 0.0, omega)
        np.maximum(
            self.max_tracking_error_m, tracking_error_m.max(axis=0), out=self.max_tracking_error_m
        )
        np.maximum(
            self.max_rotor_speed_rad_s, omega.max(axis=(0, 2)), out=self.max_rotor_speed_rad_s
        )
        np.minimum(
            self.min_rotor_speed_sq, rotor_speed_sq.min(axis=(0, 2)), out=self.min_rotor_speed_sq
        )
        tail = t_s > self.tail_from_s + 1e-9  # steps after T: the settling tail
        if tail.any():
            np.maximum(self.tail_max_tracking_error_m, tracking_error_m[tail].max(axis=0),
                       out=self.tail_max_tracking_error_m)  # fmt: skip
            np.maximum(self.tail_max_rotor_speed_rad_s, omega[tail].max(axis=(0, 2)),
                       out=self.tail_max_rotor_speed_rad_s)  # fmt: skip
        n = pos_m.shape[1]
        diff = pos_m[:, :, None, :] - pos_m[:, None, :, :]
        dist = np.sqrt(np.einsum("cijk,cijk->cij", diff, diff))
        dist[:, np.arange(n), np.arange(n)] = np.inf
        if lost:
            dist = np.where(gone[:, :, None] | gone[:, None, :], np.inf, dist)
        sep = dist.reshape(len(t_s), -1).min(axis=1)
        self.block_separation_m = sep  # the block's minimum distance per step, for the series
        clear = obstacle_clearance_m.min(axis=1)
        self.min_separation_m = min(self.min_separation_m, float(sep.min()))
        self.min_obstacle_clearance_m = min(self.min_obstacle_clearance_m, float(clear.min()))
        self.min_certificate_m = min(self.min_certificate_m, float(certificate_m.min()))

        bad = {
            TRACKING: (tracking_error_m >= self.delta_m).any(axis=1),
            SINGULAR: singular.any(axis=1),
            ROTOR: ((rotor_speed_sq <= 0.0) | (omega > self.omega_max_rad_s)).any(axis=(1, 2)),
            SEPARATION: sep <= self.separation_limit_m,
            OBSTACLE: clear <= self.vehicle_radius_m,
            CERTIFICATE: certificate_m <= self.certificate_limit_m,
        }
        first_c: int | None = None
        for cond, rows in bad.items():
            self.counts[cond] += int(rows.sum())
            if rows.any():
                c = int(np.argmax(rows))
                first_c = c if first_c is None else min(first_c, c)
        if first_c is None:
            return None
        if self.first is None:
            c = first_c
            t = float(t_s[c])
            for cond, rows in bad.items():  # the order of `bad` ranks conditions on one step
                if rows[c]:
                    self.first = self._describe(
                        cond,
                        t,
                        c,
                        tracking_error_m,
                        rotor_speed_sq,
                        omega,
                        singular,
                        dist,
                        clear,
                        obstacle_clearance_m,
                        certificate_m,
                    )
                    break
        return first_c

    def _describe(self, cond, t, c, track, w2, omega, singular, dist, clear, clear_all, cert):
        if cond == TRACKING:
            i = int(np.argmax(track[c]))
            return Violation(TRACKING, i + 1, t, float(track[c, i]), self.delta_m)
        if cond == SINGULAR:
            i = int(np.argmax(singular[c]))
            return Violation(SINGULAR, i + 1, t, 1.0, 0.0, "attitude or thrust near singular")
        if cond == ROTOR:
            if (w2[c] <= 0.0).any():
                i, j = np.unravel_index(int(np.argmin(w2[c])), w2[c].shape)
                return Violation(
                    ROTOR,
                    int(i) + 1,
                    t,
                    float(w2[c, i, j]),
                    0.0,
                    f"rotor {int(j) + 1}: required ω² ≤ 0 (rad²/s²)",
                )
            i, j = np.unravel_index(int(np.argmax(omega[c])), omega[c].shape)
            return Violation(
                ROTOR,
                int(i) + 1,
                t,
                float(omega[c, i, j]),
                self.omega_max_rad_s,
                f"rotor {int(j) + 1} above ω_max (rad/s)",
            )
        if cond == SEPARATION:
            a, b = np.unravel_index(int(np.argmin(dist[c])), dist[c].shape)
            a, b = int(min(a, b)), int(max(a, b))
            return Violation(
                SEPARATION,
                a + 1,
                t,
                float(dist[c, a, b]),
                self.separation_limit_m,
                f"agents {a + 1} and {b + 1}",
            )
        if cond == OBSTACLE:
            i = int(np.argmin(clear_all[c]))
            return Violation(OBSTACLE, i + 1, t, float(clear[c]), self.vehicle_radius_m)
        return Violation(
            CERTIFICATE, 0, t, float(cert[c]), self.certificate_limit_m, "σ_min(Q)·d_min"
        )

    def flag_divergence(self, t_s: float, agent: int) -> None:
        """The closed loop diverged at t_s: the true state of `agent` (0-based), or the setpoint
        or estimate the fusion center would send it, is non-finite or beyond the wire's range."""
        self.counts[DIVERGED] += 1
        if self.first is None:
            self.first = Violation(
                DIVERGED, agent + 1, t_s, float("nan"), 0.0,
                "(its state, estimate or setpoint left the wire's range: the closed loop "
                "diverged)",
            )  # fmt: skip

    def summary(self) -> dict:
        return {
            "max_tracking_error_m": self.max_tracking_error_m.tolist(),
            "max_rotor_speed_rad_s": self.max_rotor_speed_rad_s.tolist(),
            "min_separation_m": self.min_separation_m,
            "min_obstacle_clearance_m": self.min_obstacle_clearance_m,
            "min_certificate_m": self.min_certificate_m,
            "violation_counts": dict(self.counts),
            "first_violation": None if self.first is None else self.first.to_dict(),
            # after T, holding the goal configuration (zeros: no step after T was flown)
            "tail": {
                "from_s": None if not np.isfinite(self.tail_from_s) else self.tail_from_s,
                "max_tracking_error_m": self.tail_max_tracking_error_m.tolist(),
                "max_rotor_speed_rad_s": self.tail_max_rotor_speed_rad_s.tolist(),
            },
        }
