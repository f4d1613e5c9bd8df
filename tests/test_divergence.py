"""A closed loop that diverges ends the run with a `diverged` violation, in the in-process
engine logged or not, at the step where a true state or the fusion center's setpoint or
estimate of a vehicle leaves what the wire carries (inside a compiled stretch:
tests/test_compiled_loop.py; the SITL ends at the same step: tests/test_sitl_faults.py)."""

from __future__ import annotations

import json

import numpy as np
from engine_scenarios import edited_default, short_scenario

from gcs import json_out
from gcs.cli import main
from gcs.engine import run_mission
from gcs.logbook.engine_observer import run_logged
from gcs.logbook.inspect import inspect_log
from gcs.planning.plan import plan_for_time, plan_path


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


def _strict(text: str):
    """json.loads that refuses NaN and Infinity, as standard JSON parsers (jq) do."""

    def refuse(name: str):
        raise ValueError(f"not standard JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_mqs_run_json_of_a_diverged_run_is_standard_json(tmp_path, capsys):
    scenario = tmp_path / "short.toml"
    scenario.write_text(edited_default(), encoding="utf-8")  # no obstacles: clearance is inf
    argv = ["run", "--engine", "fast", "--scenario", str(scenario), "--T", "1", "--no-log"]
    assert main([*argv, "--json"]) == 1  # unsafe, not a crash (2) nor safe (0)
    out = _strict(capsys.readouterr().out)
    assert out["run"]["first_violation"]["condition"] == "diverged"
    assert out["run"]["first_violation"]["value"] is None
    assert out["run"]["safety"]["min_obstacle_clearance_m"] is None


def test_json_out_turns_every_non_finite_number_into_null():
    obj = {"a": [1.0, float("nan"), (float("inf"), -float("inf"))], "b": {"c": 2, "d": "x"}}
    assert _strict(json_out.dumps(obj)) == {"a": [1.0, None, [None, None]], "b": {"c": 2, "d": "x"}}
