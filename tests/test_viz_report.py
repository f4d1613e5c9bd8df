"""The report writes every figure as a valid, non-empty PNG, and its summary's numbers equal
the run's result (a short real run of the in-process engine, and a synthetic run)."""

import json
import struct

import numpy as np
import pytest
from matplotlib.image import imread
from test_viz_recording import read_rrd
from test_viz_synthetic import synthetic_inputs

from gcs.engine import run_mission
from gcs.planning.trajectory import build_leader_trajectory
from gcs.scenario import load_scenario
from gcs.viz import entities as ent
from gcs.viz.errors import VizError
from gcs.viz.figures import FIGURES, segment_window, write_figures
from gcs.viz.inputs import PositionSigmaRecorder, inputs_from_run
from gcs.viz.report import render_summary, report_numbers, write_report
from gcs.viz.rerun_view import save_recording

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_valid_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    width, height = struct.unpack(">II", data[16:24])  # IHDR follows the magic
    assert data[12:16] == b"IHDR" and width > 200 and height > 200, path
    pixels = imread(path)
    assert pixels.std() > 0.01, f"{path} is blank"  # something was drawn


@pytest.fixture(scope="module")
def short_run():
    """2 s of the embedded scenario on a 1.5 m leg from its start, with the real engine."""
    scenario = load_scenario(None)
    start = np.asarray(scenario.planning.start_m, dtype=float)
    waypoints = np.array([start, start + [1.2, 0.9, 0.0]])
    traj = build_leader_trajectory(waypoints, 2.0, np.asarray(scenario.ref_xy_m)[:3])
    sigma = PositionSigmaRecorder()
    result = run_mission(scenario, traj, observers=[sigma])
    return scenario, traj, result, sigma.pos_std_m


def test_report_of_a_real_run_equals_its_result(short_run, tmp_path):
    scenario, traj, result, std = short_run
    inputs = inputs_from_run(result, scenario, traj, pos_std_m=std)
    files = write_report(inputs, tmp_path / "report")
    assert set(files.figures) == set(FIGURES)
    for path in files.figures.values():
        assert_valid_png(path)
    saved = json.loads(files.summary_json.read_text())
    safety = result.safety
    assert saved["max_tracking_error_m"] == safety["max_tracking_error_m"]
    assert saved["max_rotor_speed_rad_s"] == safety["max_rotor_speed_rad_s"]
    assert saved["min_separation_m"] == safety["min_separation_m"]
    assert saved["min_certificate_m"] == safety["min_certificate_m"]
    assert saved["max_estimation_error_m"] == result.max_estimation_error_m
    assert np.allclose(saved["rms_estimation_error_m"], result.rms_estimation_error_m, rtol=1e-12)
    assert saved["feasible"] == result.feasible
    assert saved["steps"] == result.steps_run
    md = files.summary_md.read_text()
    assert f"| {max(safety['max_tracking_error_m']):.6g} |" in md
    assert f"| {max(safety['max_rotor_speed_rad_s']):.6g} |" in md
    assert "| T* by bisection (s) | — | 640 |" in md  # no bisection in this run
    for path in files.figures.values():
        assert f"]({path.name})" in md


def test_recording_of_a_real_run_has_one_row_per_step(short_run, tmp_path):
    scenario, traj, result, std = short_run
    inputs = inputs_from_run(result, scenario, traj, pos_std_m=std)
    rows, _ = read_rrd(save_recording(inputs, tmp_path / "run.rrd"))
    for entity in ent.per_agent_plot_entities(scenario.formation.n_agents):
        assert len(rows[entity]["step"]) == result.steps_run
    cov = np.array(rows[ent.AGENTS_COVARIANCE]["Ellipsoids3D:half_sizes"])
    assert np.all(cov > 0)  # a real filter's posterior


def test_write_figures_from_an_in_memory_run(short_run, tmp_path):
    scenario, traj, result, _ = short_run
    paths = write_figures(result, scenario, traj, tmp_path / "figs")
    assert sorted(p.name for p in paths.values()) == sorted(f"{s}.png" for s in FIGURES)


def test_synthetic_report_flags_a_violation_the_series_shows(tmp_path):
    inputs = synthetic_inputs(total_time_s=1.0, with_std=False)
    inputs.series.tracking_error_m[50, 4] = 0.75  # above δ = 0.5
    numbers = report_numbers(inputs, t_star_s=123.0)
    assert not numbers.feasible
    assert numbers.max_tracking_error_m[4] == 0.75
    md = render_summary(numbers)
    assert "| T* by bisection (s) | 123 | 640 |" in md
    assert "| both safety conditions held | no | yes |" in md
    assert "max tracking error (m), agent 5 | 0.75 |" in md


def test_segment_window_covers_its_segment_only():
    inputs = synthetic_inputs(total_time_s=4.0)
    starts = inputs.scene.segment_start_s
    rows = segment_window(inputs.scene, inputs.series, 1)
    t = inputs.series.t_s[rows]
    assert t.min() >= starts[1] and t.max() <= starts[2]
    with pytest.raises(VizError, match="segment 5"):
        segment_window(inputs.scene, inputs.series, 5)


def test_report_needs_a_recorded_run(short_run, tmp_path):
    scenario, traj, result, _ = short_run
    from dataclasses import replace

    with pytest.raises(VizError, match="record=True"):
        inputs_from_run(replace(result, series=None), scenario, traj)
    (tmp_path / "file").write_text("x")
    with pytest.raises(VizError, match="not a folder"):
        write_report(synthetic_inputs(total_time_s=0.3), tmp_path / "file")


def test_moving_rms_equals_the_direct_window_mean():
    from gcs.viz.figures import moving_rms

    x = np.random.default_rng(3).standard_normal((50, 4))
    got = moving_rms(x, 7)
    for k in (0, 3, 25, 49):
        lo, hi = max(0, k - 3), min(50, k + 4)
        assert np.allclose(got[k], np.sqrt(np.mean(x[lo:hi] ** 2, axis=0)))
    with pytest.raises(VizError, match="window"):
        moving_rms(x, 0)
