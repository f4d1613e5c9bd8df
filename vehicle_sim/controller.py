"""Input-output feedback-linearising controller of the paper's appendix, batched over vehicles.

Position is the output; with the dynamic extension (p, ṗ) the input ũ = (u_p, τ) appears in its
4th derivative, and the yaw angle ψ is the internal dynamics. The controller picks ũ such that

- ``r⁗ = s`` with ``s = K1 (r⃛_d − r⃛) + K2 (r̈_d − r̈) + K3 (ṙ_d − ṙ) + K4 (r_d − r)``
  (plus ``r⁗_d`` when snap feed-forward is on; off by default as in the paper), and
- ``ψ̈ = u_ψ`` with ``u_ψ = −K_ψ1 ψ̇ − K_ψ2 ψ``.

Feedback sources: ``r`` and ``ṙ`` are the position and velocity the vehicle is *told* (a follower
has no GPS and flies on the fusion center's estimate; a test may pass truth), while ``r̈`` and
``r⃛`` come from the vehicle's own inertial state (thrust, attitude, body rates).

Derivation (world ENU, body FLU, ω body-frame). With ``r̈ = (p/m) R e3 − g e3`` and
``Ṙ = R [ω]×``::

    m r⁗ = u_p R e3 + 2 ṗ R (ω × e3) + p R (ω × (ω × e3)) + p R (ω̇ × e3)

so in body coordinates ``b = m Rᵀ s`` fixes ``u_p`` (z row) and ``ω̇_x, ω̇_y`` (x, y rows, divided
by p). ``ω̇_z`` follows from ``ψ̈ = u_ψ`` through ``η̈ = Γ⁻¹ (ω̇ − B̃2)`` (third row, divided by
cos φ), and ``τ = J ω̇ + ω × (J ω)``. This is the paper's eq. for s solved for ũ, with its
Θ = O3 ũ + O4 step corrected: from ``τ = J B̃1 η̈ + J B̃2 + ω × (J ω)`` one gets
``η̈ = B̃1⁻¹ J⁻¹ (τ − ω × (J ω)) − B̃1⁻¹ B̃2``, i.e. ``O3 = diag(1, B̃1⁻¹ J⁻¹)`` and
``O4 = (0, −B̃1⁻¹ (J⁻¹ ω × (J ω) + B̃2))``; the paper's O3 has the factors swapped and its O4
lacks the B̃1⁻¹ on the gyroscopic term.

The decoupling matrix has determinant ∝ p² cos φ / cos θ: the control is singular at p = 0,
cos φ = 0 and (Γ singular) cos θ = 0. Rows within ``SingularityTolerance`` of these are flagged
``singular`` and get zero ``u_tilde``, ``thrust_torque`` and ``rotor_speed_sq`` (never NaN or
inf); the run decides what to do (see :mod:`vehicle_sim.rotors`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vehicle_sim import state as st
from vehicle_sim.attitude import euler_rates, gamma_dot_eta_dot, rotation_columns
from vehicle_sim.errors import ParameterError
from vehicle_sim.params import QuadParams
from vehicle_sim.rotors import rotor_speed_sq_from_u

if TYPE_CHECKING:
    from estimator.gains import OuterLoopGains


@dataclass(frozen=True)
class YawGains:
    """Yaw-loop gains of ``u_ψ = −K_ψ1 ψ̇ − K_ψ2 ψ`` (K_ψ1 in 1/s, K_ψ2 in 1/s²).

    The paper reuses the names K1, K2 here without values; 10 and 35 are our choice
    (poles −5 ± 3.16j).
    """

    k_psi1_rate: float = 10.0
    k_psi2_angle: float = 35.0

    def __post_init__(self) -> None:
        for name in ("k_psi1_rate", "k_psi2_angle"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ParameterError(f"YawGains.{name} must be a number, got {value!r}")
            if not np.isfinite(value) or value <= 0.0:
                raise ParameterError(f"YawGains.{name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True)
class SingularityTolerance:
    """Where the controller refuses to act: ``|cos θ|``, ``|cos φ|`` or ``p / (m g)`` below this."""

    min_margin: float = 1e-3

    def __post_init__(self) -> None:
        if not (isinstance(self.min_margin, int | float) and 0.0 < self.min_margin < 1.0):
            raise ParameterError(
                f"SingularityTolerance.min_margin must be in (0, 1), got {self.min_margin!r}"
            )


@dataclass(frozen=True)
class ControlOutput:
    """One controller evaluation for a batch of B vehicles.

    Attributes:
        u_tilde: ``(B, 4)`` extended input ``(u_p [N/s²], τφ, τθ, τψ [N·m, body])``.
        s: ``(B, 3)`` outer-loop command, the demanded ``r⁗`` (m/s⁴, world ENU).
        u_psi: ``(B,)`` yaw command, the demanded ``ψ̈`` (rad/s²).
        thrust_torque: ``(B, 4)`` the paper's ``u = (p [N], τ [N·m])`` fed to the mixer.
        rotor_speed_sq: ``(B, 4)`` required ``ω_r,j²`` (rad²/s²), may be ≤ 0 (a violation).
        singular: ``(B,)`` bool, the decoupling matrix is (near) singular for that row.
        singular_margin: ``(B,)`` ``min(|cos θ|, |cos φ|, p / (m g))``, compared to the tolerance.
    """

    u_tilde: np.ndarray
    s: np.ndarray
    u_psi: np.ndarray
    thrust_torque: np.ndarray
    rotor_speed_sq: np.ndarray
    singular: np.ndarray
    singular_margin: np.ndarray


def control(
    x: np.ndarray,
    ref: np.ndarray,
    fb_pos_m: np.ndarray,
    fb_vel_m_s: np.ndarray,
    params: QuadParams,
    gains: OuterLoopGains,
    yaw_gains: YawGains,
    snap_feedforward: bool = False,
    tolerance: SingularityTolerance = SingularityTolerance(),  # noqa: B008 (frozen, immutable)
) -> ControlOutput:
    """Feedback-linearising control for a batch.

    Args:
        x: ``(B, 14)`` own inertial states (acceleration and jerk feedback come from here).
        ref: ``(B, 5, 3)`` desired trajectory, ``ref[:, o, :]`` its order-o derivative (world
            ENU, m/sᵒ); order 4 (snap) is used only with ``snap_feedforward``.
        fb_pos_m: ``(B, 3)`` position feedback (m): the estimate the vehicle is told.
        fb_vel_m_s: ``(B, 3)`` velocity feedback (m/s): likewise.
        params, gains, yaw_gains: vehicle constants, outer-loop and yaw gains.
        snap_feedforward: add ``r⁗_d`` to ``s`` (an extension; the paper has none).
        tolerance: singularity margin below which a row is flagged and zeroed.
    """
    xa = st.check_state(x)
    batch = xa.shape[0]
    ra = st.check_batch(ref, batch, (5, 3), "ref")
    pa = st.check_batch(fb_pos_m, batch, (3,), "fb_pos_m")
    va = st.check_batch(fb_vel_m_s, batch, (3,), "fb_vel_m_s")
    return _control(xa, ra, pa, va, params, gains, yaw_gains, bool(snap_feedforward), tolerance)


def _control(
    x: np.ndarray,
    ref: np.ndarray,
    fb_pos: np.ndarray,
    fb_vel: np.ndarray,
    params: QuadParams,
    gains: OuterLoopGains,
    yaw_gains: YawGains,
    snap_feedforward: bool,
    tolerance: SingularityTolerance,
) -> ControlOutput:
    sn = np.sin(x[:, st.EULER])
    cs = np.cos(x[:, st.EULER])
    s_phi, s_th, s_psi = sn[:, 0], sn[:, 1], sn[:, 2]
    c_phi, c_th, c_psi = cs[:, 0], cs[:, 1], cs[:, 2]
    wx, wy, wz = x[:, st.WX], x[:, st.WY], x[:, st.WZ]
    p = x[:, st.THRUST]
    p_dot = x[:, st.THRUST_RATE]
    m = params.mass_kg
    inv_m = params.inv_mass_1_kg

    margin = np.minimum(np.minimum(np.abs(c_th), np.abs(c_phi)), p * (1.0 / params.hover_thrust_n))
    singular = ~(margin >= tolerance.min_margin)  # NaN margins are singular too
    any_singular = bool(singular.any())
    if any_singular:
        # Finite stand-ins keep the arithmetic below free of inf/NaN; those rows are zeroed.
        c_th = np.where(singular, 1.0, c_th)
        c_phi = np.where(singular, 1.0, c_phi)
        p = np.where(singular, params.hover_thrust_n, p)

    i_b, j_b, k_b = rotation_columns(s_phi, c_phi, s_th, c_th, s_psi, c_psi)
    p_over_m = p * inv_m
    pdot_over_m = p_dot * inv_m

    # Outer loop, one world axis at a time; r̈, r⃛ from the inertial state.
    k1, k2, k3, k4 = gains.k1_jerk, gains.k2_acc, gains.k3_vel, gains.k4_pos
    s = np.empty((x.shape[0], 3), dtype=np.float64)
    for a in range(3):
        acc = p_over_m * k_b[a]
        if a == 2:
            acc = acc - params.gravity_m_s2
        jerk = pdot_over_m * k_b[a] + p_over_m * (wy * i_b[a] - wx * j_b[a])
        s_a = (
            k1 * (ref[:, 3, a] - jerk)
            + k2 * (ref[:, 2, a] - acc)
            + k3 * (ref[:, 1, a] - fb_vel[:, a])
            + k4 * (ref[:, 0, a] - fb_pos[:, a])
        )
        if snap_feedforward:
            s_a = s_a + ref[:, 4, a]
        s[:, a] = s_a

    # b = m Rᵀ s (body components of the demanded m r⁗).
    sx, sy, sz = s[:, 0], s[:, 1], s[:, 2]
    bx = m * (i_b[0] * sx + i_b[1] * sy + i_b[2] * sz)
    by = m * (j_b[0] * sx + j_b[1] * sy + j_b[2] * sz)
    bz = m * (k_b[0] * sx + k_b[1] * sy + k_b[2] * sz)
    u_p = bz + p * (wx * wx + wy * wy)
    inv_p = 1.0 / p
    wdot_x = wz * wy - (by + 2.0 * p_dot * wx) * inv_p
    wdot_y = (bx - 2.0 * p_dot * wy) * inv_p - wz * wx

    # Yaw: ψ̈ = (sφ (ω̇_y − B̃2_y) + cφ (ω̇_z − B̃2_z)) / cθ = u_ψ, solved for ω̇_z.
    phi_dot, th_dot, psi_dot = euler_rates(wx, wy, wz, s_phi, c_phi, s_th, c_th)
    _, b2_y, b2_z = gamma_dot_eta_dot(phi_dot, th_dot, psi_dot, s_phi, c_phi, s_th, c_th)
    u_psi = -yaw_gains.k_psi1_rate * psi_dot - yaw_gains.k_psi2_angle * x[:, st.PSI]
    wdot_z = b2_z + (c_th * u_psi - s_phi * (wdot_y - b2_y)) / c_phi

    ixx, iyy, izz = params.ixx_kg_m2, params.iyy_kg_m2, params.izz_kg_m2
    u_tilde = np.empty((x.shape[0], 4), dtype=np.float64)
    u_tilde[:, 0] = u_p
    u_tilde[:, 1] = ixx * wdot_x + (izz - iyy) * (wy * wz)
    u_tilde[:, 2] = iyy * wdot_y + (ixx - izz) * (wz * wx)
    u_tilde[:, 3] = izz * wdot_z + (iyy - ixx) * (wx * wy)

    thrust_torque = np.empty_like(u_tilde)
    thrust_torque[:, 0] = p
    thrust_torque[:, 1:] = u_tilde[:, 1:]
    rotor_sq = rotor_speed_sq_from_u(thrust_torque, params)

    if any_singular:
        u_tilde[singular] = 0.0
        thrust_torque[singular] = 0.0
        rotor_sq[singular] = 0.0
        u_psi = np.where(singular, 0.0, u_psi)
        s = np.where(singular[:, None], np.nan_to_num(s, nan=0.0, posinf=0.0, neginf=0.0), s)
        margin = np.nan_to_num(margin, nan=0.0, posinf=0.0, neginf=0.0)
    return ControlOutput(
        u_tilde=u_tilde,
        s=s,
        u_psi=u_psi,
        thrust_torque=thrust_torque,
        rotor_speed_sq=rotor_sq,
        singular=singular,
        singular_margin=margin,
    )
