"""Live viewing: an observer that streams a run to Rerun while it flies.

`LiveView` watches a run (`on_step`), keeps the latest `block_steps` steps in preallocated
buffers and sends them as columns when the block is full, so the cost per step is a few array
copies rather than one `rr.log` per entity; `close()` sends the rest. The rows it sends are the
rows `build_recording` would send for the same run (same strides on the global step index).

`open_live_stream` makes the stream: spawn a native viewer, serve the web viewer on a local
port, or only write a file; any of them can also save an `.rrd`.
"""

from __future__ import annotations

from collections.abc import Callable
from enum import Enum
from pathlib import Path
from types import TracebackType

import numpy as np
import rerun as rr

from gcs.engine import RunSeries, StepData
from gcs.planning.obstacles import clearance_m
from gcs.safety import pairwise_min_distance_m
from gcs.viz.blueprint import default_blueprint
from gcs.viz.columns import ViewOptions, log_static_scene, send_series
from gcs.viz.errors import VizError
from gcs.viz.inputs import SceneInfo
from gcs.viz.rerun_view import new_stream
from vehicle_sim.state import EULER


class LiveMode(Enum):
    """Where a live stream goes: a spawned native viewer, a local web viewer, or a file only."""

    SPAWN = "spawn"
    SERVE = "serve"
    FILE = "file"


def open_live_stream(
    mode: LiveMode,
    *,
    rrd_path: str | Path | None = None,
    grpc_port: int = 9876,
    web_port: int | None = None,
    open_browser: bool = True,
    recording_id: str | None = None,
) -> tuple[rr.RecordingStream, str | None]:
    """A recording stream for a live run, and the URI a viewer connects to (None for FILE).

    SPAWN starts the `rerun` viewer listening on `grpc_port` and streams to it; SERVE hosts a
    gRPC server on 127.0.0.1:`grpc_port` and the web viewer on `web_port`; FILE needs
    `rrd_path`. With `rrd_path` the run is also saved there.
    """
    if not isinstance(mode, LiveMode):
        raise VizError(f"live mode {mode!r} is not one of {[m.value for m in LiveMode]}")
    if not (isinstance(grpc_port, int) and 0 < grpc_port < 65536):
        raise VizError(f"grpc_port must be a TCP port 1..65535, got {grpc_port!r}")
    if mode is LiveMode.FILE and rrd_path is None:
        raise VizError("live mode 'file' needs rrd_path (where to save the .rrd)")
    if rrd_path is not None and Path(rrd_path).suffix != ".rrd":
        raise VizError(f"rrd_path {str(rrd_path)!r} must end in .rrd")
    rec = new_stream(recording_id)
    sinks: list = []
    uri: str | None = None
    if mode is LiveMode.SPAWN:
        rr.spawn(port=grpc_port, connect=False, recording=rec)
        uri = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        sinks.append(rr.GrpcSink(uri))
    elif mode is LiveMode.SERVE:
        server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc_port)
        uri = server.uri
        sinks.append(server)
    if rrd_path is not None:
        sinks.append(rr.FileSink(Path(rrd_path)))
    rec.set_sinks(*sinks, default_blueprint=default_blueprint())
    if mode is LiveMode.SERVE:
        rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=uri)
    return rec, uri


class LiveView:
    """Run observer streaming each step to `recording` in blocks of `block_steps` steps.

    certificate_fn(t_s) → σ_min(Q(t))·d_min (m) fills the certificate series (NaN without it:
    a step does not carry Q). leader_paths_m (M, 3, 3): the leaders' planned paths, static.
    Use as a context manager, or call `close()` after the run.
    """

    def __init__(
        self,
        recording: rr.RecordingStream,
        scene: SceneInfo,
        *,
        certificate_fn: Callable[[float], float] | None = None,
        leader_paths_m: np.ndarray | None = None,
        options: ViewOptions | None = None,
        block_steps: int = 50,
        blueprint: bool = True,
    ) -> None:
        if not isinstance(block_steps, int) or block_steps < 1:
            raise VizError(f"block_steps must be an integer >= 1, got {block_steps!r}")
        self.recording = recording
        self.scene = scene
        self.options = options or ViewOptions()
        self.certificate_fn = certificate_fn
        self.block_steps = block_steps
        self._buf = RunSeries.allocate(block_steps, scene.n_agents)
        self._std = np.zeros((block_steps, scene.n_agents, 3))
        self._fill = 0
        self._step0: int | None = None
        self._trail_history = np.zeros((0, scene.n_agents, 3))
        self.steps_seen = 0
        self.closed = False
        if blueprint:
            recording.send_blueprint(default_blueprint())
        log_static_scene(recording, scene, leader_paths_m=leader_paths_m, options=self.options)

    def on_step(self, data: StepData) -> None:
        if self.closed:
            raise VizError("LiveView is closed; it cannot take more steps")
        if self._fill == 0:
            self._step0 = data.step
        elif data.step != self._step0 + self._fill:
            raise VizError(
                f"LiveView expected step {self._step0 + self._fill}, got {data.step} "
                "(steps must arrive in order, one at a time)"
            )
        r, b = self._fill, self._buf
        pos = data.state[:, :3]
        est = data.fusion.estimate[:, 0, :].T
        b.t_s[r] = data.t_s
        b.pos_true_m[r] = pos
        b.pos_desired_m[r] = data.desired
        b.pos_est_m[r] = est
        b.rotor_speed_rad_s[r] = data.rotor_speed_rad_s
        b.euler_rad[r] = data.state[:, EULER]
        b.tracking_error_m[r] = np.linalg.norm(pos - data.desired, axis=1)
        b.estimation_error_m[r] = np.linalg.norm(est - pos, axis=1)
        b.min_separation_m[r] = pairwise_min_distance_m(pos)[0]
        b.obstacle_clearance_m[r] = clearance_m(self.scene.obstacles, pos).min()
        b.certificate_m[r] = (
            np.nan if self.certificate_fn is None else self.certificate_fn(data.t_s)
        )
        self._std[r] = np.sqrt(np.maximum(data.fusion.p_diag[:, 0, :].T, 0.0))
        self._fill += 1
        self.steps_seen += 1
        if self._fill == self.block_steps:
            self.flush()

    def flush(self) -> None:
        """Send the buffered steps now."""
        if self._fill == 0:
            return
        n = self._fill
        block = self._buf.truncate(n)
        send_series(
            self.recording,
            self.scene,
            block,
            step0=self._step0,
            pos_std_m=self._std[:n],
            trail_history_m=self._trail_history,
            options=self.options,
        )
        steps = self._step0 + np.arange(n)
        keep = steps % self.options.trail_stride_steps == 0
        if keep.any():
            window = self.options.trail_window_s / (
                self.options.trail_stride_steps * self.scene.dt_s
            )
            hist = np.concatenate([self._trail_history, block.pos_true_m[keep]])
            self._trail_history = hist[-max(1, int(round(window))) :].copy()
        self._fill = 0

    def close(self) -> None:
        """Send what is left and flush the stream; idempotent."""
        if self.closed:
            return
        self.flush()
        self.recording.flush()
        self.closed = True

    def __enter__(self) -> LiveView:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
