"""Leaders' desired trajectories under a homogeneous transformation (world frame ENU, m, s).

The formation point d(t) moves through the waypoints Γ_1..Γ_n; on segment j (Γ_j → Γ_{j+1},
duration T_j) d and the Jacobian Q blend with the paper's quintic β:

    d(t) = Γ_j + β(t) (Γ_{j+1} − Γ_j),
    Q(t) = R_z(θ(t)) M(t),   θ = θ_j + β (θ_{j+1} − θ_j),   M = M_j + β (M_{j+1} − M_j),
    r_{i,d}(t) = Q(t) r_{i,0} + d(t)                        (leaders i = 1, 2, 3).

Each waypoint Jacobian splits as Q_j = R_z(θ_j) M_j, θ_j the rotation of the polar
decomposition of Q_j's horizontal 2×2 block (so M_j is that block's symmetric stretch when Q_j
acts in the plane). Blending the angle rather than the matrix keeps a turning formation rigid:
a plain blend of two rotations 2φ apart would shrink it by cos φ mid-segment. With Q = I (the
default) this is exactly the paper's (1 − β) Γ_j + β Γ_{j+1}, offset by each r_{i,0}.

Reference configuration: the leaders' reference positions r_{i,0} = (x_{i,0}, y_{i,0}, 0) are
given *relative to the formation point* d(t_0) = Γ_1, i.e. the paper's r_{i,0} − d(t_0); so
r_{i,d}(t_0) = Γ_1 + Q(t_0) r_{i,0}. Since β' = β'' = 0 at both ends of every segment, each
leader stops at each waypoint configuration with zero velocity and acceleration.

Time: T_j = T · |Γ_{j+1} − Γ_j| / Σ|Γ_{k+1} − Γ_k|. The reference is right-continuous at segment
starts (a time equal to t_j uses segment j); before t_0 = 0 and from T on it holds the end
configuration with zero derivatives.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from math import comb

import numpy as np

from gcs.errors import PlanningError
from gcs.planning.quintic import N_ORDERS, beta_derivatives, beta_derivatives_scalar

# Generator of rotations about z: R_z(θ) = I + sin θ J + (1 − cos θ) J², dR/dθ = R J = J R.
_J = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
_J_POW = np.stack([np.linalg.matrix_power(_J, k) for k in range(N_ORDERS)])
_ONES3 = np.ones(3)


def _rot_z(theta_rad: np.ndarray) -> np.ndarray:
    """Rotations about z by angles theta_rad (K,): (K, 3, 3)."""
    s, c = np.sin(theta_rad), np.cos(theta_rad)
    return np.eye(3) + s[:, None, None] * _J + (1.0 - c)[:, None, None] * _J_POW[2]


def _rotation_derivatives(theta: np.ndarray) -> np.ndarray:
    """d^n/dt^n R_z(θ(t)) for n = 0..4 from θ and its derivatives theta (5, K): (K, 5, 3, 3).

    R^(n) = R · P_n(J), by Faà di Bruno (θ1 = θ', θ2 = θ'', …):
    P1 = θ1 J, P2 = θ2 J + θ1² J², P3 = θ3 J + 3 θ1 θ2 J² + θ1³ J³,
    P4 = θ4 J + (4 θ1 θ3 + 3 θ2²) J² + 6 θ1² θ2 J³ + θ1⁴ J⁴.
    """
    t1, t2, t3, t4 = theta[1:]
    coeff = np.zeros((theta.shape[1], N_ORDERS, N_ORDERS))  # [K, order n, power of J]
    coeff[:, 0, 0] = 1.0
    coeff[:, 1, 1] = t1
    coeff[:, 2, 1], coeff[:, 2, 2] = t2, t1**2
    coeff[:, 3, 1], coeff[:, 3, 2], coeff[:, 3, 3] = t3, 3 * t1 * t2, t1**3
    coeff[:, 4, 1], coeff[:, 4, 2] = t4, 4 * t1 * t3 + 3 * t2**2
    coeff[:, 4, 3], coeff[:, 4, 4] = 6 * t1**2 * t2, t1**4
    poly = np.einsum("knp,pab->knab", coeff, _J_POW)
    return np.einsum("kab,knbc->knac", _rot_z(theta[0]), poly)


def split_rotation(q_waypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Q_j = R_z(θ_j) M_j: the polar angles θ_j (n,) of the horizontal blocks, unwrapped so each
    step turns the shorter way, and the remainders M_j = R_z(θ_j)ᵀ Q_j (n, 3, 3)."""
    q = np.asarray(q_waypoints, dtype=float)
    theta = np.unwrap(np.arctan2(q[:, 1, 0] - q[:, 0, 1], q[:, 0, 0] + q[:, 1, 1]))
    m = np.einsum("kba,kbc->kac", _rot_z(theta), q)
    return theta, m


def _frozen(array: np.ndarray) -> np.ndarray:
    out = np.array(array, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class LeaderTrajectory:
    """Piecewise-quintic leader references through waypoint configurations (Γ_j, Q_j).

    Fields: `waypoints_m` (n, 3) formation-point waypoints; `q_waypoints` (n, 3, 3) Jacobians;
    `leader_ref_m` (3, 3) leader reference positions relative to Γ_1 (rows = leaders, z = 0);
    `segment_durations_s` (n−1,); `segment_start_s` (n,) with the last entry = `total_time_s`;
    `theta_waypoints_rad` (n,) and `m_waypoints` (n, 3, 3), the split Q_j = R_z(θ_j) M_j.
    """

    waypoints_m: np.ndarray
    q_waypoints: np.ndarray
    leader_ref_m: np.ndarray
    segment_durations_s: np.ndarray
    segment_start_s: np.ndarray
    total_time_s: float
    theta_waypoints_rad: np.ndarray
    m_waypoints: np.ndarray
    q_is_constant: bool = field(init=False)

    def __post_init__(self) -> None:
        # Q = I (the default) or any fixed Q: every derivative of Q vanishes; skip the algebra.
        constant = bool(np.all(self.q_waypoints == self.q_waypoints[0]))
        object.__setattr__(self, "q_is_constant", constant)
        object.__setattr__(self, "_starts", self.segment_start_s.tolist())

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

    def _q_from_beta(self, seg: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """Q^(n), n = 0..4, for segments seg (K,) and β derivatives beta (5, K): (K, 5, 3, 3)."""
        if self.q_is_constant:
            out = np.zeros((seg.size, N_ORDERS, 3, 3))
            out[:, 0] = self.q_waypoints[0]
            return out
        th0 = self.theta_waypoints_rad[seg]
        theta = beta * (self.theta_waypoints_rad[seg + 1] - th0)
        theta[0] += th0
        m0 = self.m_waypoints[seg]
        m = beta.T[:, :, None, None] * (self.m_waypoints[seg + 1] - m0)[:, None]
        m[:, 0] += m0
        rot = _rotation_derivatives(theta)
        # Leibniz: (R M)^(n) = Σ_k C(n, k) R^(k) M^(n−k).
        out = np.zeros_like(m)
        for n in range(N_ORDERS):
            for k in range(n + 1):
                out[:, n] += comb(n, k) * (rot[:, k] @ m[:, n - k])
        return out

    def q_derivatives_many(self, t_s: np.ndarray) -> np.ndarray:
        """Q and its time derivatives at times t_s (K,): (K, 5, 3, 3), order 0..4 (1/s^k)."""
        return self._q_from_beta(*self._segment_and_beta(t_s))

    def q_of_t(self, t_s: float) -> np.ndarray:
        """Jacobian Q(t) (3, 3) of the homogeneous transformation at time t_s."""
        return self.q_derivatives_many(np.array([t_s]))[0, 0]

    def q_derivatives(self, t_s: float) -> np.ndarray:
        """Q(t) and its derivatives up to the fourth, (5, 3, 3)."""
        return self.q_derivatives_many(np.array([t_s]))[0]

    def formation_point_many(self, t_s: np.ndarray) -> np.ndarray:
        """d(t) and derivatives up to snap at times t_s (K,): (K, 3, 5) as [time, axis, order]."""
        seg, beta = self._segment_and_beta(t_s)
        return self._d_from_beta(seg, beta)

    def _d_from_beta(self, seg: np.ndarray, beta: np.ndarray) -> np.ndarray:
        start = self.waypoints_m[seg]
        out = (self.waypoints_m[seg + 1] - start)[:, :, None] * beta.T[:, None, :]
        out[:, :, 0] += start
        return out

    def leader_paths_m(self, n_samples: int = 2000) -> np.ndarray:
        """The leaders' planned positions at `n_samples` times over [0, T]: (M, 3 leaders, 3),
        for drawing the plan (the Rerun and Foxglove views)."""
        t = np.linspace(0.0, self.total_time_s, n_samples)
        return self.leader_reference_many(t)[:, :, 0, :].transpose(0, 2, 1)

    def leader_reference_many(self, t_s: np.ndarray) -> np.ndarray:
        """Leaders' desired positions and derivatives at times t_s (K,): (K, 3, 5, 3).

        Layout per docs/conventions.md: `[time, axis, order 0..4 (position … snap), leader]`.
        """
        seg, beta = self._segment_and_beta(t_s)
        q = self._q_from_beta(seg, beta)  # (K, order, 3, 3)
        out = np.einsum("koab,lb->kaol", q, self.leader_ref_m)
        out += self._d_from_beta(seg, beta)[..., None]
        return out

    def leader_reference(self, t_s: float) -> np.ndarray:
        """Leaders' desired positions and derivatives at t_s: (3, 5, 3) = [axis, order, leader].

        Equal to `leader_reference_many([t_s])[0]`; with a constant Q it takes a scalar path,
        since the closed loop calls it once per step.
        """
        if not self.q_is_constant:
            return self.leader_reference_many(np.array([t_s]))[0]
        t = float(t_s)
        if not math.isfinite(t):
            raise PlanningError(f"trajectory time t_s must be finite, got {t}")
        j = min(max(bisect.bisect_right(self._starts, t) - 1, 0), self.n_segments - 1)
        duration = float(self.segment_durations_s[j])
        tau = (
            -1.0 if t < 0.0 else 2.0 if t >= self.total_time_s else (t - self._starts[j]) / duration
        )
        beta = beta_derivatives_scalar(tau, duration)
        start = self.waypoints_m[j]
        out = np.multiply.outer(np.multiply.outer(self.waypoints_m[j + 1] - start, beta), _ONES3)
        out[:, 0, :] += (self.q_waypoints[0] @ self.leader_ref_m.T) + start[:, None]
        return out

    def min_q_singular_value(self, samples_per_segment: int = 65) -> float:
        """Smallest singular value of Q(t) over samples_per_segment values of β per segment.

        The collision certificate σ_min(Q) · d_min > 2(δ + ε) needs it. Rotations blend by
        angle, so pure turns keep σ_min = 1; only stretches (M_j) blend linearly.
        """
        seg = np.repeat(np.arange(self.n_segments), samples_per_segment)
        beta = np.zeros((N_ORDERS, seg.size))
        beta[0] = np.tile(np.linspace(0.0, 1.0, samples_per_segment), self.n_segments)
        q = self._q_from_beta(seg, beta)[:, 0]
        return float(np.linalg.svd(q, compute_uv=False).min())


def identity_q(n_waypoints: int) -> np.ndarray:
    """Q_j = I at every waypoint: a pure translation of the reference configuration."""
    return np.broadcast_to(np.eye(3), (n_waypoints, 3, 3)).copy()


def heading_q(waypoints_m: np.ndarray) -> np.ndarray:
    """Q_j = rotation about z by the heading of the segment leaving Γ_j (last: the last leg's).

    The formation's reference x axis points along the leg it is about to fly, and during each
    leg it turns rigidly toward the next leg's heading (the shorter way round).
    """
    wp = np.asarray(waypoints_m, dtype=float)
    legs = np.diff(wp[:, :2], axis=0)
    heading = np.unwrap(np.arctan2(legs[:, 1], legs[:, 0]))
    return _rot_z(np.append(heading, heading[-1]))


def build_leader_trajectory(
    waypoints_m: np.ndarray,
    total_time_s: float,
    leader_ref_xy_m: np.ndarray,
    q_waypoints: np.ndarray | None = None,
) -> LeaderTrajectory:
    """Leader trajectory through waypoints (n, 3) in total time T (s), time ∝ segment length.

    `leader_ref_xy_m` (3, 2): leaders' reference positions relative to the formation point
    d(t_0) = Γ_1 (m). `q_waypoints` (n, 3, 3): Jacobian at each waypoint (default Q = I); each
    and its horizontal 2×2 block must have a positive determinant.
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
    det, det_xy = np.linalg.det(q), np.linalg.det(q[:, :2, :2])
    bad_q = (det <= 0) | (det_xy <= 0)
    if np.any(bad_q):
        bad = int(np.argmax(bad_q))
        raise PlanningError(
            f"q_waypoints[{bad}] has determinant {det[bad]:.3g} (horizontal block "
            f"{det_xy[bad]:.3g}); a homogeneous transformation needs both > 0 "
            "(non-singular, no reflection)"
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
    theta, m = split_rotation(q)
    return LeaderTrajectory(
        waypoints_m=_frozen(wp),
        q_waypoints=_frozen(q),
        leader_ref_m=_frozen(ref),
        segment_durations_s=_frozen(durations),
        segment_start_s=_frozen(starts),
        total_time_s=float(total_time_s),
        theta_waypoints_rad=_frozen(theta),
        m_waypoints=_frozen(m),
    )
