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
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: condition names, as they appear in results, logs and the CLI
ROTOR = "rotor_speed"
TRACKING = "tracking_error"
SEPARATION = "separation"
OBSTACLE = "obstacle_clearance"
CERTIFICATE = "certificate"
SINGULAR = "singularity"
CONDITIONS = (ROTOR, TRACKING, SEPARATION, OBSTACLE, CERTIFICATE, SINGULAR)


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


def pairwise_min_distance_m(pos_m: np.ndarray) -> tuple[float, int, int]:
    """Smallest distance between two agents of `pos_m` (N,3), and the pair (0-based)."""
    diff = pos_m[:, None, :] - pos_m[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    np.fill_diagonal(dist, np.inf)
    flat = int(np.argmin(dist))
    i, j = divmod(flat, dist.shape[0])
    return float(dist[i, j]), min(i, j), max(i, j)


def reference_min_distance_m(ref_xy_m: np.ndarray) -> float:
    """d_min: the smallest pairwise distance of the reference configuration (N,2)."""
    pos = np.column_stack([ref_xy_m, np.zeros(len(ref_xy_m))])
    return pairwise_min_distance_m(pos)[0]


def certificate_margin_m(q: np.ndarray, d_min_m: float) -> float:
    """σ_min(Q)·d_min: the guaranteed pairwise distance under the homogeneous map Q (3,3)."""
    return float(np.linalg.svd(q, compute_uv=False)[-1]) * d_min_m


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
    counts: dict[str, int] = field(init=False)

    def __post_init__(self) -> None:
        self.max_tracking_error_m = np.zeros(self.n_agents)
        self.max_rotor_speed_rad_s = np.zeros(self.n_agents)
        self.min_rotor_speed_sq = np.full(self.n_agents, np.inf)
        self.counts = dict.fromkeys(CONDITIONS, 0)

    @property
    def separation_limit_m(self) -> float:
        return 2.0 * self.vehicle_radius_m

    @property
    def certificate_limit_m(self) -> float:
        return 2.0 * (self.delta_m + self.vehicle_radius_m)

    def _flag(self, v: Violation) -> None:
        self.counts[v.condition] += 1
        if self.first is None:
            self.first = v

    def observe(
        self,
        t_s: float,
        tracking_error_m: np.ndarray,
        rotor_speed_sq: np.ndarray,
        singular: np.ndarray,
        separation_m: tuple[float, int, int],
        obstacle_clearance_m: tuple[float, int],
        certificate_m: float,
    ) -> bool:
        """Feed one step. Returns True when any condition failed on this step.

        tracking_error_m (N,), rotor_speed_sq (N,4) (ω², may be ≤ 0 when infeasible),
        singular (N,) bool, separation (distance, agent a, agent b), obstacle clearance
        (distance, agent), certificate σ_min(Q)·d_min.
        """
        failed = False
        np.maximum(self.max_tracking_error_m, tracking_error_m, out=self.max_tracking_error_m)
        omega = np.sqrt(np.maximum(rotor_speed_sq, 0.0))
        np.maximum(self.max_rotor_speed_rad_s, omega.max(axis=1), out=self.max_rotor_speed_rad_s)
        np.minimum(self.min_rotor_speed_sq, rotor_speed_sq.min(axis=1), out=self.min_rotor_speed_sq)

        bad_track = tracking_error_m >= self.delta_m
        if bad_track.any():
            i = int(np.argmax(tracking_error_m))
            self._flag(Violation(TRACKING, i + 1, t_s, float(tracking_error_m[i]), self.delta_m))
            failed = True
        if singular.any():
            i = int(np.argmax(singular))
            self._flag(Violation(SINGULAR, i + 1, t_s, 1.0, 0.0, "pitch near ±90°"))
            failed = True
        low = rotor_speed_sq <= 0.0
        high = omega > self.omega_max_rad_s
        if low.any() or high.any():
            if low.any():
                i, j = np.unravel_index(int(np.argmin(rotor_speed_sq)), rotor_speed_sq.shape)
                v = Violation(
                    ROTOR,
                    int(i) + 1,
                    t_s,
                    float(rotor_speed_sq[i, j]),
                    0.0,
                    f"rotor {int(j) + 1}: required ω² ≤ 0",
                )
            else:
                i, j = np.unravel_index(int(np.argmax(omega)), omega.shape)
                v = Violation(
                    ROTOR,
                    int(i) + 1,
                    t_s,
                    float(omega[i, j]),
                    self.omega_max_rad_s,
                    f"rotor {int(j) + 1} above ω_max",
                )
            self._flag(v)
            failed = True
        dist, a, b = separation_m
        self.min_separation_m = min(self.min_separation_m, dist)
        if dist <= self.separation_limit_m:
            self._flag(
                Violation(
                    SEPARATION,
                    a + 1,
                    t_s,
                    dist,
                    self.separation_limit_m,
                    f"agents {a + 1} and {b + 1}",
                )
            )
            failed = True
        clearance, who = obstacle_clearance_m
        self.min_obstacle_clearance_m = min(self.min_obstacle_clearance_m, clearance)
        if clearance <= self.vehicle_radius_m:
            self._flag(Violation(OBSTACLE, who + 1, t_s, clearance, self.vehicle_radius_m))
            failed = True
        self.min_certificate_m = min(self.min_certificate_m, certificate_m)
        if certificate_m <= self.certificate_limit_m:
            self._flag(Violation(CERTIFICATE, 0, t_s, certificate_m, self.certificate_limit_m))
            failed = True
        return failed

    def summary(self) -> dict:
        return {
            "max_tracking_error_m": self.max_tracking_error_m.tolist(),
            "max_rotor_speed_rad_s": self.max_rotor_speed_rad_s.tolist(),
            "min_separation_m": self.min_separation_m,
            "min_obstacle_clearance_m": self.min_obstacle_clearance_m,
            "min_certificate_m": self.min_certificate_m,
            "violation_counts": dict(self.counts),
            "first_violation": None if self.first is None else self.first.to_dict(),
        }
