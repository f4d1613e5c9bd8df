"""Outer-loop (translational) gains shared by the vehicle controller and the network model."""

from dataclasses import dataclass

import numpy as np

from estimator.errors import GainError


@dataclass(frozen=True)
class OuterLoopGains:
    """Gains of s = K1 (r⃛_d − r⃛) + K2 (r̈_d − r̈) + K3 (ṙ_d − ṙ) + K4 (r_d − r).

    The paper's simulation values (K1 = 10, K2 = 35, K3 = 50, K4 = 35). Units: K1 in 1/s,
    K2 in 1/s², K3 in 1/s³, K4 in 1/s⁴. The appendix calls the same gains K3..K6.
    """

    k1_jerk: float = 10.0
    k2_acc: float = 35.0
    k3_vel: float = 50.0
    k4_pos: float = 35.0

    def __post_init__(self) -> None:
        for name in ("k1_jerk", "k2_acc", "k3_vel", "k4_pos"):
            value = getattr(self, name)
            if not isinstance(value, int | float | np.floating | np.integer) or isinstance(
                value, bool
            ):
                raise GainError(f"gain {name} must be a real number, got {value!r}")
            if not np.isfinite(value) or value <= 0.0:
                raise GainError(f"gain {name} must be finite and > 0, got {value!r}")
        roots = self.characteristic_roots()
        if np.any(roots.real >= 0.0):
            shown = ", ".join(f"{r.real:.4g}{r.imag:+.4g}j" for r in roots)
            raise GainError(
                "gains are not Hurwitz: λ⁴+K1λ³+K2λ²+K3λ+K4 with "
                f"K1={self.k1_jerk}, K2={self.k2_acc}, K3={self.k3_vel}, K4={self.k4_pos} "
                f"has roots {shown}; every root needs a negative real part"
            )

    def characteristic_roots(self) -> np.ndarray:
        """Roots (1/s) of λ⁴ + K1 λ³ + K2 λ² + K3 λ + K4, the error dynamics' poles."""
        return np.roots([1.0, self.k1_jerk, self.k2_acc, self.k3_vel, self.k4_pos])

    def as_array(self) -> np.ndarray:
        """Gains in state order [K4, K3, K2, K1]: the factors of position … jerk errors."""
        return np.array([self.k4_pos, self.k3_vel, self.k2_acc, self.k1_jerk])
