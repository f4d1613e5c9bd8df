"""Rotor speeds from the paper's mixer, and the rotor-speed safety condition (paper eq. (4)).

``u = (p, τφ, τθ, τψ) = M ω²``; the required squared speeds are ``ω² = M⁻¹ u``. The safety
condition is ``0 < ω_r,j ≤ ω_max`` for every rotor j of every agent at every step: a required
``ω² ≤ 0`` cannot be produced by a rotor (kind ``"nonpositive"``), ``ω > ω_max`` exceeds the
motor (kind ``"over_max"``), and a singular controller (kind ``"singular"``) produced no command.
Violations are reported, never raised: the run decides whether to stop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from vehicle_sim.errors import ParameterError, ShapeError
from vehicle_sim.params import QuadParams

ViolationKind = Literal["nonpositive", "over_max", "singular"]


def rotor_speed_sq_from_u(thrust_torque: np.ndarray, params: QuadParams) -> np.ndarray:
    """Required squared rotor speeds ``ω_r,j²`` (rad²/s²), ``(B, 4)``, from ``u = (p, τ)``.

    Written out per rotor (no matmul) so a batch row equals the same row computed alone.
    """
    u = np.asarray(thrust_torque, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 4:
        raise ShapeError(f"thrust_torque must have shape (B, 4), got {u.shape}")
    mi = params.mixer_inv
    q_b, h_bl, q_k = mi[0, 0], mi[3, 1], mi[1, 3]
    thrust = q_b * u[:, 0]
    yaw = q_k * u[:, 3]
    roll = h_bl * u[:, 1]
    pitch = h_bl * u[:, 2]
    out = np.empty_like(u)
    out[:, 0] = (thrust - yaw) - pitch
    out[:, 1] = (thrust + yaw) - roll
    out[:, 2] = (thrust - yaw) + pitch
    out[:, 3] = (thrust + yaw) + roll
    return out


def rotor_speeds(rotor_speed_sq: np.ndarray) -> np.ndarray:
    """Rotor speeds ``ω_r,j = √(ω²)`` (rad/s); a required ``ω² ≤ 0`` gives 0, never NaN."""
    return np.sqrt(np.maximum(rotor_speed_sq, 0.0))


@dataclass(frozen=True)
class RotorViolation:
    """One breach of the rotor-speed safety condition.

    ``agent_id`` is the person-facing id (array index + 1); ``rotor`` is 1..4, or 0 for a
    ``"singular"`` controller (no rotor in particular). ``value`` is ``ω²`` in rad²/s² for
    ``"nonpositive"``, ``ω`` in rad/s for ``"over_max"`` and the singularity margin
    ``min(|cos θ|, |cos φ|, p/(m g))`` for ``"singular"``.
    """

    agent_id: int
    rotor: int
    t_s: float
    value: float
    kind: ViolationKind

    def describe(self) -> str:
        """A one-line human-readable account."""
        where = f"agent {self.agent_id}" + (f" rotor {self.rotor}" if self.rotor else "")
        what = {
            "nonpositive": f"required ω² = {self.value:.6g} rad²/s² ≤ 0",
            "over_max": f"ω = {self.value:.6g} rad/s above ω_max",
            "singular": f"controller singular (margin {self.value:.3g})",
        }[self.kind]
        return f"t = {self.t_s:.3f} s: {where}: {what}"


def find_violations(
    rotor_speed_sq: np.ndarray,
    agent_ids: Sequence[int],
    t_s: float,
    omega_max_rad_s: float,
    singular: np.ndarray | None = None,
    singular_margin: np.ndarray | None = None,
) -> list[RotorViolation]:
    """Every rotor-speed violation of one batch step, in agent then rotor order.

    Args:
        rotor_speed_sq: ``(B, 4)`` required squared speeds (rad²/s²) of the batch.
        agent_ids: B agent ids (index + 1) naming the rows.
        t_s: simulation time of the step (s).
        omega_max_rad_s: the motor limit ω_max (rad/s), > 0.
        singular, singular_margin: optional ``(B,)`` flags and margins from the controller;
            a singular row is one ``"singular"`` violation and its rotors are not checked.
    """
    w2 = np.asarray(rotor_speed_sq, dtype=np.float64)
    if w2.ndim != 2 or w2.shape[1] != 4:
        raise ShapeError(f"rotor_speed_sq must have shape (B, 4), got {w2.shape}")
    ids = [int(a) for a in agent_ids]
    if len(ids) != w2.shape[0]:
        raise ShapeError(f"agent_ids has {len(ids)} entries for a batch of {w2.shape[0]}")
    if not (np.isfinite(omega_max_rad_s) and omega_max_rad_s > 0.0):
        raise ParameterError(f"omega_max_rad_s must be finite and > 0, got {omega_max_rad_s!r}")
    sing = np.zeros(w2.shape[0], dtype=bool) if singular is None else np.asarray(singular, bool)
    if sing.shape != (w2.shape[0],):
        raise ShapeError(f"singular must have shape ({w2.shape[0]},), got {sing.shape}")
    limit_sq = float(omega_max_rad_s) ** 2
    bad = (w2 <= 0.0) | (w2 > limit_sq) | ~np.isfinite(w2)
    if not (bad.any() or sing.any()):
        return []
    out: list[RotorViolation] = []
    for row in np.flatnonzero(bad.any(axis=1) | sing):
        if sing[row]:
            margin = 0.0 if singular_margin is None else float(singular_margin[row])
            out.append(RotorViolation(ids[row], 0, float(t_s), margin, "singular"))
            continue
        for j in np.flatnonzero(bad[row]):
            v = float(w2[row, j])
            if v > limit_sq:
                out.append(RotorViolation(ids[row], int(j) + 1, float(t_s), v**0.5, "over_max"))
            else:
                out.append(RotorViolation(ids[row], int(j) + 1, float(t_s), v, "nonpositive"))
    return out
