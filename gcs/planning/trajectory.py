"""Leaders' desired trajectories under a homogeneous transformation (world frame ENU, m, s).

The formation point d(t) moves through the waypoints Γ_1..Γ_n; on segment j (Γ_j → Γ_{j+1},
duration T_j) both d and the Jacobian Q blend with the paper's quintic β:

    d(t) = Γ_j + β(t) (Γ_{j+1} − Γ_j),      Q(t) = Q_j + β(t) (Q_{j+1} − Q_j),
    r_{i,d}(t) = Q(t) r_{i,0} + d(t)                        (leaders i = 1, 2, 3).

Reference configuration: the leaders' reference positions r_{i,0} = (x_{i,0}, y_{i,0}, 0) are
given *relative to the formation point* d(t_0) = Γ_1, i.e. the paper's r_{i,0} − d(t_0); so
r_{i,d}(t_0) = Γ_1 + Q(t_0) r_{i,0}. Because Q and d share β, every leader moves on a straight
line between waypoint configurations and stops there with zero velocity and acceleration.

Time: T_j = T · |Γ_{j+1} − Γ_j| / Σ|Γ_{k+1} − Γ_k|. The reference is right-continuous at segment
starts (a time equal to t_j uses segment j); before t_0 = 0 and from T on it holds the end
configuration with zero derivatives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs.errors import PlanningError
from gcs.planning.quintic import beta_derivatives


def _frozen(array: np.ndarray) -> np.ndarray:
    out = np.array(array, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class LeaderTrajectory:
    """Piecewise-quintic leader references through waypoint configurations (Γ_j, Q_j).

    Fields: `waypoints_m` (n, 3) formation-point waypoints; `q_waypoints` (n, 3, 3) Jacobians;
    `leader_ref_m` (3, 3) leader reference positions relative to Γ_1 (rows = leaders, z = 0);
    `segment_durations_s` (n−1,); `segment_start_s` (n,) with the last entry = `total_time_s`.
    """

    waypoints_m: np.ndarray
    q_waypoints: np.ndarray
    leader_ref_m: np.ndarray
    segment_durations_s: np.ndarray
    segment_start_s: np.ndarray
    total_time_s: float

    @property
    def n_segments(self) -> int:
        return int(self.segment_durations_s.size)

    def _segment_and_beta(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment index (K,) and β derivatives (5, K) at times t_s (K,)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if not np.all(np.isfinite(t)):
            raise PlanningError(f"trajectory time t_s must be finite, got {t[~np.isfinite(t)]}")
        seg = np.searchsorted(self.segment_start_s, t, side="right") - 1
        seg = np.clip(seg, 0, self.n_segments - 1)
        duration = self.segment_durations_s[seg]
        tau = (t - self.segment_start_s[seg]) / duration
        # Before the start and from the end on, hold: β = 0 resp. 1 with zero derivatives.
        tau = np.where(t < 0.0, -1.0, np.where(t >= self.total_time_s, 2.0, tau))
        return seg, beta_derivatives(tau, duration)

    def q_derivatives_many(self, t_s: np.ndarray) -> np.ndarray:
        """Q and its time derivatives at times t_s (K,): (K, 5, 3, 3), order 0..4 (1/s^k)."""
        seg, beta = self._segment_and_beta(t_s)
        q0 = self.q_waypoints[seg]
        dq = self.q_waypoints[seg + 1] - q0
        out = beta.T[:, :, None, None] * dq[:, None, :, :]
        out[:, 0] += q0
        return out

    def q_of_t(self, t_s: float) -> np.ndarray:
        """Jacobian Q(t) (3, 3) of the homogeneous transformation at time t_s."""
        return self.q_derivatives_many(np.array([t_s]))[0, 0]

    def q_derivatives(self, t_s: float) -> np.ndarray:
        """Q(t) and its derivatives up to the fourth, (5, 3, 3)."""
        return self.q_derivatives_many(np.array([t_s]))[0]

    def formation_point_many(self, t_s: np.ndarray) -> np.ndarray:
        """d(t) and derivatives up to snap at times t_s (K,): (K, 3, 5) as [time, axis, order]."""
        seg, beta = self._segment_and_beta(t_s)
        start = self.waypoints_m[seg]
        delta = self.waypoints_m[seg + 1] - start
        out = delta[:, :, None] * beta.T[:, None, :]
        out[:, :, 0] += start
        return out

    def leader_reference_many(self, t_s: np.ndarray) -> np.ndarray:
        """Leaders' desired positions and derivatives at times t_s (K,): (K, 3, 5, 3).

        Layout per docs/conventions.md: `[time, axis, order 0..4 (position … snap), leader]`.
        """
        seg, beta = self._segment_and_beta(t_s)
        # Leader positions at the segment's two waypoint configurations, (K, axis, leader).
        ref = self.leader_ref_m.T  # (3 axes, 3 leaders)
        start = self.q_waypoints[seg] @ ref + self.waypoints_m[seg][:, :, None]
        end = self.q_waypoints[seg + 1] @ ref + self.waypoints_m[seg + 1][:, :, None]
        out = (end - start)[:, :, None, :] * beta.T[:, None, :, None]
        out[:, :, 0, :] += start
        return out

    def leader_reference(self, t_s: float) -> np.ndarray:
        """Leaders' desired positions and derivatives at t_s: (3, 5, 3) = [axis, order, leader]."""
        return self.leader_reference_many(np.array([t_s]))[0]

    def min_q_singular_value(self, samples_per_segment: int = 65) -> float:
        """Smallest singular value of Q(t) over samples_per_segment values of β per segment.

        With Q blended linearly between waypoint Jacobians, σ_min(Q) can dip mid-segment (a
        blend of two rotations 2φ apart is a rotation scaled by cos φ); the collision
        certificate σ_min(Q) · d_min > 2(δ + ε) needs this value.
        """
        beta = np.linspace(0.0, 1.0, samples_per_segment)
        q0 = self.q_waypoints[:-1, None]
        dq = (self.q_waypoints[1:] - self.q_waypoints[:-1])[:, None]
        blends = q0 + beta[None, :, None, None] * dq
        return float(np.linalg.svd(blends, compute_uv=False).min())


def identity_q(n_waypoints: int) -> np.ndarray:
    """Q_j = I at every waypoint: a pure translation of the reference configuration."""
    return np.broadcast_to(np.eye(3), (n_waypoints, 3, 3)).copy()


def heading_q(waypoints_m: np.ndarray) -> np.ndarray:
    """Q_j = rotation about z by the heading of the segment leaving Γ_j (last: the last leg's).

    The formation's reference x axis points along the leg it is about to fly, and during each
    leg it turns toward the next leg's heading (by the shorter way round; unwrapped).
    """
    wp = np.asarray(waypoints_m, dtype=float)
    legs = np.diff(wp[:, :2], axis=0)
    heading = np.unwrap(np.arctan2(legs[:, 1], legs[:, 0]))
    heading = np.append(heading, heading[-1])
    c, s = np.cos(heading), np.sin(heading)
    q = identity_q(wp.shape[0])
    q[:, 0, 0], q[:, 0, 1], q[:, 1, 0], q[:, 1, 1] = c, -s, s, c
    return q


def build_leader_trajectory(
    waypoints_m: np.ndarray,
    total_time_s: float,
    leader_ref_xy_m: np.ndarray,
    q_waypoints: np.ndarray | None = None,
) -> LeaderTrajectory:
    """Leader trajectory through waypoints (n, 3) in total time T (s), time ∝ segment length.

    `leader_ref_xy_m` (3, 2): leaders' reference positions relative to the formation point
    d(t_0) = Γ_1 (m). `q_waypoints` (n, 3, 3): Jacobian at each waypoint (default Q = I); each
    must be non-singular with a positive determinant.
    """
    wp = np.asarray(waypoints_m, dtype=float)
    if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] < 2:
        raise PlanningError(f"waypoints_m must have shape (n >= 2, 3), got {wp.shape}")
    if not np.all(np.isfinite(wp)):
        raise PlanningError("waypoints_m must be finite")
    if not (np.isfinite(total_time_s) and total_time_s > 0):
        raise PlanningError(f"total_time_s must be finite and > 0, got {total_time_s}")
    ref_xy = np.asarray(leader_ref_xy_m, dtype=float)
    if ref_xy.shape != (3, 2) or not np.all(np.isfinite(ref_xy)):
        raise PlanningError(f"leader_ref_xy_m must be 3 finite (x, y) rows, got {ref_xy.shape}")
    n = wp.shape[0]
    q = identity_q(n) if q_waypoints is None else np.asarray(q_waypoints, dtype=float)
    if q.shape != (n, 3, 3) or not np.all(np.isfinite(q)):
        raise PlanningError(f"q_waypoints must have shape ({n}, 3, 3) and be finite, got {q.shape}")
    det = np.linalg.det(q)
    if np.any(det <= 0):
        bad = int(np.argmax(det <= 0))
        raise PlanningError(
            f"q_waypoints[{bad}] has determinant {det[bad]:.3g}; a homogeneous transformation "
            "needs det Q > 0 (non-singular, no reflection)"
        )
    lengths = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    if np.any(lengths <= 0):
        bad = int(np.argmax(lengths <= 0))
        raise PlanningError(
            f"waypoints {bad} and {bad + 1} coincide at {wp[bad]}; consecutive waypoints differ"
        )
    durations = total_time_s * lengths / lengths.sum()
    starts = np.concatenate([[0.0], np.cumsum(durations)])
    starts[-1] = total_time_s  # exact end despite rounding in the cumulative sum
    ref = np.zeros((3, 3))
    ref[:, :2] = ref_xy
    return LeaderTrajectory(
        waypoints_m=_frozen(wp),
        q_waypoints=_frozen(q),
        leader_ref_m=_frozen(ref),
        segment_durations_s=_frozen(durations),
        segment_start_s=_frozen(starts),
        total_time_s=float(total_time_s),
    )
