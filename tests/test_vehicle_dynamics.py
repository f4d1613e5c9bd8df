"""Dynamics and controller physics: hover equilibrium, r⁗ = s and ψ̈ = u_ψ, consistency, errors."""

import numpy as np
import pytest

from estimator.gains import OuterLoopGains
from vehicle_sim import state as st
from vehicle_sim.attitude import euler_rates
from vehicle_sim.controller import SingularityTolerance, YawGains, control
from vehicle_sim.dynamics import output_derivatives, rk4_step, state_derivative
from vehicle_sim.errors import ParameterError, ShapeError, VehicleError
from vehicle_sim.params import QuadParams
from vehicle_sim.rotors import rotor_speeds

PARAMS = QuadParams()
GAINS = OuterLoopGains()
YAW = YawGains()


def random_states(seed: int, batch: int) -> np.ndarray:
    """Non-trivial attitudes (up to ±1.2 rad), rates, thrusts (0.3..2 m g) and thrust rates."""
    rng = np.random.default_rng(seed)
    x = np.empty((batch, st.STATE_DIM))
    x[:, st.POS] = rng.uniform(-5.0, 5.0, (batch, 3))
    x[:, st.VEL] = rng.uniform(-2.0, 2.0, (batch, 3))
    x[:, st.EULER] = rng.uniform(-1.2, 1.2, (batch, 3))
    x[:, st.RATES] = rng.uniform(-2.0, 2.0, (batch, 3))
    x[:, st.THRUST] = PARAMS.hover_thrust_n * rng.uniform(0.3, 2.0, batch)
    x[:, st.THRUST_RATE] = rng.uniform(-3.0, 3.0, batch)
    return x


def psi_rate(x: np.ndarray) -> np.ndarray:
    s, c = np.sin(x[:, st.EULER]), np.cos(x[:, st.EULER])
    return euler_rates(x[:, st.WX], x[:, st.WY], x[:, st.WZ], s[:, 0], c[:, 0], s[:, 1], c[:, 1])[2]


def directional_derivative(fun, x: np.ndarray, xdot: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """d/dt fun(x(t)) along ẋ, by a central difference of step h (s)."""
    return (fun(x + h * xdot) - fun(x - h * xdot)) / (2.0 * h)


def test_hover_rotor_speed_matches_table_one():
    # ω = √(m g / 4b) with m = 0.468 kg, g = 9.81, b = 2.98e-6.
    assert PARAMS.hover_rotor_speed_rad_s == pytest.approx(620.61, abs=0.01)
    assert PARAMS.hover_thrust_n == pytest.approx(0.468 * 9.81)


def test_hover_is_an_equilibrium_of_the_closed_loop():
    pos = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 10.0]])
    x = st.hover_state(pos, PARAMS)
    ref = np.zeros((2, 5, 3))
    ref[:, 0] = pos
    out = control(x, ref, pos, np.zeros((2, 3)), PARAMS, GAINS, YAW)
    np.testing.assert_allclose(out.u_tilde, 0.0, atol=1e-12)
    np.testing.assert_allclose(rotor_speeds(out.rotor_speed_sq), 620.6107621696593, rtol=1e-12)
    np.testing.assert_allclose(state_derivative(x, out.u_tilde, PARAMS), 0.0, atol=1e-12)
    x_next = x
    for _ in range(100):
        x_next = rk4_step(x_next, out.u_tilde, PARAMS, 0.01)
    np.testing.assert_allclose(x_next, x, atol=1e-12)


@pytest.mark.parametrize("snap_feedforward", [False, True])
def test_controller_linearises_snap_and_yaw(snap_feedforward):
    """After the controller acts, finite-difference r⁗ equals s and ψ̈ equals u_ψ (1e-6 rel)."""
    rng = np.random.default_rng(7)
    x = random_states(11, 64)
    ref = rng.normal(0.0, 2.0, (64, 5, 3))
    fb_pos = x[:, st.POS] + rng.normal(0.0, 0.1, (64, 3))
    fb_vel = x[:, st.VEL] + rng.normal(0.0, 0.1, (64, 3))
    out = control(x, ref, fb_pos, fb_vel, PARAMS, GAINS, YAW, snap_feedforward)
    assert not out.singular.any()
    xdot = state_derivative(x, out.u_tilde, PARAMS)
    snap = directional_derivative(lambda z: output_derivatives(z, PARAMS)[:, 3], x, xdot)
    psi_acc = directional_derivative(psi_rate, x, xdot)
    scale_s = np.abs(out.s).max(axis=1, keepdims=True)
    assert np.all(np.abs(snap - out.s) <= 1e-6 * scale_s)
    assert np.all(np.abs(psi_acc - out.u_psi) <= 1e-6 * np.abs(out.u_psi))
    # The outer loop is the stated combination of errors (r̈, r⃛ from the inertial state).
    d = output_derivatives(x, PARAMS)
    expected = (
        GAINS.k1_jerk * (ref[:, 3] - d[:, 3])
        + GAINS.k2_acc * (ref[:, 2] - d[:, 2])
        + GAINS.k3_vel * (ref[:, 1] - fb_vel)
        + GAINS.k4_pos * (ref[:, 0] - fb_pos)
        + (ref[:, 4] if snap_feedforward else 0.0)
    )
    np.testing.assert_allclose(out.s, expected, rtol=1e-12, atol=1e-12)
    # u = (p, τ): the thrust is the state's, the torques are ũ's.
    np.testing.assert_array_equal(out.thrust_torque[:, 0], x[:, st.THRUST])
    np.testing.assert_array_equal(out.thrust_torque[:, 1:], out.u_tilde[:, 1:])


def test_output_derivatives_are_time_derivatives_of_each_other():
    x = random_states(3, 32)
    u = np.random.default_rng(4).normal(0.0, 0.01, (32, 4))
    xdot = state_derivative(x, u, PARAMS)
    d = output_derivatives(x, PARAMS)
    for order in range(3):
        fd = directional_derivative(lambda z, o=order: output_derivatives(z, PARAMS)[:, o], x, xdot)
        np.testing.assert_allclose(fd, d[:, order + 1], rtol=1e-7, atol=1e-7)


def test_free_fall_and_disturbance_enter_translational_acceleration():
    x = st.hover_state(np.zeros((2, 3)), PARAMS)
    x[:, st.THRUST] = 0.0
    dist = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1]])
    xdot = state_derivative(x, np.zeros((2, 4)), PARAMS, dist)
    np.testing.assert_allclose(xdot[0, st.VEL], [0.0, 0.0, -9.81])
    np.testing.assert_allclose(xdot[1, st.VEL], [0.3, -0.2, -9.71])
    # RK4 is exact for constant acceleration: z = −g t²/2 after one second.
    x1 = rk4_step(x[:1], np.zeros((1, 4)), PARAMS, 1.0, substeps=3)
    assert x1[0, st.Z] == pytest.approx(-0.5 * 9.81, rel=1e-14)


def test_rk4_converges_at_fourth_order():
    x = random_states(5, 4)
    u = np.random.default_rng(6).normal(0.0, 0.05, (4, 4))
    reference = rk4_step(x, u, PARAMS, 0.2, substeps=256)
    err = [np.abs(rk4_step(x, u, PARAMS, 0.2, substeps=n) - reference).max() for n in (4, 8)]
    assert 12.0 < err[0] / err[1] < 20.0


def test_angular_momentum_is_conserved_without_torque():
    x = random_states(8, 6)
    x[:, st.THRUST] = 0.0
    x[:, st.THRUST_RATE] = 0.0
    j = np.array([PARAMS.ixx_kg_m2, PARAMS.iyy_kg_m2, PARAMS.izz_kg_m2])

    def world_momentum(z):
        s, c = np.sin(z[:, st.EULER]), np.cos(z[:, st.EULER])
        from vehicle_sim.attitude import rotation_columns

        cols = rotation_columns(s[:, 0], c[:, 0], s[:, 1], c[:, 1], s[:, 2], c[:, 2])
        h_body = j * z[:, st.RATES]
        return sum(np.stack(cols[a], axis=1) * h_body[:, a : a + 1] for a in range(3))

    h0 = world_momentum(x)
    xt = x
    for _ in range(50):
        xt = rk4_step(xt, np.zeros((6, 4)), PARAMS, 0.002)
    np.testing.assert_allclose(world_momentum(xt), h0, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize(
    ("theta", "phi", "thrust_factor"),
    [(np.pi / 2, 0.0, 1.0), (-np.pi / 2 + 1e-5, 0.2, 1.0), (0.1, np.pi / 2, 1.0), (0.0, 0.0, 0.0)],
)
def test_singular_attitudes_are_reported_never_nan(theta, phi, thrust_factor):
    x = st.hover_state(np.zeros((3, 3)), PARAMS)
    x[1, st.THETA] = theta
    x[1, st.PHI] = phi
    x[1, st.THRUST] *= thrust_factor
    x[1, st.RATES] = [0.3, -0.2, 0.1]
    ref = np.zeros((3, 5, 3))
    with np.errstate(all="raise"):
        out = control(x, ref, x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW)
    assert out.singular.tolist() == [False, True, False]
    for arr in (out.u_tilde, out.s, out.u_psi, out.thrust_torque, out.rotor_speed_sq):
        assert np.all(np.isfinite(arr))
    np.testing.assert_array_equal(out.u_tilde[1], 0.0)
    assert out.singular_margin[1] < SingularityTolerance().min_margin
    np.testing.assert_allclose(out.u_tilde[[0, 2]], 0.0, atol=1e-12)


def test_bad_inputs_raise_typed_errors_naming_the_field():
    x = st.hover_state(np.zeros((2, 3)), PARAMS)
    with pytest.raises(ShapeError, match="u_tilde"):
        state_derivative(x, np.zeros((3, 4)), PARAMS)
    with pytest.raises(ShapeError, match=r"x must have shape \(B, 14\)"):
        rk4_step(np.zeros((2, 13)), np.zeros((2, 4)), PARAMS, 0.01)
    with pytest.raises(ParameterError, match="dt_s"):
        rk4_step(x, np.zeros((2, 4)), PARAMS, 0.0)
    with pytest.raises(ParameterError, match="substeps"):
        rk4_step(x, np.zeros((2, 4)), PARAMS, 0.01, substeps=0)
    with pytest.raises(ShapeError, match="disturbance_accel_m_s2"):
        rk4_step(x, np.zeros((2, 4)), PARAMS, 0.01, np.zeros(3))
    with pytest.raises(ShapeError, match="ref"):
        control(x, np.zeros((2, 4, 3)), x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW)
    with pytest.raises(ShapeError, match="fb_vel_m_s"):
        control(x, np.zeros((2, 5, 3)), x[:, st.POS], np.zeros((1, 3)), PARAMS, GAINS, YAW)
    with pytest.raises(ParameterError, match="k_psi2_angle"):
        YawGains(k_psi2_angle=-1.0)
    with pytest.raises(ParameterError, match="min_margin"):
        SingularityTolerance(min_margin=0.0)
    assert issubclass(ShapeError, VehicleError) and issubclass(VehicleError, ValueError)


def test_corrected_theta_equation_and_the_papers_literal_o3_o4():
    """η̈ = B̃1⁻¹ J⁻¹ (τ − ω×Jω) − B̃1⁻¹ B̃2 holds; the appendix's literal O3 ũ + O4 does not."""
    from vehicle_sim.attitude import gamma_dot_eta_dot

    x = random_states(13, 16)
    tau = np.random.default_rng(14).normal(0.0, 0.01, (16, 3))
    u = np.concatenate([np.zeros((16, 1)), tau], axis=1)
    xdot = state_derivative(x, u, PARAMS)

    def eta_dot(z):
        s, c = np.sin(z[:, st.EULER]), np.cos(z[:, st.EULER])
        return np.stack(
            euler_rates(z[:, st.WX], z[:, st.WY], z[:, st.WZ], s[:, 0], c[:, 0], s[:, 1], c[:, 1]),
            axis=1,
        )

    eta_ddot = directional_derivative(eta_dot, x, xdot)
    j = np.diag([PARAMS.ixx_kg_m2, PARAMS.iyy_kg_m2, PARAMS.izz_kg_m2])
    j_inv = np.linalg.inv(j)
    literal_gap = []
    for b in range(16):
        phi, th = x[b, st.PHI], x[b, st.THETA]
        sp, cp, s_t, c_t = np.sin(phi), np.cos(phi), np.sin(th), np.cos(th)
        b1 = np.array([[1.0, 0.0, -s_t], [0.0, cp, c_t * sp], [0.0, -sp, cp * c_t]])  # = Γ
        b1_inv = np.linalg.inv(b1)
        w = x[b, st.RATES]
        gyro = np.cross(w, j @ w)
        ed = eta_dot(x[b : b + 1])[0]
        b2 = np.array(gamma_dot_eta_dot(*ed, sp, cp, s_t, c_t))
        corrected = b1_inv @ j_inv @ (tau[b] - gyro) - b1_inv @ b2
        literal = j_inv @ b1_inv @ tau[b] - b1_inv @ b2 - j_inv @ gyro
        np.testing.assert_allclose(corrected, eta_ddot[b], rtol=1e-6, atol=1e-6)
        literal_gap.append(np.abs(literal - eta_ddot[b]).max() / np.abs(eta_ddot[b]).max())
    assert min(literal_gap) > 1e-3 and max(literal_gap) > 1e-1
