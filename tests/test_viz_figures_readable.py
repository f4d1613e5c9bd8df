"""The report's figures show what they claim (#23 item 19): fig7 the rotor that reached the
run's highest speed, fig5 the tracking error beside tracks that coincide at path scale, fig4
the inflated obstacles and a real Γ_j, the safety figure the obstacle clearance, and at N > 10
colours and legends that stay readable."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.engine import run_mission
from gcs.planning.plan import inflation_radius_m, plan_for_time, plan_path
from gcs.scenario import load_scenario, parse_scenario
from gcs.scenario_generate import generate_scenario_text
from gcs.viz.figures import (
    MAX_LEGEND_AGENTS,
    errors_figure,
    fastest_rotor,
    obstacle_map_figure,
    rotor_speed_figure,
    safety_figure,
    segment_trajectories_figure,
    segment_window,
    sensing_graph_figure,
)
from gcs.viz.inputs import inputs_from_run
from gcs.viz.report import render_summary, report_numbers


def _inputs(sc, total_time_s):
    plan = plan_for_time(plan_path(sc), sc, total_time_s)
    result = run_mission(sc, plan.trajectory, settle_s=1.0)
    return inputs_from_run(result, sc, plan_path(sc))


@pytest.fixture(scope="module")
def default_run():
    return _inputs(load_scenario(None), 50.0)


@pytest.fixture(scope="module")
def large_run():
    sc = parse_scenario(generate_scenario_text(16, 2.0), "<16 agents>")
    return _inputs(sc, 80.0)


def _lines(ax):
    return [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2]


def test_fig7_shows_the_rotor_that_reached_the_highest_speed(default_run):
    s = default_run.series
    a, r, k = fastest_rotor(s)
    assert s.rotor_speed_rad_s[k, a, r] == np.nanmax(s.rotor_speed_rad_s)
    ax = rotor_speed_figure(default_run.scene, s).axes[0]
    (line,) = _lines(ax)
    np.testing.assert_array_equal(line.get_ydata(), s.rotor_speed_rad_s[:, a, r])
    assert f"agent {a + 1}" in ax.get_title() and f"Rotor {r + 1}" in ax.get_title()
    marks = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
    assert marks and marks[0].get_ydata()[0] == s.rotor_speed_rad_s[k, a, r]
    # asked for the paper's agent 4, rotor 1, it shows that one
    ax4 = rotor_speed_figure(default_run.scene, s, agent=3, rotor=0).axes[0]
    np.testing.assert_array_equal(_lines(ax4)[0].get_ydata(), s.rotor_speed_rad_s[:, 3, 0])


def test_fig5_has_the_tracking_error_of_the_segment_beside_the_tracks(default_run):
    scene, s = default_run.scene, default_run.series
    tracks, errors = segment_trajectories_figure(scene, s).axes
    rows = segment_window(scene, s, 1)
    shown = _lines(errors)
    assert len(shown) == scene.n_agents
    for i, line in enumerate(shown):
        np.testing.assert_array_equal(line.get_ydata(), s.tracking_error_m[rows, i])
    assert any(ln.get_ydata()[0] == scene.delta_m for ln in errors.get_lines())  # δ line


def test_fig4_outlines_the_inflated_obstacles_and_names_the_waypoints(default_run):
    scene = default_run.scene
    sc = load_scenario(None)
    assert scene.inflation_radius_m == pytest.approx(inflation_radius_m(sc)) and scene.obstacles
    ax = obstacle_map_figure(scene, default_run.series).axes[0]
    outlines = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
    assert len(outlines) == len(scene.obstacles)
    for ob, line in zip(scene.obstacles, outlines, strict=True):
        x, y = line.get_xdata(), line.get_ydata()
        z_mid = (
            0.5 * (ob.min_m[2] + ob.max_m[2])
            if hasattr(ob, "min_m")
            else 0.5 * (ob.z_min_m + ob.z_max_m)
        )
        xy = np.column_stack([x, y, np.full(len(x), z_mid)])
        # every outline point is the inflation radius from its obstacle (at a height inside it)
        np.testing.assert_allclose(ob.distance_m(xy), scene.inflation_radius_m, atol=1e-9)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert r"waypoints $\Gamma_j$" in labels and not any("Γ_j" in t for t in labels)


def test_the_safety_figure_shows_the_obstacle_clearance_against_epsilon(default_run):
    scene, s = default_run.scene, default_run.series
    _, clear = safety_figure(scene, s).axes
    (line,) = _lines(clear)
    np.testing.assert_array_equal(line.get_ydata(), s.obstacle_clearance_m)
    assert any(ln.get_ydata()[0] == scene.vehicle_radius_m for ln in clear.get_lines())


def test_fig1a_alpha_labels_sit_beside_the_nodes(default_run):
    scene = default_run.scene
    ax = sensing_graph_figure(scene).axes[0]
    labels = [t for t in ax.texts if t.get_text().startswith("α")]
    assert len(labels) == scene.n_agents - 3
    for f, t in enumerate(labels):
        np.testing.assert_array_equal(t.xy, scene.ref_xy_m[3 + f])  # anchored at its node
        assert t.get_anncoords() == "offset points" and t.xyann == (0, -14)  # drawn below it


def test_many_agents_get_a_colormap_role_legends_and_alpha_in_the_summary(large_run):
    scene, s = large_run.scene, large_run.series
    assert scene.n_agents == 16 > MAX_LEGEND_AGENTS
    top, bottom = errors_figure(scene, s).axes
    for ax in (top, bottom):
        texts = [t.get_text() for t in ax.get_legend().get_texts()]
        assert len(texts) <= 3 and any("leaders" in t for t in texts), texts
    colors = {tuple(np.round(ln.get_color(), 6)) for ln in _lines(top)}
    assert len(colors) == 16  # one colour each: no repeating 10-colour cycle
    ax = sensing_graph_figure(scene).axes[0]
    assert not [t for t in ax.texts if t.get_text().startswith("α")]  # they would overprint
    assert "summary.md" in ax.get_title()
    md = render_summary(report_numbers(large_run))
    for f, a in enumerate(scene.alpha):
        assert f"| {4 + f} | {a[0]:.4f} | {a[1]:.4f} | {a[2]:.4f} |" in md
