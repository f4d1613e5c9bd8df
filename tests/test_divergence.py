"""A closed loop that diverges ends the run with a `diverged` violation, in the in-process
engine whichever path flies the step (compiled, per step, logged), at the step where a true
state or the fusion center's setpoint or estimate of a vehicle leaves what the wire carries
(the SITL ends at the same step: tests/test_sitl_faults.py)."""

from __future__ import annotations

import numpy as np
import pytest
from engine_scenarios import short_scenario
from test_compiled_loop import _assert_same_run, _both, flown  # noqa: F401 - a fixture

from gcs import compiled_loop, fusion
from gcs.engine import run_mission
from gcs.logbook.engine_observer import run_logged
from gcs.logbook.inspect import inspect_log
from gcs.planning.plan import plan_for_time, plan_path
from mavwire.codec import ABSURD_LIMIT


def test_a_too_short_mission_ends_as_diverged_logged_or_not(tmp_path):
    # 1 s for the 30 m path: the estimates run away while every truth is still near the path
    sc = short_scenario()
    traj = plan_for_time(plan_path(sc), sc, 1.0).trajectory
    bare = run_mission(sc, traj)
    log = tmp_path / "run.mcap"
    logged = run_logged(sc, traj, log, offload=True)  # encodes every frame it logs
    for run in (bare, logged):
        assert run.first_violation.condition == "diverged"
        assert 0 < run.steps_run < run.n_steps and not run.feasible
    assert logged.first_violation.agent_id == bare.first_violation.agent_id
    assert logged.first_violation.t_s == bare.first_violation.t_s
    np.testing.assert_array_equal(logged.series.pos_est_m, bare.series.pos_est_m)
    # what ended it is the setpoint/estimate check: the true states are nowhere near the limit
    assert np.abs(bare.series.pos_true_m).max() < 1e3
    rep = inspect_log(log)
    assert rep.first_violation["condition"] == "diverged"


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
