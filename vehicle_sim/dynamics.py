"""Quadcopter rigid-body dynamics with the dynamic extension (p, ṗ), batched over vehicles.

Equations (paper's appendix, world ENU z up, body forward-left-up, ω in the body frame):

- ``r̈ = (p/m) k̂_b − g k̂ + d`` with ``d`` an optional world-frame disturbance acceleration (m/s²):
  this is how process noise enters the nonlinear truth model (held constant over a step);
- ``η̇ = Γ⁻¹ ω`` (3-2-1 Euler angles, singular at cos θ = 0);
- ``ω̇ = J⁻¹ (τ − ω × (J ω))`` with diagonal ``J``;
- ``ṗ = ṗ`` and ``p̈ = u_p``: the input is ``ũ = (u_p, τφ, τθ, τψ)`` (N/s², N·m).

Only elementwise arithmetic is used over the batch axis (no matmul or reductions), so every row of
a batch is bit-for-bit the result of the same row computed alone.
"""

from __future__ import annotations

import numpy as np

from vehicle_sim import state as st
from vehicle_sim.attitude import euler_rates, rotation_columns, thrust_axis
from vehicle_sim.errors import ParameterError
from vehicle_sim.params import QuadParams


def _derivative(
    x: np.ndarray, u: np.ndarray, params: QuadParams, dist: np.ndarray | None
) -> np.ndarray:
    """Unchecked ``ẋ`` for ``x (B, 14)``, ``u (B, 4)``, ``dist (B, 3) | None``."""
    s = np.sin(x[:, st.EULER])
    c = np.cos(x[:, st.EULER])
    s_phi, s_th, s_psi = s[:, 0], s[:, 1], s[:, 2]
    c_phi, c_th, c_psi = c[:, 0], c[:, 1], c[:, 2]
    wx, wy, wz = x[:, st.WX], x[:, st.WY], x[:, st.WZ]
    p_over_m = x[:, st.THRUST] * params.inv_mass_1_kg
    kx, ky, kz = thrust_axis(s_phi, c_phi, s_th, c_th, s_psi, c_psi)
    phi_dot, th_dot, psi_dot = euler_rates(wx, wy, wz, s_phi, c_phi, s_th, c_th)

    ixx, iyy, izz = params.ixx_kg_m2, params.iyy_kg_m2, params.izz_kg_m2
    dx = np.empty_like(x)
    dx[:, st.POS] = x[:, st.VEL]
    if dist is None:
        dx[:, st.VX] = p_over_m * kx
        dx[:, st.VY] = p_over_m * ky
        dx[:, st.VZ] = p_over_m * kz - params.gravity_m_s2
    else:
        dx[:, st.VX] = p_over_m * kx + dist[:, 0]
        dx[:, st.VY] = p_over_m * ky + dist[:, 1]
        dx[:, st.VZ] = (p_over_m * kz - params.gravity_m_s2) + dist[:, 2]
    dx[:, st.PHI] = phi_dot
    dx[:, st.THETA] = th_dot
    dx[:, st.PSI] = psi_dot
    # ω × (J ω) for diagonal J, component by component.
    dx[:, st.WX] = (u[:, 1] - (izz - iyy) * (wy * wz)) * params.inv_ixx_1_kg_m2
    dx[:, st.WY] = (u[:, 2] - (ixx - izz) * (wz * wx)) * params.inv_iyy_1_kg_m2
    dx[:, st.WZ] = (u[:, 3] - (iyy - ixx) * (wx * wy)) * params.inv_izz_1_kg_m2
    dx[:, st.THRUST] = x[:, st.THRUST_RATE]
    dx[:, st.THRUST_RATE] = u[:, 0]
    return dx


def _check_inputs(
    x: np.ndarray, u_tilde: np.ndarray, disturbance_accel_m_s2: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    xa = st.check_state(x)
    batch = xa.shape[0]
    ua = st.check_batch(u_tilde, batch, (4,), "u_tilde")
    da = None
    if disturbance_accel_m_s2 is not None:
        da = st.check_batch(disturbance_accel_m_s2, batch, (3,), "disturbance_accel_m_s2")
    return xa, ua, da


def state_derivative(
    x: np.ndarray,
    u_tilde: np.ndarray,
    params: QuadParams,
    disturbance_accel_m_s2: np.ndarray | None = None,
) -> np.ndarray:
    """Time derivative of the extended state.

    Args:
        x: ``(B, 14)`` states, layout in :mod:`vehicle_sim.state`.
        u_tilde: ``(B, 4)`` inputs ``(u_p [N/s²], τφ, τθ, τψ [N·m])``, torques in the body frame.
        params: vehicle constants.
        disturbance_accel_m_s2: optional ``(B, 3)`` world-frame acceleration added to ``r̈``.

    Returns:
        ``(B, 14)`` array ``ẋ``. Euler kinematics divide by cos θ: at θ = ±90° this is inf.
    """
    xa, ua, da = _check_inputs(x, u_tilde, disturbance_accel_m_s2)
    return _derivative(xa, ua, params, da)


def rk4_step(
    x: np.ndarray,
    u_tilde: np.ndarray,
    params: QuadParams,
    dt_s: float,
    disturbance_accel_m_s2: np.ndarray | None = None,
    substeps: int = 1,
) -> np.ndarray:
    """Advance ``x`` by ``dt_s`` seconds with classical RK4, input and disturbance held.

    ``substeps`` RK4 steps of ``dt_s / substeps`` each are taken (the control is still held over
    the whole ``dt_s``). Returns a new ``(B, 14)`` array.
    """
    if not (isinstance(dt_s, int | float) and np.isfinite(dt_s) and dt_s > 0.0):
        raise ParameterError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ParameterError(f"substeps must be an integer >= 1, got {substeps!r}")
    xa, ua, da = _check_inputs(x, u_tilde, disturbance_accel_m_s2)
    h = float(dt_s) / substeps
    half, sixth = 0.5 * h, h / 6.0
    for _ in range(substeps):
        k1 = _derivative(xa, ua, params, da)
        k2 = _derivative(xa + half * k1, ua, params, da)
        k3 = _derivative(xa + half * k2, ua, params, da)
        k4 = _derivative(xa + h * k3, ua, params, da)
        xa = xa + sixth * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return xa


def _output_derivatives(x: np.ndarray, params: QuadParams) -> np.ndarray:
    s = np.sin(x[:, st.EULER])
    c = np.cos(x[:, st.EULER])
    i_b, j_b, k_b = rotation_columns(s[:, 0], c[:, 0], s[:, 1], c[:, 1], s[:, 2], c[:, 2])
    wx, wy = x[:, st.WX], x[:, st.WY]
    p_over_m = x[:, st.THRUST] * params.inv_mass_1_kg
    pdot_over_m = x[:, st.THRUST_RATE] * params.inv_mass_1_kg
    out = np.empty((x.shape[0], 4, 3), dtype=np.float64)
    out[:, 0, :] = x[:, st.POS]
    out[:, 1, :] = x[:, st.VEL]
    for a in range(3):
        out[:, 2, a] = p_over_m * k_b[a]
        # d k̂_b/dt = R (ω × e3) = ω_y î_b − ω_x ĵ_b.
        out[:, 3, a] = pdot_over_m * k_b[a] + p_over_m * (wy * i_b[a] - wx * j_b[a])
    out[:, 2, 2] -= params.gravity_m_s2
    return out


def output_derivatives(x: np.ndarray, params: QuadParams) -> np.ndarray:
    """World-frame position (m), velocity (m/s), acceleration (m/s²) and jerk (m/s³): ``(B, 4, 3)``.

    ``out[:, o, :]`` is the order-o derivative of r; acceleration is ``(p/m) k̂_b − g k̂`` and jerk
    ``(ṗ/m) k̂_b + (p/m) R (ω × e_3)``, from the vehicle's own inertial state (no disturbance).
    """
    return _output_derivatives(st.check_state(x), params)
