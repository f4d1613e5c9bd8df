"""A run's log gives the views what the run itself gives them: `inputs_from_log` equals
`inputs_from_run` of the same in-process run, the `.rrd` converted from the log equals the one
saved from the run, `mqs report LOG` draws every figure, and bad logs are one line, exit 2."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from engine_scenarios import short_scenario
from test_viz_recording import read_rrd

from gcs.cli import main
from gcs.engine import run_mission
from gcs.logbook import open_log, topics
from gcs.logbook.engine_observer import EngineLogObserver, run_logged
from gcs.logbook.runinfo import RunInfo
from gcs.logbook.runlog import RunLog
from gcs.planning.plan import plan_for_time, plan_path
from gcs.viz import entities as ent
from gcs.viz.columns import ViewOptions
from gcs.viz.figures import FIGURES
from gcs.viz.from_log import LogViewError, inputs_from_log, missing_series, skipped_figures
from gcs.viz.inputs import PositionSigmaRecorder, inputs_from_run
from gcs.viz.report import report_numbers
from gcs.viz.rerun_view import save_recording

T_S = 8.0
#: columns the log holds as float64 arrays (bit for bit) and columns recomputed from them
LOGGED = ("t_s", "pos_true_m", "pos_desired_m", "pos_est_m", "rotor_speed_rad_s", "euler_rad")
RECOMPUTED = (
    "tracking_error_m",
    "estimation_error_m",
    "min_separation_m",
    "obstacle_clearance_m",
    "certificate_m",
)


@dataclasses.dataclass(frozen=True)
class _Plan:
    path: object


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """A short logged in-process run (T = 8 s) and the views' inputs made from the run."""
    sc = short_scenario()
    path_plan = plan_path(sc)
    traj = plan_for_time(path_plan, sc, T_S).trajectory
    sigma = PositionSigmaRecorder()
    log = tmp_path_factory.mktemp("fromlog") / "run.mcap"
    run = run_logged(sc, traj, log, waypoints_m=path_plan.waypoints_m, observers=[sigma])
    from_run = inputs_from_run(run, sc, _Plan(path_plan), pos_std_m=sigma.pos_std_m)
    return sc, run, log, from_run


def test_series_from_the_log_equal_the_runs(logged):
    _sc, run, log, want = logged
    got = inputs_from_log(log)
    assert got.n_steps == run.steps_run == int(round(T_S / 0.01)) + 1
    for name in LOGGED:
        assert np.array_equal(getattr(got.series, name), getattr(want.series, name)), name
    for name in RECOMPUTED:
        np.testing.assert_allclose(
            getattr(got.series, name), getattr(want.series, name), rtol=1e-12, atol=0, err_msg=name
        )
    assert np.array_equal(got.pos_std_m, want.pos_std_m)
    # the result went through JSON, which writes inf (no obstacle) as null
    assert got.result == json.loads(json.dumps(want.result).replace("Infinity", "null"))
    assert missing_series(got) == () and skipped_figures(got) == {}


def test_scene_from_the_log_equals_the_runs(logged):
    _sc, _run, log, want = logged
    got = inputs_from_log(log).scene
    for f in dataclasses.fields(got):
        a, b = getattr(got, f.name), getattr(want.scene, f.name)
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, b), f.name
        else:
            assert a == b, f.name
    assert got.total_time_s == T_S


def test_view_saves_the_recording_beside_the_log_equal_to_the_runs(logged, tmp_path, capsys):
    _sc, _run, log, want = logged
    assert main(["view", str(log)]) == 0
    rrd = log.with_suffix(".rrd")
    assert str(rrd) in capsys.readouterr().out
    rows, static = read_rrd(rrd)
    k, n = want.n_steps, want.scene.n_agents
    for entity in ent.per_agent_plot_entities(n):
        assert len(rows[entity]["step"]) == k, entity
    opt = ViewOptions()
    n_scene = len(range(0, k, opt.scene_stride_steps))
    for entity in (ent.AGENTS_TRUE, ent.AGENTS_ESTIMATE, ent.AGENTS_COVARIANCE, ent.SENSING_GRAPH):
        assert len(rows[entity]["step"]) == n_scene, entity
    assert len(rows[ent.TRAILS]["step"]) == len(range(0, k, opt.trail_stride_steps))
    assert ent.WAYPOINTS in static and ent.LEADER_PATHS in static
    att = np.array(rows[ent.agent_entity(ent.ATTITUDE, 3)]["Scalars:scalars"])
    assert np.allclose(np.radians(att), want.series.euler_rad[:, 3, :], rtol=1e-12, atol=1e-15)
    # the recording saved from the run itself holds the very same rows
    from_run, _ = read_rrd(save_recording(want, tmp_path / "run.rrd"))
    assert rows.keys() == from_run.keys()
    for entity in rows:
        assert rows[entity] == from_run[entity], entity


def test_view_writes_where_rrd_says(logged, tmp_path):
    _sc, _run, log, _want = logged
    out = tmp_path / "elsewhere.rrd"
    assert main(["view", str(log), "--rrd", str(out)]) == 0
    rows, _ = read_rrd(out)
    assert len(rows[ent.CERTIFICATE_VALUE]["step"]) == int(round(T_S / 0.01)) + 1


def test_report_from_a_log_writes_every_figure_and_the_runs_numbers(logged, tmp_path, capsys):
    _sc, run, log, want = logged
    out = tmp_path / "rep"
    status = main(["report", str(log), "--out", str(out)])
    assert status == (0 if run.feasible else 1)
    for stem in FIGURES:
        assert (out / f"{stem}.png").stat().st_size > 10_000, stem
    summary = json.loads((out / "summary.json").read_text())
    assert summary == json.loads(json.dumps(report_numbers(want).to_dict()))
    assert "skipped" not in capsys.readouterr().out


class _NoDesired:
    """A RunLog that drops the desired record, as the SITL fusion center's log has none."""

    def __init__(self, log):
        self._log = log

    def desired(self, *args):
        pass

    def __getattr__(self, name):
        return getattr(self._log, name)


class _SitlLikeObserver(EngineLogObserver):
    """The observer without Euler angles in the truth record (as before, and as the SITL) and
    without desired records."""

    def __init__(self, log, sc):
        super().__init__(_NoDesired(log), sc)

    def _truth(self, k, t_ns, data):
        self.log.truth(k, t_ns, data.truth, data.rotor_speed_rad_s)


def test_a_log_without_euler_or_desired_skips_only_the_attitude_figure(tmp_path, capsys):
    sc = short_scenario()
    path_plan = plan_path(sc)
    traj = plan_for_time(path_plan, sc, T_S).trajectory
    log_path = tmp_path / "old.mcap"
    info = RunInfo(sc.source, sc.text, sc.seed, (), "fast")
    with RunLog(log_path, decode=()) as log:
        n_steps = int(round(T_S / sc.dt_s)) + 1
        log.start(info, dt_s=sc.dt_s, total_time_s=T_S, settle_s=0.0, n_steps=n_steps)
        run = run_mission(sc, traj, observers=[_SitlLikeObserver(log, sc)])
        log.close(run)
    with open_log(log_path) as reader:
        assert topics.DESIRED not in reader.topics()
    inputs = inputs_from_log(log_path)
    assert np.all(np.isnan(inputs.series.euler_rad))
    assert np.array_equal(inputs.series.pos_true_m, run.series.pos_true_m)
    # the desired positions recomputed along the plan are the engine's, bit for bit
    assert np.array_equal(inputs.series.pos_desired_m, run.series.pos_desired_m)
    np.testing.assert_allclose(
        inputs.series.tracking_error_m, run.series.tracking_error_m, rtol=1e-12, atol=0
    )
    assert missing_series(inputs) == ("euler_rad",)
    out = tmp_path / "rep"
    main(["report", str(log_path), "--out", str(out)])
    assert "skipped: fig8_attitude" in capsys.readouterr().out
    assert not (out / "fig8_attitude.png").exists()
    for stem in FIGURES:
        if stem != "fig8_attitude":
            assert (out / f"{stem}.png").exists(), stem
    assert (
        "fig8_attitude is not drawn: the log has no euler_rad" in (out / "summary.md").read_text()
    )
    assert main(["view", str(log_path)]) == 0
    assert "note: the log has no euler_rad" in capsys.readouterr().err
    rows, _ = read_rrd(log_path.with_suffix(".rrd"))
    assert len(rows[ent.agent_entity(ent.TRACKING, 0)]["step"]) == inputs.n_steps


def _one_line_exit_2(capsys, argv, match):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"mqs {argv[0]}: error: "), err
    assert match in err, err


def test_bad_logs_are_one_line_and_exit_2(logged, tmp_path, capsys):
    _sc, _run, log, _want = logged
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not a log at all")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    bare = tmp_path / "bare.mcap"  # metadata but no per-step records (like a SITL log)
    sc = short_scenario()
    with RunLog(bare) as rl:
        info = RunInfo(sc.source, sc.text, sc.seed, (), "sitl")
        rl.start(info, dt_s=sc.dt_s, total_time_s=1.0, settle_s=0.0, n_steps=101)
    for cmd in (["view"], ["report", "--out", str(tmp_path / "r")]):
        _one_line_exit_2(capsys, [*cmd, str(tmp_path / "nope.mcap")], "does not exist")
        _one_line_exit_2(capsys, [*cmd, str(tmp_path)], "is a directory")
        _one_line_exit_2(capsys, [*cmd, str(garbage)], "not an MCAP file")
        _one_line_exit_2(capsys, [*cmd, str(cut)], "truncated")
        _one_line_exit_2(capsys, [*cmd, str(bare)], "has no /fc/estimate")
    _one_line_exit_2(capsys, ["view", str(log), "--rrd", str(tmp_path / "x.mcap")], "end in .rrd")
    _one_line_exit_2(capsys, ["report", str(log), "--T", "3"], "--T cannot be used with a LOG")
    with pytest.raises(LogViewError, match="bare.mcap has no /fc/estimate"):
        inputs_from_log(bare)


def _hand_written_log(path, sc, n_steps, *, bad=None, result=None):
    """A log of `n_steps` steps with seeded random arrays, written through RunLog; `bad` maps
    (kind, step) to a replacement step number or array shape, to damage one record."""
    rng = np.random.default_rng(7)
    n = sc.n_agents
    bad = bad or {}
    with RunLog(path, decode=()) as log:
        log.start(
            RunInfo(sc.source, sc.text, sc.seed, (), "fast"),
            dt_s=sc.dt_s,
            total_time_s=T_S,
            settle_s=0.0,
            n_steps=n_steps,
        )
        for k in range(n_steps):
            t_ns = k * 10_000_000
            x_shape = bad.get(("x", k), (3, 4, n))
            log.estimate(
                bad.get(("estimate", k), k), t_ns, rng.random(x_shape), rng.random((3, 4, n))
            )
            log.desired(k, t_ns, rng.random((n, 3)), rng.random((n, 5, 3)))
            if k < bad.get("truth_steps", n_steps):
                log.truth(k, t_ns, rng.random((n, 4, 3)), 600 + rng.random((n, 4)))
        log.close(result)


def test_hand_written_logs_keep_common_steps_and_name_bad_records(tmp_path):
    sc = short_scenario()
    ok = tmp_path / "ok.mcap"
    _hand_written_log(ok, sc, 5, bad={"truth_steps": 3})
    inputs = inputs_from_log(ok)  # truth ends early (a salvaged log): the common steps
    assert inputs.n_steps == 3 and inputs.result is None
    assert np.array_equal(inputs.series.t_s, np.arange(3) * sc.dt_s)
    for name, bad, match in (
        ("gap", {("estimate", 2): 3}, r"/fc/estimate record 2 is for step 3, expected step 2"),
        (
            "shape",
            {("x", 1): (3, 4, 2)},
            r"x of step 1 has shape \(3, 4, 2\), expected \(3, 4, 8\)",
        ),
    ):
        p = tmp_path / f"{name}.mcap"
        _hand_written_log(p, sc, 4, bad=bad)
        with pytest.raises(LogViewError, match=match):
            inputs_from_log(p)
    p = tmp_path / "result.mcap"
    _hand_written_log(p, sc, 2, result={"steps_run": 2, "first_violation": None})
    with pytest.raises(LogViewError, match="/run/result record has no feasible"):
        inputs_from_log(p)
