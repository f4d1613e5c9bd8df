"""The in-process engine: exactness without noise, the linear error model, two equal backends."""

from __future__ import annotations

import math

import numpy as np
import pytest
from engine_scenarios import short_scenario

from gcs.engine import run_mission
from gcs.planning.plan import plan_for_time, plan_path

T_S = 8.0  # a short, brisk mission: 30 m in 8 s gives a clear tracking error


@pytest.fixture(scope="module")
def scenario():
    return short_scenario()


@pytest.fixture(scope="module")
def trajectory(scenario):
    return plan_for_time(plan_path(scenario), scenario, T_S).trajectory


@pytest.fixture(scope="module")
def noise_free_run(scenario, trajectory):
    return run_mission(scenario, trajectory, noise_free=True, settle_s=2.0)


def sampled_network_error(scenario, trajectory, n_steps: int) -> np.ndarray:
    """The linear network model of the paper, sampled as the engine runs it.

    Every agent is the chain of integrators r⁗ = s with s held over each Δt (exact
    integration), s = K·(ref − z) with leaders' ref the planned r_i,d orders 0..3 and followers'
    ref Σ α_ij z_j (the true leader states, which the noise-free filter tracks). Returns the
    tracking errors ‖r_i − r_i,d‖, shape (K, N).
    """
    dt = scenario.dt_s
    g = scenario.gains
    k = np.array([g.k4_pos, g.k3_vel, g.k2_acc, g.k1_jerk])  # multiplies orders 0..3
    alpha = np.asarray(scenario.formation.alpha)
    h = np.asarray(scenario.formation.H)
    t = np.arange(n_steps) * dt
    lead = trajectory.leader_reference_many(t)  # (K, 3, 5, 3)
    n = h.shape[0]
    # z[agent, order, axis]; start on the desired configuration at rest
    z = np.zeros((n, 4, 3))
    z[:, 0, :] = h @ lead[0, :, 0, :].T
    # exact update of the 4th-order chain with constant input over dt
    phi = np.array(
        [[dt ** (c - r) / math.factorial(c - r) if c >= r else 0.0 for c in range(4)]
         for r in range(4)]
    )  # fmt: skip
    gam = np.array([dt**4 / 24, dt**3 / 6, dt**2 / 2, dt])
    err = np.zeros((n_steps, n))
    for step in range(n_steps):
        desired = h @ lead[step, :, 0, :].T  # (N, 3)
        err[step] = np.linalg.norm(z[:, 0, :] - desired, axis=1)
        ref = np.empty((n, 4, 3))
        ref[:3] = lead[step, :, :4, :].transpose(2, 1, 0)
        ref[3:] = np.einsum("fl,loa->foa", alpha, z[:3])
        s = np.einsum("o,noa->na", k, ref - z)
        z = np.einsum("rc,nca->nra", phi, z) + gam[None, :, None] * s[:, None, :]
    return err


def test_noise_free_estimates_equal_truth(noise_free_run):
    r = noise_free_run
    assert r.feasible
    err = r.series.estimation_error_m
    # with exact initial estimates and no noise the filter only sees its own Euler model's
    # discretisation residual; with noise the same errors are ~0.1 m
    assert err.max() < 2e-3, err.max()


def test_noise_free_tracking_error_matches_the_linear_model(scenario, trajectory, noise_free_run):
    r = noise_free_run
    predicted = sampled_network_error(scenario, trajectory, r.steps_run)
    actual = r.series.tracking_error_m
    peak = predicted.max()
    assert peak > 0.02  # the mission is brisk enough for the comparison to mean something
    assert np.abs(actual - predicted).max() < 0.01 * peak, np.abs(actual - predicted).max() / peak


def test_numba_and_numpy_backends_give_identical_runs(scenario, trajectory):
    a = run_mission(scenario, trajectory, backend="numba", settle_s=0.0)
    b = run_mission(scenario, trajectory, backend="numpy", settle_s=0.0)
    for name in ("pos_true_m", "pos_est_m", "rotor_speed_rad_s", "euler_rad", "tracking_error_m"):
        assert np.array_equal(getattr(a.series, name), getattr(b.series, name)), name


def test_runs_are_deterministic_for_a_seed(scenario, trajectory):
    a = run_mission(scenario, trajectory)
    b = run_mission(scenario, trajectory)
    assert np.array_equal(a.series.pos_est_m, b.series.pos_est_m)
    assert a.safety == b.safety


def test_noise_makes_estimation_errors_of_the_sensor_noise_order(scenario, trajectory):
    r = run_mission(scenario, trajectory)
    rms = np.sqrt((r.series.estimation_error_m[200:] ** 2).mean())
    assert 0.01 < rms < scenario.filter.measurement_sigma * np.sqrt(3), rms


def test_too_fast_a_mission_is_infeasible_and_stops_at_the_first_violation(scenario):
    traj = plan_for_time(plan_path(scenario), scenario, 2.0).trajectory
    r = run_mission(scenario, traj, stop_on_violation=True, noise_free=True, settle_s=20.0)
    assert not r.feasible
    v = r.first_violation
    assert v is not None and v.condition in ("rotor_speed", "tracking_error", "singularity")
    # the monitors run on blocks of 250 steps: the run ends within one block of the violation
    assert r.steps_run < r.n_steps
    assert v.t_s <= r.steps_run * scenario.dt_s < v.t_s + 250 * scenario.dt_s + 1e-9


def test_delivery_hook_drops_rows_and_the_filter_coasts_on_its_model(scenario, trajectory):
    """With a leader's rows withheld the filter still runs; estimates degrade, never NaN."""
    full = run_mission(scenario, trajectory, noise_free=True)

    def lose_leader_1(k, mask):
        mask[scenario.graph.rows_of(0)] = False
        return mask

    lossy = run_mission(scenario, trajectory, noise_free=True, delivery=lose_leader_1)
    assert np.isfinite(lossy.series.pos_est_m).all()
    assert lossy.series.estimation_error_m[:, 0].max() > full.series.estimation_error_m[:, 0].max()
