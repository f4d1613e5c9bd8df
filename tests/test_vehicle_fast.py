"""The compiled backend and the swarm-sensing path agree with the per-vehicle numpy reference."""

import numpy as np
import pytest

from estimator.gains import OuterLoopGains
from vehicle_sim import state as st
from vehicle_sim.controller import YawGains, control
from vehicle_sim.dynamics import output_derivatives, rk4_step
from vehicle_sim.errors import SensorConfigError, ShapeError
from vehicle_sim.numba_backend import control_fast, output_derivatives_fast, rk4_step_fast
from vehicle_sim.numba_sensing import SwarmSensorFast
from vehicle_sim.params import QuadParams
from vehicle_sim.sensors import draw_disturbance, measure_absolute, measure_relative
from vehicle_sim.swarm_sensing import SensingPlan, sense_swarm

PARAMS = QuadParams()
GAINS = OuterLoopGains()
YAW = YawGains()


def quintic(t_s: float, a_m: np.ndarray, b_m: np.ndarray, duration_s: float) -> np.ndarray:
    tau = min(max(t_s / duration_s, 0.0), 1.0)
    beta = [
        6 * tau**5 - 15 * tau**4 + 10 * tau**3,
        30 * tau**4 - 60 * tau**3 + 30 * tau**2,
        120 * tau**3 - 180 * tau**2 + 60 * tau,
        360 * tau**2 - 360 * tau + 60,
        720 * tau - 360,
    ]
    out = np.array([beta[o] / duration_s**o * (b_m - a_m) for o in range(5)])
    out[0] += a_m
    return out


@pytest.mark.parametrize("snap_feedforward", [False, True])
def test_numba_backend_matches_numpy_over_a_quintic_segment(snap_feedforward):
    rng = np.random.default_rng(9)
    batch, duration_s, dt_s = 4, 3.0, 0.01
    a_m = rng.uniform(-3.0, 3.0, (batch, 3))
    b_m = a_m + rng.uniform(-4.0, 4.0, (batch, 3))
    x_np = st.hover_state(a_m, PARAMS)
    x_nb = x_np.copy()
    dist = rng.normal(0.0, 0.1, (int(duration_s / dt_s), batch, 3))
    scale = 1.0 + np.abs(b_m).max()
    worst = 0.0
    for k in range(int(duration_s / dt_s)):
        ref = np.stack([quintic(k * dt_s, a_m[i], b_m[i], duration_s) for i in range(batch)])
        c_np = control(
            x_np, ref, x_np[:, st.POS], x_np[:, st.VEL], PARAMS, GAINS, YAW, snap_feedforward
        )
        c_nb = control_fast(
            x_nb, ref, x_nb[:, st.POS], x_nb[:, st.VEL], PARAMS, GAINS, YAW, snap_feedforward
        )
        for f in ("u_tilde", "s", "u_psi", "rotor_speed_sq"):
            a, b = getattr(c_np, f), getattr(c_nb, f)
            assert np.all(np.abs(a - b) <= 1e-12 * (1.0 + np.abs(a))), f
        truth_np, truth_nb = output_derivatives(x_np, PARAMS), output_derivatives_fast(x_nb, PARAMS)
        assert np.all(np.abs(truth_np - truth_nb) <= 1e-12 * (1.0 + np.abs(truth_np)))
        x_np = rk4_step(x_np, c_np.u_tilde, PARAMS, dt_s, dist[k])
        x_nb = rk4_step_fast(x_nb, c_nb.u_tilde, PARAMS, dt_s, dist[k])
        worst = max(worst, np.abs(x_np - x_nb).max() / scale)
    assert worst <= 1e-12
    assert np.abs(x_np[:, st.POS] - b_m).max() < 0.5  # it really flew the segment


def test_numba_backend_batch_rows_equal_single_calls():
    rng = np.random.default_rng(4)
    x = st.hover_state(rng.uniform(-3, 3, (16, 3)), PARAMS)
    x[:, st.EULER] = rng.uniform(-1.0, 1.0, (16, 3))
    x[:, st.RATES] = rng.uniform(-1.0, 1.0, (16, 3))
    x[5, st.THETA] = np.pi / 2
    ref = rng.normal(size=(16, 5, 3))
    dist = rng.normal(0.0, 0.1, (16, 3))
    whole = control_fast(x, ref, x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW, True)
    x_next = rk4_step_fast(x, whole.u_tilde, PARAMS, 0.01, dist, substeps=2)
    for i in range(16):
        sl = slice(i, i + 1)
        one = control_fast(x[sl], ref[sl], x[sl, st.POS], x[sl, st.VEL], PARAMS, GAINS, YAW, True)
        for f in ("u_tilde", "s", "u_psi", "thrust_torque", "rotor_speed_sq", "singular"):
            assert np.array_equal(getattr(one, f), getattr(whole, f)[sl]), (f, i)
        step = rk4_step_fast(x[sl], whole.u_tilde[sl], PARAMS, 0.01, dist[sl], substeps=2)
        assert np.array_equal(step, x_next[sl])


def test_numba_control_flags_singular_rows_like_numpy():
    x = st.hover_state(np.zeros((4, 3)), PARAMS)
    x[1, st.THETA] = np.pi / 2
    x[2, st.THRUST] = 0.0
    x[3, st.PHI] = -np.pi / 2
    ref = np.random.default_rng(0).normal(size=(4, 5, 3))
    a = control(x, ref, x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW)
    b = control_fast(x, ref, x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW)
    assert a.singular.tolist() == b.singular.tolist() == [False, True, True, True]
    for f in ("u_tilde", "s", "u_psi", "thrust_torque", "rotor_speed_sq", "singular_margin"):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=1e-12, atol=1e-300)
        assert np.all(np.isfinite(getattr(b, f)))


def make_plan():
    # 8 agents; follower 3 measures 0, 4, 6 (the paper's "agent 4 measures 1, 5, 7").
    edges = [
        (3, 0),
        (3, 4),
        (3, 6),
        (4, 1),
        (4, 3),
        (4, 7),
        (5, 2),
        (5, 6),
        (5, 7),
        (6, 0),
        (6, 2),
        (6, 5),
        (7, 1),
        (7, 4),
        (7, 5),
    ]
    return SensingPlan(8, tuple(edges), (0, 1, 2, 3)), edges


@pytest.mark.parametrize("orders", [(0,), (0, 1), (0, 1, 2, 3)])
def test_swarm_sensing_equals_per_vehicle_calls_draw_for_draw(orders):
    plan_full, edges = make_plan()
    plan = SensingPlan(8, plan_full.edges, orders)
    truth = np.random.default_rng(1).normal(size=(8, 4, 3))
    seeds = np.random.SeedSequence(2024).spawn(8)
    rngs_a = [np.random.default_rng(s) for s in seeds]
    rngs_b = [np.random.default_rng(s) for s in seeds]
    meas, dist = sense_swarm(plan, truth, 0.1, 0.2, rngs_a)
    rows, dists = [], []
    for i in range(8):
        if i < 3:
            rows.append(measure_absolute(truth[i], orders, 0.1, rngs_b[i]))
        else:
            nbrs = [j for (f, j) in edges if f == i]
            rows.append(measure_relative(truth[i], truth[nbrs], orders, 0.1, rngs_b[i]))
        dists.append(draw_disturbance(0.2, rngs_b[i]))
    assert np.array_equal(meas, np.concatenate(rows, axis=1))
    assert np.array_equal(dist, np.stack(dists))
    # Every generator was advanced by exactly its own draws.
    for ra, rb in zip(rngs_a, rngs_b, strict=True):
        assert ra.bit_generator.state == rb.bit_generator.state
    # The compiled sensor draws the same numbers from the same generators, step after step.
    rngs_ref = [np.random.default_rng(s) for s in seeds]
    rngs_c = [np.random.default_rng(s) for s in seeds]
    fast = SwarmSensorFast(plan, rngs_c)
    for step in range(3):
        if step == 1:  # Python-side draws in between stay in the same stream
            rngs_c[5].standard_normal(7)
            rngs_ref[5].standard_normal(7)
        m_ref, d_ref = sense_swarm(plan, truth, 0.1, 0.2, rngs_ref)
        m_fast, d_fast = fast.sense(truth, 0.1, 0.2)
        assert np.array_equal(m_fast, m_ref) and np.array_equal(d_fast, d_ref)
    for ra, rc in zip(rngs_ref, rngs_c, strict=True):
        assert ra.bit_generator.state == rc.bit_generator.state


def test_swarm_sensing_rejects_bad_plans_and_inputs():
    plan, _ = make_plan()
    with pytest.raises(SensorConfigError, match="agent 2 measures agent 1"):
        SensingPlan(8, ((1, 0),), (0,))
    with pytest.raises(SensorConfigError, match="ascending follower"):
        SensingPlan(8, ((4, 0), (3, 0)), (0,))
    with pytest.raises(SensorConfigError, match="orders"):
        SensingPlan(8, ((3, 0),), (2, 1))
    with pytest.raises(ShapeError, match="truth"):
        sense_swarm(plan, np.zeros((7, 4, 3)), 0.1, 0.1, [np.random.default_rng(0)] * 8)
    with pytest.raises(SensorConfigError, match="generators"):
        sense_swarm(plan, np.zeros((8, 4, 3)), 0.1, 0.1, [np.random.default_rng(0)] * 7)
