"""vehicle_sim.numba_swarm: the fused per-step kernels equal the kernels called one by one."""

import numpy as np

from gcs.scenario import load_scenario
from mavwire.codec import ABSURD_LIMIT, to_wire_precision
from vehicle_sim.numba_backend import control_fast, output_derivatives_fast, rk4_step_fast
from vehicle_sim.numba_sensing import SwarmSensorFast
from vehicle_sim.numba_swarm import SwarmKernels
from vehicle_sim.onboard import vehicle_generators
from vehicle_sim.state import hover_state
from vehicle_sim.swarm_sensing import SensingPlan


def _setup(seed: int):
    sc = load_scenario(None)
    plan = SensingPlan(sc.n_agents, sc.graph.edges, sc.measured_orders)
    fused = SwarmKernels(
        plan, vehicle_generators(seed, sc.n_agents), sc.quad, sc.gains, sc.yaw_gains,
        sc.snap_feedforward, sc.dt_s, ABSURD_LIMIT[:4],
    )  # fmt: skip
    single = SwarmSensorFast(plan, vehicle_generators(seed, sc.n_agents))
    rng = np.random.default_rng(seed)
    x = hover_state(rng.uniform(-5, 5, (sc.n_agents, 3)), sc.quad)
    x[:, 3:6] = rng.normal(0, 1, (sc.n_agents, 3))
    x[:, 6:9] = rng.normal(0, 0.1, (sc.n_agents, 3))
    return sc, fused, single, x, rng


def test_fused_step_is_bit_identical_to_the_kernels_one_by_one() -> None:
    sc, fused, single, x, rng = _setup(3)
    xs = x.copy()
    for _ in range(20):
        truth, meas, dist, gone, any_gone = fused.observe(x, 0.1, 0.1)
        truth_s = output_derivatives_fast(xs, sc.quad)
        meas_s, dist_s = single.sense(to_wire_precision(truth_s), 0.1, 0.1)
        assert not any_gone and not gone.any()
        assert np.array_equal(truth, truth_s)
        assert np.array_equal(meas, to_wire_precision(meas_s))
        assert np.array_equal(dist, dist_s)
        ref = to_wire_precision(truth_s[:, :, :] + rng.normal(0, 0.2, truth_s.shape))
        ref = np.concatenate([ref, np.zeros((sc.n_agents, 1, 3))], axis=1)
        fb_pos, fb_vel = to_wire_precision(xs[:, :3]), to_wire_precision(xs[:, 3:6])
        x, w2, singular = fused.act(x, ref, fb_pos, fb_vel, dist)
        ctrl = control_fast(
            xs, ref, fb_pos, fb_vel, sc.quad, sc.gains, sc.yaw_gains,
            snap_feedforward=sc.snap_feedforward,
        )  # fmt: skip
        xs = rk4_step_fast(xs, ctrl.u_tilde, sc.quad, sc.dt_s, disturbance_accel_m_s2=dist_s)
        assert np.array_equal(x, xs)
        assert np.array_equal(w2, ctrl.rotor_speed_sq)
        assert np.array_equal(singular, ctrl.singular)


def test_a_vehicle_beyond_the_wire_stops_sensing_and_keeps_the_draws() -> None:
    sc, fused, single, x, _ = _setup(5)
    x[6, 4] = 2.0 * ABSURD_LIMIT[1]  # agent 7's velocity: beyond what the wire carries
    _, meas, _, gone, any_gone = fused.observe(x, 0.1, 0.1)
    assert any_gone and gone.tolist() == [i == 6 for i in range(sc.n_agents)]
    assert not meas.any()
    # no generator advanced: the next draws equal a fresh sensor's first ones
    x[6, 4] = 0.0
    truth, meas, dist, _, any_gone = fused.observe(x, 0.1, 0.1)
    meas_s, dist_s = single.sense(to_wire_precision(truth), 0.1, 0.1)
    assert not any_gone
    assert np.array_equal(meas, to_wire_precision(meas_s)) and np.array_equal(dist, dist_s)
