"""Physical parameters of one quadcopter (the paper's Table I) and the constants derived from them.

Rotor layout (body frame forward-left-up, the paper's mixer): rotor 1 at +x (front), rotor 2 at
-y (right), rotor 3 at -x (back), rotor 4 at +y (left); rotors 1 and 3 produce a negative yaw
reaction torque, rotors 2 and 4 a positive one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from vehicle_sim.errors import ParameterError


@dataclass(frozen=True)
class QuadParams:
    """Rigid-body and rotor constants of a quadcopter, SI units (Table I of the paper).

    Derived constants are computed once at construction: inverse inertia, the mixer
    ``u = M ω²`` (``u = (p, τφ, τθ, τψ)``, ``ω²`` the four squared rotor speeds) and its inverse,
    the hover thrust and the hover rotor speed.
    """

    mass_kg: float = 0.468
    gravity_m_s2: float = 9.81
    arm_length_m: float = 0.225
    ixx_kg_m2: float = 4.856e-3
    iyy_kg_m2: float = 4.856e-3
    izz_kg_m2: float = 8.801e-3
    thrust_coeff_n_s2: float = 2.98e-6
    torque_coeff_n_m_s2: float = 1.14e-7

    inv_mass_1_kg: float = field(init=False, repr=False, compare=False)
    inv_ixx_1_kg_m2: float = field(init=False, repr=False, compare=False)
    inv_iyy_1_kg_m2: float = field(init=False, repr=False, compare=False)
    inv_izz_1_kg_m2: float = field(init=False, repr=False, compare=False)
    hover_thrust_n: float = field(init=False, repr=False, compare=False)
    hover_rotor_speed_rad_s: float = field(init=False, repr=False, compare=False)
    mixer: np.ndarray = field(init=False, repr=False, compare=False)
    mixer_inv: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for f in fields(self):
            if not f.init:
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ParameterError(f"QuadParams.{f.name} must be a number, got {value!r}")
            if not math.isfinite(value) or value <= 0.0:
                raise ParameterError(f"QuadParams.{f.name} must be finite and > 0, got {value!r}")
        b = float(self.thrust_coeff_n_s2)
        bl = b * float(self.arm_length_m)
        k = float(self.torque_coeff_n_m_s2)
        mixer = np.array(
            [[b, b, b, b], [0.0, -bl, 0.0, bl], [-bl, 0.0, bl, 0.0], [-k, k, -k, k]],
            dtype=np.float64,
        )
        # Closed-form inverse (rotor j's ω² from p, τφ, τθ, τψ): exact zeros stay zeros.
        with np.errstate(over="ignore"):
            inv = np.array([0.25, 0.5, 0.25]) / np.array([b, bl, k]) if bl > 0.0 else None
        if inv is None or not np.isfinite(inv).all():
            raise ParameterError(
                f"QuadParams: thrust_coeff_n_s2 = {b!r}, arm_length_m = {self.arm_length_m!r} "
                f"and torque_coeff_n_m_s2 = {k!r} are too small for the mixer to be inverted "
                "in double precision (b·l and k must be well above 1e-300)"
            )
        q_b, h_bl, q_k = (float(v) for v in inv)
        mixer_inv = np.array(
            [
                [q_b, 0.0, -h_bl, -q_k],
                [q_b, -h_bl, 0.0, q_k],
                [q_b, 0.0, h_bl, -q_k],
                [q_b, h_bl, 0.0, q_k],
            ],
            dtype=np.float64,
        )
        mixer.setflags(write=False)
        mixer_inv.setflags(write=False)
        hover_thrust = float(self.mass_kg) * float(self.gravity_m_s2)
        derived = {
            "inv_mass_1_kg": 1.0 / float(self.mass_kg),
            "inv_ixx_1_kg_m2": 1.0 / float(self.ixx_kg_m2),
            "inv_iyy_1_kg_m2": 1.0 / float(self.iyy_kg_m2),
            "inv_izz_1_kg_m2": 1.0 / float(self.izz_kg_m2),
            "hover_thrust_n": hover_thrust,
            "hover_rotor_speed_rad_s": math.sqrt(hover_thrust / (4.0 * b)),
            "mixer": mixer,
            "mixer_inv": mixer_inv,
        }
        for name, value in derived.items():
            object.__setattr__(self, name, value)

    @classmethod
    def from_mapping(cls, values: dict[str, float]) -> QuadParams:
        """Build from a scenario mapping (field name -> value); unknown keys are rejected."""
        allowed = {f.name for f in fields(cls) if f.init}
        unknown = sorted(set(values) - allowed)
        if unknown:
            raise ParameterError(
                f"unknown quadcopter parameter(s) {unknown}; valid keys: {sorted(allowed)}"
            )
        return cls(**values)
