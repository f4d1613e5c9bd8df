"""Closed-loop tracking of a quintic segment and yaw convergence (physics of the whole loop)."""

import numpy as np
from scipy.integrate import solve_ivp

from estimator.gains import OuterLoopGains
from vehicle_sim import state as st
from vehicle_sim.controller import YawGains, control
from vehicle_sim.dynamics import rk4_step
from vehicle_sim.params import QuadParams

PARAMS = QuadParams()
GAINS = OuterLoopGains()
YAW = YawGains()
DT_S = 0.01


def quintic_ref(t_s: float, a_m: np.ndarray, b_m: np.ndarray, duration_s: float) -> np.ndarray:
    """``(5, 3)`` derivatives of r_d = A + β(t/T)(B − A), β(τ) = 6τ⁵ − 15τ⁴ + 10τ³."""
    tau = min(max(t_s / duration_s, 0.0), 1.0)
    inside = 0.0 < t_s / duration_s < 1.0
    beta = [
        6 * tau**5 - 15 * tau**4 + 10 * tau**3,
        30 * tau**4 - 60 * tau**3 + 30 * tau**2,
        120 * tau**3 - 180 * tau**2 + 60 * tau,
        360 * tau**2 - 360 * tau + 60,
        720 * tau - 360,
    ]
    out = np.empty((5, 3))
    out[0] = a_m + beta[0] * (b_m - a_m)
    for o in range(1, 5):
        scale = beta[o] / duration_s**o if (inside or o < 3 or t_s == 0.0) else 0.0
        out[o] = scale * (b_m - a_m)
    return out


A_M = np.array([1.0, -2.0, 3.0])
B_M = np.array([4.0, 1.0, 2.0])


def simulate_segment(
    duration_s: float,
    dt_s: float = DT_S,
    snap_feedforward: bool = False,
    match_initial_jerk: bool = False,
):
    """Fly A → B from hover with perfect feedback; return the tracking error e = r − r_d.

    With ``match_initial_jerk`` the level start gets body rates and ṗ whose jerk
    ``(ṗ/m) e3 + (p/m)(ω_y, −ω_x, 0)`` equals r⃛_d(0), so every error order starts at zero.
    """
    steps = int(round(duration_s / dt_s))
    x = st.hover_state(A_M[None, :], PARAMS)
    if match_initial_jerk:
        jerk0 = quintic_ref(0.0, A_M, B_M, duration_s)[3]
        m, p = PARAMS.mass_kg, PARAMS.hover_thrust_n
        x[0, st.WY] = jerk0[0] * m / p
        x[0, st.WX] = -jerk0[1] * m / p
        x[0, st.THRUST_RATE] = jerk0[2] * m
    err = np.empty((steps + 1, 3))
    for k in range(steps + 1):
        ref = quintic_ref(k * dt_s, A_M, B_M, duration_s)
        err[k] = x[0, st.POS] - ref[0]
        if k == steps:
            break
        out = control(
            x, ref[None], x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW, snap_feedforward
        )
        assert not out.singular.any()
        x = rk4_step(x, out.u_tilde, PARAMS, dt_s)
    return err


def initial_error(duration_s: float) -> np.ndarray:
    """``(4, 3)`` e, ė, ë, e⃛ at t = 0: hover has zero jerk while r⃛_d(0) = 60 (B − A) / T³."""
    z0 = np.zeros((4, 3))
    z0[3] = -60.0 * (B_M - A_M) / duration_s**3
    return z0


def continuous_error_model(duration_s: float, dt_s: float = DT_S) -> np.ndarray:
    """e⁗ + K1 e⃛ + K2 ë + K3 ė + K4 e = −r_d⁗ (the paper's eq. (10), one agent), by scipy."""
    k1, k2, k3, k4 = GAINS.k1_jerk, GAINS.k2_acc, GAINS.k3_vel, GAINS.k4_pos

    def rhs(t, z):
        e, de, dde, ddde = z.reshape(4, 3)
        snap = quintic_ref(t, A_M, B_M, duration_s)[4]
        return np.concatenate([de, dde, ddde, -snap - k1 * ddde - k2 * dde - k3 * de - k4 * e])

    t_eval = np.arange(int(round(duration_s / dt_s)) + 1) * dt_s
    sol = solve_ivp(
        rhs,
        (0.0, duration_s),
        initial_error(duration_s).ravel(),
        t_eval=t_eval,
        rtol=1e-10,
        atol=1e-12,
    )
    assert sol.success
    return sol.y[:3].T


def sampled_error_model(
    duration_s: float, dt_s: float = DT_S, snap_feedforward: bool = False
) -> np.ndarray:
    """Eq. (10) with s held over each Δt as the simulation does: e⁗ = s_k − r_d⁗(t).

    r_d⁗ is linear in t inside the segment, so each step integrates exactly as a polynomial.
    """
    k1, k2, k3, k4 = GAINS.k1_jerk, GAINS.k2_acc, GAINS.k3_vel, GAINS.k4_pos
    steps = int(round(duration_s / dt_s))
    z = initial_error(duration_s)
    h = dt_s
    out = np.empty((steps + 1, 3))
    for k in range(steps + 1):
        out[k] = z[0]
        t = k * h
        c0 = quintic_ref(t, A_M, B_M, duration_s)[4]
        c1 = 720.0 * (B_M - A_M) / duration_s**5  # d/dt r_d⁗ inside the segment
        s = -(k1 * z[3] + k2 * z[2] + k3 * z[1] + k4 * z[0]) + (c0 if snap_feedforward else 0.0)
        f0 = s - c0  # e⁗(t_k + τ) = f0 − c1 τ
        e, de, dde, ddde = z
        z = np.array(
            [
                e + h * de + h**2 / 2 * dde + h**3 / 6 * ddde + h**4 / 24 * f0 - h**5 / 120 * c1,
                de + h * dde + h**2 / 2 * ddde + h**3 / 6 * f0 - h**4 / 24 * c1,
                dde + h * ddde + h**2 / 2 * f0 - h**3 / 6 * c1,
                ddde + h * f0 - h**2 / 2 * c1,
            ]
        )
    return out


def test_quintic_tracking_error_matches_sampled_linear_error_model():
    duration_s = 4.0
    err = simulate_segment(duration_s)
    model = sampled_error_model(duration_s)
    peak = np.abs(model).max()
    assert peak > 1e-2  # a non-trivial error to compare against
    assert np.abs(err - model).max() <= 0.01 * peak


def test_quintic_tracking_error_converges_to_continuous_error_model():
    """The gap to the continuous eq. (10) is the zero-order hold's: first order in Δt."""
    duration_s = 4.0
    gaps = []
    for dt_s in (0.002, 0.001, 0.0005):
        err = simulate_segment(duration_s, dt_s)
        model = continuous_error_model(duration_s, dt_s)
        gaps.append(np.abs(err - model).max() / np.abs(model).max())
    assert gaps[-1] <= 0.01
    assert 1.8 < gaps[0] / gaps[1] < 2.2 and 1.8 < gaps[1] / gaps[2] < 2.2


def test_snap_feedforward_leaves_only_the_sampling_residual():
    duration_s = 4.0
    err_ff = simulate_segment(duration_s, snap_feedforward=True)
    model_ff = sampled_error_model(duration_s, snap_feedforward=True)
    model = sampled_error_model(duration_s)
    assert np.abs(err_ff - model_ff).max() <= 0.01 * np.abs(model_ff).max()
    # From a start whose jerk matches r⃛_d(0), feed-forward leaves only the O(Δt) hold residual.
    err_matched = simulate_segment(duration_s, snap_feedforward=True, match_initial_jerk=True)
    err_plain = simulate_segment(duration_s, match_initial_jerk=True)
    assert np.abs(err_plain).max() > 0.5 * np.abs(model).max()
    assert np.abs(err_matched).max() < 0.02 * np.abs(err_plain).max()


def test_yaw_converges_to_zero_from_half_a_radian():
    x = st.hover_state(np.zeros((1, 3)), PARAMS)
    x[0, st.PSI] = 0.5
    ref = np.zeros((1, 5, 3))
    psi = np.empty(600)
    # In hover a pure yaw has ψ̈ = τψ / Izz, constant while the input is held: the exact
    # sampled-data recursion of ψ̈ = u_ψ = −K_ψ1 ψ̇ − K_ψ2 ψ.
    psi_k, rate_k = 0.5, 0.0
    expected = np.empty(600)
    for k in range(600):
        out = control(x, ref, x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW)
        x = rk4_step(x, out.u_tilde, PARAMS, DT_S)
        psi[k] = x[0, st.PSI]
        u = -YAW.k_psi1_rate * rate_k - YAW.k_psi2_angle * psi_k
        psi_k, rate_k = psi_k + DT_S * rate_k + 0.5 * DT_S**2 * u, rate_k + DT_S * u
        expected[k] = psi_k
    assert abs(psi[-1]) < 1e-8
    assert np.abs(psi - expected).max() < 1e-12
    assert np.abs(x[0, st.POS]).max() < 1e-12  # yawing in hover does not move the vehicle
    assert abs(x[0, st.THRUST] - PARAMS.hover_thrust_n) < 1e-12
