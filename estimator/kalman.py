"""The fusion center's Kalman filter: settings and pure predict/update (``make_filter``,
which builds one of the filter forms, is in `estimator.filters`).

The paper's recursion (section IV, with its typos fixed: F = I + A_SYS Δt in P⁻ too, and
C_SYS in the update):

    P⁻ = F P⁺ Fᵀ + Q,  K = P⁻ Cᵀ (C P⁻ Cᵀ + R)⁻¹,  x⁻ = F x⁺ + G u,
    x⁺ = x⁻ + K (y − C x⁻),  P⁺ = (I − K C) P⁻   (or the Joseph form).

Q = σ_q² I and R = σ_r² I (the paper: σ = 0.1 for both), P₀ = σ₀² I.
"""

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from estimator.errors import FilterError

FORMS = ("axis", "full", "steady")


@dataclass(frozen=True)
class FilterSettings:
    """How the fusion-center filter runs.

    Attributes:
        form: ``"axis"`` (default: three 4N filters sharing one covariance recursion,
            identical to the full filter), ``"full"`` (the paper's 12N filter, literally), or
            ``"steady"`` (the converged gain from the discrete Riccati equation).
        discretisation: ``"euler"`` (the paper's F = I + A Δt) or ``"exact"`` (e^{AΔt}).
        joseph: use the Joseph-form covariance update in the time-varying forms.
        process_sigma: σ_q, standard deviation of each state's process noise per step (state
            units: m, m/s, m/s², m/s³).
        measurement_sigma: σ_r, standard deviation of each measurement row (same units).
        initial_sigma: σ₀ of the initial estimate's error.
        freeze_rtol: the per-axis form stops recomputing the covariance once a step with the
            same arrived rows as the step before changes P⁻ and P⁺ by at most this much
            (relative to their largest entry), and reuses them while the rows stay the same.
            The exact recursion itself then only jitters at rounding level (~5e-16 relative),
            so 1e-14 gives the time-varying filter's numbers (to ~1e-15) at a fraction of the
            cost; 0 recomputes every step.

    The steady form starts from (and keeps) the Riccati posterior P⁺∞, so ``joseph`` and
    ``initial_sigma`` only affect the time-varying forms.
    """

    form: str = "axis"
    discretisation: str = "euler"
    joseph: bool = False
    process_sigma: float = 0.1
    measurement_sigma: float = 0.1
    initial_sigma: float = 0.1
    freeze_rtol: float = 1e-14

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise FilterError(f"FilterSettings.form {self.form!r} is unknown; use one of {FORMS}")
        if self.discretisation not in ("euler", "exact"):
            raise FilterError(
                f"FilterSettings.discretisation {self.discretisation!r} is unknown; "
                "use 'euler' or 'exact'"
            )
        if not isinstance(self.joseph, bool):
            raise FilterError(f"FilterSettings.joseph must be a bool, got {self.joseph!r}")
        for name in ("process_sigma", "measurement_sigma", "initial_sigma"):
            value = getattr(self, name)
            ok = isinstance(value, int | float | np.floating | np.integer) and not isinstance(
                value, bool
            )
            if not ok or not np.isfinite(value) or value <= 0.0:
                raise FilterError(
                    f"FilterSettings.{name} must be a finite standard deviation > 0, got {value!r}"
                )
        rtol = self.freeze_rtol
        real = isinstance(rtol, int | float | np.floating | np.integer) and not isinstance(
            rtol, bool
        )
        if not real or not np.isfinite(rtol) or not 0.0 <= rtol < 1e-3:
            raise FilterError(
                f"FilterSettings.freeze_rtol must be a number in [0, 1e-3) (0: never freeze), "
                f"got {rtol!r}"
            )


@dataclass(frozen=True)
class UpdateResult:
    """One measurement update: posterior, innovation ν = z − H x⁻, its covariance S, gain K."""

    x: np.ndarray
    P: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    K: np.ndarray


def predict(
    x: np.ndarray,
    P: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    G: np.ndarray | None = None,
    u: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Prior (x⁻, P⁻) = (F x + G u, F P Fᵀ + Q); pure, inputs untouched."""
    x_prior = F @ x
    if G is not None and u is not None:
        x_prior = x_prior + G @ u
    P_prior = F @ P @ F.T + Q
    return x_prior, 0.5 * (P_prior + P_prior.T)


def update(
    x: np.ndarray,
    P: np.ndarray,
    z: np.ndarray,
    H: np.ndarray,
    R: np.ndarray,
    *,
    joseph: bool = False,
) -> UpdateResult:
    """Measurement update in covariance form; pure, inputs untouched.

    With ``joseph`` the covariance is (I − KH) P (I − KH)ᵀ + K R Kᵀ, which stays symmetric
    positive definite under round-off; otherwise (I − KH) P, symmetrised, because the plain
    form drifts off symmetry over long runs.
    """
    innovation = z - H @ x
    S = H @ P @ H.T + R
    S = 0.5 * (S + S.T)
    K = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S), H @ P).T
    x_post = x + K @ innovation
    ikh = np.eye(P.shape[0]) - K @ H
    if joseph:
        P_post = ikh @ P @ ikh.T + K @ R @ K.T
    else:
        P_post = ikh @ P
    return UpdateResult(x_post, 0.5 * (P_post + P_post.T), innovation, S, K)
