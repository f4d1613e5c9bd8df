"""Batched and single-vehicle calls agree bit for bit: f(x[i:i+1]) == f(x)[i:i+1]."""

import numpy as np
import pytest

from estimator.gains import OuterLoopGains
from vehicle_sim import state as st
from vehicle_sim.controller import YawGains, control
from vehicle_sim.dynamics import output_derivatives, rk4_step, state_derivative
from vehicle_sim.params import QuadParams
from vehicle_sim.rotors import rotor_speed_sq_from_u, rotor_speeds

PARAMS = QuadParams()
GAINS = OuterLoopGains()
YAW = YawGains()


def batch_inputs(batch: int, seed: int = 21):
    rng = np.random.default_rng(seed)
    x = np.empty((batch, st.STATE_DIM))
    x[:, st.POS] = rng.uniform(-5.0, 5.0, (batch, 3))
    x[:, st.VEL] = rng.uniform(-2.0, 2.0, (batch, 3))
    x[:, st.EULER] = rng.uniform(-1.0, 1.0, (batch, 3))
    x[:, st.RATES] = rng.uniform(-2.0, 2.0, (batch, 3))
    x[:, st.THRUST] = PARAMS.hover_thrust_n * rng.uniform(0.5, 1.5, batch)
    x[:, st.THRUST_RATE] = rng.uniform(-2.0, 2.0, batch)
    x[batch // 2, st.THETA] = np.pi / 2  # one singular row inside the batch
    ref = rng.normal(0.0, 1.0, (batch, 5, 3))
    fb_pos = x[:, st.POS] + rng.normal(0.0, 0.1, (batch, 3))
    fb_vel = x[:, st.VEL] + rng.normal(0.0, 0.1, (batch, 3))
    dist = rng.normal(0.0, 0.1, (batch, 3))
    return x, ref, fb_pos, fb_vel, dist


def rows(fun, batch: int):
    """Call ``fun(sl)`` on the whole batch and on every single row; yield both."""
    whole = fun(slice(None))
    for i in range(batch):
        yield i, whole, fun(slice(i, i + 1))


@pytest.mark.parametrize("batch", [8, 37, 1024])
def test_every_function_is_bit_identical_per_row(batch):
    x, ref, fb_pos, fb_vel, dist = batch_inputs(batch)
    ctrl = control(x, ref, fb_pos, fb_vel, PARAMS, GAINS, YAW, snap_feedforward=True)
    u = ctrl.u_tilde
    checks = {
        "state_derivative": lambda sl: state_derivative(x[sl], u[sl], PARAMS, dist[sl]),
        "rk4_step": lambda sl: rk4_step(x[sl], u[sl], PARAMS, 0.01, dist[sl], substeps=2),
        "output_derivatives": lambda sl: output_derivatives(x[sl], PARAMS),
        "rotor_speed_sq_from_u": lambda sl: rotor_speed_sq_from_u(ctrl.thrust_torque[sl], PARAMS),
        "rotor_speeds": lambda sl: rotor_speeds(ctrl.rotor_speed_sq[sl]),
    }
    for field in ("u_tilde", "s", "u_psi", "thrust_torque", "rotor_speed_sq", "singular"):
        checks[f"control.{field}"] = lambda sl, f=field: getattr(
            control(x[sl], ref[sl], fb_pos[sl], fb_vel[sl], PARAMS, GAINS, YAW, True), f
        )
    step = max(1, batch // 16)  # every row at small B, a spread of rows at B = 1024
    for name, fun in checks.items():
        whole = fun(slice(None))
        for i in range(0, batch, step):
            single = fun(slice(i, i + 1))
            assert np.array_equal(single, whole[i : i + 1]), f"{name} differs at row {i}"


def test_closed_loop_trajectories_are_bit_identical_per_row():
    batch = 12
    x, ref, fb_pos, fb_vel, dist = batch_inputs(batch, seed=5)
    x[batch // 2, st.THETA] = 0.2  # no singular row: fly everyone 200 steps
    xb = x.copy()
    xs = [x[i : i + 1].copy() for i in range(batch)]
    for _ in range(200):
        out = control(xb, ref, xb[:, st.POS], xb[:, st.VEL], PARAMS, GAINS, YAW)
        xb = rk4_step(xb, out.u_tilde, PARAMS, 0.01, dist)
        for i in range(batch):
            o = control(
                xs[i], ref[i : i + 1], xs[i][:, st.POS], xs[i][:, st.VEL], PARAMS, GAINS, YAW
            )
            xs[i] = rk4_step(xs[i], o.u_tilde, PARAMS, 0.01, dist[i : i + 1])
    assert np.array_equal(np.concatenate(xs), xb)
