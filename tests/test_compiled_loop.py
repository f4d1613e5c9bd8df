"""The engine's compiled loop (gcs.compiled_loop) flies exactly the steps the per-step path
would: same series bit for bit, same safety outcome, same filter state afterwards."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from engine_scenarios import short_scenario

from estimator.errors import FilterError
from estimator.filters import AxisFilter, SteadyStateFilter, stacked_posterior
from estimator.kalman import FilterSettings
from estimator.network import build_network
from gcs import compiled_loop, fusion
from gcs.engine import run_mission
from gcs.planning.plan import plan_for_time, plan_path
from gcs.scenario import load_scenario
from mavwire.codec import ABSURD_LIMIT


class _Watcher:
    """An observer that looks at nothing: its presence keeps the run on the per-step path."""

    def on_step(self, data) -> None:
        pass


@pytest.fixture
def flown(monkeypatch):
    """Steps flown by the compiled loop during the test."""
    steps = []
    fly = compiled_loop.CompiledLoop.fly

    def counting(self, k0, k1, x):
        k, x, escaped = fly(self, k0, k1, x)
        steps.append(k - k0)
        return k, x, escaped

    monkeypatch.setattr(compiled_loop.CompiledLoop, "fly", counting)
    return steps


def _both(sc, total_time_s, **kw):
    traj = plan_for_time(plan_path(sc), sc, total_time_s).trajectory
    fast = run_mission(sc, traj, **kw)
    slow = run_mission(sc, traj, observers=[_Watcher()], **kw)
    return fast, slow


def _assert_same_run(fast, slow):
    assert fast.steps_run == slow.steps_run
    assert fast.first_violation == slow.first_violation or (
        dataclasses.replace(fast.first_violation, value=0.0)
        == dataclasses.replace(slow.first_violation, value=0.0)
        and np.isnan(fast.first_violation.value)
        and np.isnan(slow.first_violation.value)
    )
    for name, a in fast.series.__dict__.items():
        np.testing.assert_array_equal(a, getattr(slow.series, name), err_msg=name)
    assert fast.rms_estimation_error_m == slow.rms_estimation_error_m


@pytest.mark.parametrize("noise_free", [False, True])
def test_compiled_stretches_equal_the_per_step_path(flown, noise_free):
    sc = short_scenario()
    fast, slow = _both(sc, 8.0, noise_free=noise_free, block_steps=97)
    assert fast.steps_run == fast.n_steps
    assert sum(flown) > 0.9 * fast.steps_run  # all but the steps before the filter froze
    _assert_same_run(fast, slow)
    assert fast.safety == slow.safety


def test_the_steady_filter_form_flies_compiled_too(flown):
    sc = short_scenario()
    sc = dataclasses.replace(sc, filter=dataclasses.replace(sc.filter, form="steady"))
    fast, slow = _both(sc, 4.0)
    assert sum(flown) == fast.steps_run - 1  # every step after the first
    _assert_same_run(fast, slow)


def test_a_divergence_inside_a_compiled_stretch_ends_the_run_at_the_same_step(flown):
    sc = short_scenario(extra={"disturbance_accel_sigma_m_s2": "100"})
    fast, slow = _both(sc, 3.0)
    assert fast.first_violation.condition == "diverged"
    assert 0 < sum(flown) < fast.steps_run  # it diverged after the filter froze
    _assert_same_run(fast, slow)


@pytest.mark.parametrize("limit_m", [12.0, 20.0])
def test_an_escape_inside_a_compiled_stretch_ends_where_the_per_step_path_ends(
    flown, monkeypatch, limit_m
):
    # a tighter position limit on what the fusion center sends (not on the truth): the
    # setpoints cross it mid-mission, after the filter froze, so the compiled loop meets it
    limits = np.array([limit_m, *ABSURD_LIMIT[1:]])
    monkeypatch.setattr(fusion, "WIRE_LIMITS", limits)
    monkeypatch.setattr(compiled_loop, "WIRE_LIMITS", limits)
    sc = short_scenario()
    fast, slow = _both(sc, 8.0)
    assert fast.first_violation.condition == "diverged"
    assert 250 < fast.steps_run < fast.n_steps
    # the compiled loop flew every step of the second block (from 250) up to the one it refused
    assert flown[-1] == fast.steps_run - 250
    _assert_same_run(fast, slow)
    est_m = np.abs(fast.series.pos_est_m).max()
    assert est_m <= limit_m + 0.5  # the last step flown was still inside (plus tracking error)


def test_a_recomputed_covariance_never_flies_compiled(flown):
    sc = short_scenario()
    sc = dataclasses.replace(sc, filter=dataclasses.replace(sc.filter, freeze_rtol=0.0))
    fast, slow = _both(sc, 1.0)
    assert sum(flown) == 0
    _assert_same_run(fast, slow)


def _frozen_pair(form):
    sc = load_scenario(None)
    model = build_network(sc.formation, sc.graph, sc.gains, sc.measured_orders)
    rng = np.random.default_rng(3)
    x0 = rng.normal(size=(3, 4, sc.n_agents))
    cls = AxisFilter if form == "axis" else SteadyStateFilter
    settings = FilterSettings() if form == "axis" else FilterSettings(form="steady")
    fs = [cls(model, sc.dt_s, settings, x0) for _ in range(2)]
    m0 = sc.graph.n_rows
    data = [
        (rng.normal(size=(3, 5, 3)), rng.normal(size=(3, len(sc.measured_orders), m0)))
        for _ in range(80)
    ]
    for f in fs:
        for u, y in data[:60]:
            f.step(u, y)
    return fs, data[60:]


@pytest.mark.parametrize("form", ["axis", "steady"])
def test_committed_fixed_steps_leave_the_filter_as_stepping_would(form):
    (stepped, committed), rest = _frozen_pair(form)
    assert committed.fixed_gain_state() is not None
    for u, y in rest:
        stepped.step(u, y)
    stacked, xt = committed.fixed_gain_state()
    for u, y in rest:
        ut, yt = u[:, :4, :].reshape(3, 12), y.reshape(3, -1)
        xt_prev, xt = xt, stacked_posterior(xt, ut, yt, stacked)
    committed.commit_fixed_steps(len(rest), xt_prev, ut, yt, xt)
    assert committed.k == stepped.k
    np.testing.assert_array_equal(committed.x, stepped.x)
    np.testing.assert_array_equal(committed.x_prior, stepped.x_prior)
    np.testing.assert_array_equal(committed.innovation, stepped.innovation)
    np.testing.assert_array_equal(committed.p_diag, stepped.p_diag)


def test_no_fixed_gain_to_commit_is_an_error():
    sc = load_scenario(None)
    model = build_network(sc.formation, sc.graph, sc.gains, sc.measured_orders)
    f = AxisFilter(model, sc.dt_s, FilterSettings(), np.zeros((3, 4, sc.n_agents)))
    assert f.fixed_gain_state() is None  # not converged yet
    z = np.zeros((3, 32))
    with pytest.raises(FilterError, match="not held"):
        f.commit_fixed_steps(1, z, np.zeros((3, 12)), np.zeros((3, 30)), z)
