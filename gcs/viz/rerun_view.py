"""A whole run as a Rerun recording: static scene, columnar time series, default blueprint.

`build_recording` fills a `RecordingStream` you give it (or a new one, buffered until a sink is
set); `save_recording` writes an `.rrd` file headless. Bulk data go out with
`send_columns`, one call per entity, so a 640 s, N = 8 run converts in seconds.
"""

from __future__ import annotations

from pathlib import Path

import rerun as rr

from gcs.viz.blueprint import default_blueprint
from gcs.viz.columns import ViewOptions, log_static_scene, send_series
from gcs.viz.errors import check_rrd_path
from gcs.viz.inputs import N_LEADERS, VizInputs

APPLICATION_ID = "mqs"


def new_stream(recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream of the mqs application (no global state, no sink yet)."""
    return rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)


def build_recording(
    inputs: VizInputs,
    *,
    recording: rr.RecordingStream | None = None,
    options: ViewOptions | None = None,
    blueprint: bool = True,
) -> rr.RecordingStream:
    """Log the whole run of `inputs` into `recording` (a new stream when None) and return it.

    Static: obstacles, waypoints, the leaders' planned paths (the desired leader positions of
    the run, thinned like the 3-D content). Temporal on timelines `step` and `sim_time`:
    true and estimated positions (with 2σ ellipsoids when `inputs.pos_std_m` is given),
    trails, the desired leader triangle, the sensing graph as arrows, and per-agent time
    series (tracking error vs δ, estimation error, rotor speeds vs ω_max, attitude), and
    σ_min(Q)·d_min vs 2(δ + ε).
    """
    opt = options or ViewOptions()
    rec = recording if recording is not None else new_stream()
    if blueprint:
        rec.send_blueprint(default_blueprint())
    leader_paths = inputs.series.pos_desired_m[:: opt.scene_stride_steps, :N_LEADERS]
    log_static_scene(rec, inputs.scene, leader_paths_m=leader_paths, options=opt)
    send_series(rec, inputs.scene, inputs.series, pos_std_m=inputs.pos_std_m, options=opt)
    return rec


def save_recording(
    inputs: VizInputs,
    path: str | Path,
    *,
    options: ViewOptions | None = None,
    recording_id: str | None = None,
) -> Path:
    """Write the recording of `inputs` to the `.rrd` file `path` (headless) and return it."""
    out = check_rrd_path(path, "recording path")
    rec = new_stream(recording_id)
    rec.save(out)
    try:
        build_recording(inputs, recording=rec, options=options)
        rec.flush()
    finally:
        rec.disconnect()
    return out
