"""A recording saved headless holds the expected entities, row counts and values, read back
with rerun's own reader (`rerun.chunk.RrdReader`)."""

from collections import defaultdict

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader
from test_viz_synthetic import synthetic_inputs

from gcs.viz import entities as ent
from gcs.viz.columns import ViewOptions, trail_strips
from gcs.viz.errors import VizError
from gcs.viz.inputs import VizInputs
from gcs.viz.rerun_view import save_recording


def read_rrd(path):
    """{entity: {column: list of per-row values}} of the temporal chunks, rows sorted by step;
    plus the set of entities with static data."""
    rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    static: set[str] = set()
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        entity = rb.schema.metadata[b"rerun:entity_path"].decode().lstrip("/")
        if "step" not in rb.schema.names:
            static.add(entity)
            continue
        for name in rb.schema.names:
            if name.startswith("rerun."):
                continue
            col = rb.column(name)
            if pa.types.is_duration(col.type):
                col = col.cast(pa.int64())  # ns
            rows[entity][name].extend(col.to_pylist())
    out = {}
    for entity, cols in rows.items():
        order = np.argsort(cols["step"], kind="stable")
        out[entity] = {c: [v[i] for i in order] for c, v in cols.items()}
    return out, static


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    inputs = synthetic_inputs()
    opt = ViewOptions(scene_stride_steps=5, trail_stride_steps=20, trail_window_s=1.0)
    path = save_recording(inputs, tmp_path_factory.mktemp("rrd") / "run.rrd", options=opt)
    rows, static = read_rrd(path)
    return inputs, opt, path, rows, static


def test_every_entity_has_the_expected_row_count(saved):
    inputs, opt, _, rows, static = saved
    k, n = inputs.n_steps, inputs.scene.n_agents
    for entity in ent.per_agent_plot_entities(n):
        assert len(rows[entity]["step"]) == k, entity
    for entity in (ent.CERTIFICATE_VALUE, ent.MIN_SEPARATION):
        assert len(rows[entity]["step"]) == k
    for entity in (ent.DELTA, ent.OMEGA_MAX, ent.CERTIFICATE_LIMIT):
        assert len(rows[entity]["step"]) == 2  # a constant: first and last step
    n_scene = len(range(0, k, opt.scene_stride_steps))
    for entity in (
        ent.AGENTS_TRUE,
        ent.AGENTS_ESTIMATE,
        ent.AGENTS_COVARIANCE,
        ent.LEADER_TRIANGLE,
        ent.SENSING_GRAPH,
    ):
        assert len(rows[entity]["step"]) == n_scene, entity
    assert len(rows[ent.TRAILS]["step"]) == len(range(0, k, opt.trail_stride_steps))
    for entity in (ent.OBSTACLES_BOXES, ent.OBSTACLES_CYLINDERS, ent.WAYPOINTS, ent.LEADER_PATHS):
        assert entity in static


def test_blueprint_is_saved_beside_the_recording(saved):
    _, _, path, _, _ = saved
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    assert len(reader.blueprints()) == 1


def test_time_series_values_and_both_timelines_round_trip(saved):
    inputs, _, _, rows, _ = saved
    s = inputs.series
    track = rows[ent.agent_entity(ent.TRACKING, 3)]
    assert np.array_equal(track["step"], np.arange(inputs.n_steps))
    assert np.array_equal(track["sim_time"], np.round(s.t_s * 1e9).astype(np.int64))
    assert np.allclose(np.concatenate(track["Scalars:scalars"]), s.tracking_error_m[:, 3])
    rotors = np.array(rows[ent.agent_entity(ent.ROTORS, 0)]["Scalars:scalars"])
    assert np.allclose(rotors, s.rotor_speed_rad_s[:, 0, :])
    att = np.array(rows[ent.agent_entity(ent.ATTITUDE, 5)]["Scalars:scalars"])
    assert np.allclose(np.radians(att), s.euler_rad[:, 5, :])
    delta = np.concatenate(rows[ent.DELTA]["Scalars:scalars"])
    assert np.all(delta == inputs.scene.delta_m)


def test_positions_ellipsoids_and_graph_arrows_match_the_run(saved):
    inputs, opt, _, rows, _ = saved
    s, scene = inputs.series, inputs.scene
    sel = np.arange(0, inputs.n_steps, opt.scene_stride_steps)
    true = np.array(rows[ent.AGENTS_TRUE]["Points3D:positions"])
    assert true.shape == (sel.size, scene.n_agents, 3)
    assert np.allclose(true, s.pos_true_m[sel], atol=1e-5)  # float32 on the wire
    cov = rows[ent.AGENTS_COVARIANCE]
    assert np.allclose(np.array(cov["Ellipsoids3D:centers"]), s.pos_est_m[sel], atol=1e-5)
    half = np.array(cov["Ellipsoids3D:half_sizes"])
    assert np.allclose(half, opt.ellipsoid_sigmas * inputs.pos_std_m[sel], atol=1e-6)
    # Arrow r of a row points from in-neighbour j to the follower i that measures it.
    arrows = rows[ent.SENSING_GRAPH]
    tip = np.array(arrows["Arrows3D:origins"]) + np.array(arrows["Arrows3D:vectors"])
    fol = [i for i, _ in scene.edges]
    nbr = [j for _, j in scene.edges]
    assert np.allclose(np.array(arrows["Arrows3D:origins"]), s.pos_true_m[sel][:, nbr], atol=1e-5)
    assert np.allclose(tip, s.pos_true_m[sel][:, fol], atol=1e-4)
    tri = np.array(rows[ent.LEADER_TRIANGLE]["LineStrips3D:strips"])  # (rows, 1, 4, 3)
    assert np.allclose(tri[:, 0, :3], s.pos_desired_m[sel, :3], atol=1e-5)
    assert np.allclose(tri[:, 0, 3], tri[:, 0, 0])  # closed


def test_trails_end_at_the_current_position_and_reach_back_one_window(saved):
    inputs, opt, _, rows, _ = saved
    s = inputs.series
    trails = rows[ent.TRAILS]["LineStrips3D:strips"]
    window = round(opt.trail_window_s / (opt.trail_stride_steps * inputs.scene.dt_s))
    for m, (step, strips) in enumerate(zip(rows[ent.TRAILS]["step"], trails, strict=True)):
        assert len(strips) == inputs.scene.n_agents
        for a, strip in enumerate(strips):
            pts = np.array(strip)
            assert len(pts) == min(m + 1, window)
            assert np.allclose(pts[-1], s.pos_true_m[step, a], atol=1e-5)


def test_trail_strips_rejects_more_new_rows_than_history():
    with pytest.raises(VizError, match="n_new"):
        trail_strips(np.zeros((3, 2, 3)), 4, 2)


def test_bad_inputs_name_the_field():
    good = synthetic_inputs(total_time_s=0.5)
    with pytest.raises(VizError, match="pos_std_m"):
        VizInputs(good.scene, good.series, pos_std_m=np.zeros((3, 3, 3)))
    short = good.series.truncate(10)
    short.pos_true_m = short.pos_true_m[:, :5]
    with pytest.raises(VizError, match="pos_true_m"):
        VizInputs(good.scene, short)
    with pytest.raises(VizError, match="scene_stride_steps"):
        ViewOptions(scene_stride_steps=0)
    with pytest.raises(VizError, match=r"\.rrd"):
        save_recording(good, "/tmp/run.mcap")
