"""3-2-1 Euler-angle kinematics of the paper's appendix, elementwise over a batch.

``R(φ, θ, ψ)`` maps body (forward-left-up) to world (ENU) coordinates; its columns are the body
axes î_b, ĵ_b, k̂_b in the world frame. ``Γ`` maps Euler-angle rates to the body angular
velocity, ``ω = Γ η̇`` with ``η = (φ, θ, ψ)``; it is singular at cos θ = 0. ``B̃1`` of the appendix
is ``Γ`` written in body coordinates, and ``B̃2 = Γ̇ η̇`` so that ``ω̇ = Γ η̈ + B̃2``.

Every function takes and returns tuples of 1-D arrays (one per component) and uses only
elementwise arithmetic, so a batch of one gives bit-for-bit the rows of a larger batch.
"""

from __future__ import annotations

import numpy as np

Vec3 = tuple[np.ndarray, np.ndarray, np.ndarray]


def rotation_columns(
    s_phi: np.ndarray,
    c_phi: np.ndarray,
    s_th: np.ndarray,
    c_th: np.ndarray,
    s_psi: np.ndarray,
    c_psi: np.ndarray,
) -> tuple[Vec3, Vec3, Vec3]:
    """Columns (î_b, ĵ_b, k̂_b) of the paper's ``R(φ, θ, ψ)``, each in world coordinates."""
    i_b = (c_th * c_psi, c_th * s_psi, -s_th)
    j_b = (
        s_th * c_psi * s_phi - s_psi * c_phi,
        s_th * s_psi * s_phi + c_psi * c_phi,
        c_th * s_phi,
    )
    k_b = (
        s_th * c_psi * c_phi + s_psi * s_phi,
        s_th * s_psi * c_phi - c_psi * s_phi,
        c_th * c_phi,
    )
    return i_b, j_b, k_b


def thrust_axis(
    s_phi: np.ndarray,
    c_phi: np.ndarray,
    s_th: np.ndarray,
    c_th: np.ndarray,
    s_psi: np.ndarray,
    c_psi: np.ndarray,
) -> Vec3:
    """k̂_b = R e_3, the body up axis in world coordinates."""
    return (
        s_th * c_psi * c_phi + s_psi * s_phi,
        s_th * s_psi * c_phi - c_psi * s_phi,
        c_th * c_phi,
    )


def euler_rates(
    wx: np.ndarray,
    wy: np.ndarray,
    wz: np.ndarray,
    s_phi: np.ndarray,
    c_phi: np.ndarray,
    s_th: np.ndarray,
    c_th: np.ndarray,
) -> Vec3:
    """``η̇ = Γ⁻¹ ω`` (rad/s): (φ̇, θ̇, ψ̇) from body rates; divides by cos θ."""
    psi_dot = (s_phi * wy + c_phi * wz) / c_th
    return wx + s_th * psi_dot, c_phi * wy - s_phi * wz, psi_dot


def gamma_dot_eta_dot(
    phi_dot: np.ndarray,
    th_dot: np.ndarray,
    psi_dot: np.ndarray,
    s_phi: np.ndarray,
    c_phi: np.ndarray,
    s_th: np.ndarray,
    c_th: np.ndarray,
) -> Vec3:
    """``B̃2 = Γ̇ η̇`` in body coordinates (rad/s²), the appendix's eq. for ω̇ minus ``Γ η̈``.

    Obtained by differentiating ``ω_x = φ̇ − sθ ψ̇``, ``ω_y = cφ θ̇ + sφ cθ ψ̇`` and
    ``ω_z = −sφ θ̇ + cφ cθ ψ̇`` at constant η̇.
    """
    th_psi = th_dot * psi_dot
    phi_th = phi_dot * th_dot
    phi_psi = phi_dot * psi_dot
    return (
        -c_th * th_psi,
        -s_phi * phi_th + c_phi * c_th * phi_psi - s_phi * s_th * th_psi,
        -c_phi * phi_th - s_phi * c_th * phi_psi - c_phi * s_th * th_psi,
    )
