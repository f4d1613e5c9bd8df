"""Live viewing: an observer that streams a run to Rerun while it flies.

`LiveView` watches a run (`on_step`), keeps the latest steps in preallocated buffers and sends
them as columns every `flush_interval_s` of wall clock (or when `block_steps` are buffered), so
a step costs a few array copies rather than one `rr.log` per entity, and the sending cost is
bounded per second of wall clock however fast the lockstep runs; `close()` sends the rest.
The rows it sends are the rows `build_recording` would send for the same run (same strides on
the global step index).

`open_live_stream` makes the stream: spawn a native viewer, serve the web viewer on a local
port, or only write a file; any of them can also save an `.rrd`.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
import time
from collections.abc import Callable, Mapping
from enum import Enum
from pathlib import Path
from types import TracebackType
from urllib.parse import quote

import numpy as np
import rerun as rr

from gcs.engine import RunSeries, StepData
from gcs.viz.blueprint import default_blueprint
from gcs.viz.columns import ViewOptions, log_static_scene, send_series
from gcs.viz.errors import VizError
from gcs.viz.inputs import SceneInfo
from gcs.viz.rerun_view import new_stream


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
    if mode is LiveMode.SPAWN and not has_display():
        # a headless machine: the viewer would start, fail to open a window and leave the
        # stream to time out; say so once and fly on (#23 item 4)
        print(
            "--view: no display for the Rerun viewer (DISPLAY and WAYLAND_DISPLAY are unset); "
            "going on without it: --serve streams to a web viewer, --rrd FILE saves a recording",
            file=sys.stderr,
        )
    elif mode is LiveMode.SPAWN:
        exe = viewer_executable()
        if exe is None:
            raise VizError(
                "--view needs the Rerun viewer: no `rerun` executable on PATH or beside "
                f"{sys.executable}; install rerun-sdk there, or use --serve (web viewer) or "
                "--rrd FILE (open it later)"
            )
        try:
            rr.spawn(port=grpc_port, connect=False, recording=rec, executable_path=exe)
        except RuntimeError as exc:
            why = str(exc).strip().splitlines()[0]
            raise VizError(f"--view: cannot start the Rerun viewer {exe}: {why}") from None
        uri = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        sinks.append(rr.GrpcSink(uri))
    elif mode is LiveMode.SERVE:
        # rerun-sdk 0.47 renamed it (the old name warns); 0.41..0.46 know only the old one
        sink_type = getattr(rr, "RelayServerSink", None) or rr.GrpcServerSink
        server = sink_type(bind_ip="127.0.0.1", port=grpc_port)
        uri = server.uri
        sinks.append(server)
    if rrd_path is not None:
        sinks.append(rr.FileSink(Path(rrd_path)))
    rec.set_sinks(*sinks, default_blueprint=default_blueprint())
    if mode is LiveMode.SERVE:
        rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=uri)
    return rec, uri


def choose_web_port(web_port: int | None) -> int:
    """The web viewer's port: the one asked for, else `DEFAULT_WEB_PORT` when it is free, else
    one the OS picks. Chosen here and passed on, so that the address printed is the one served
    (left to itself, rerun moves to a free port when 9090 is taken, and says nothing)."""
    if web_port is not None:
        return web_port
    for port in (DEFAULT_WEB_PORT, 0):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise VizError("no free TCP port on 127.0.0.1 for the web viewer")


DEFAULT_WEB_PORT = 9090  # where `rr.serve_web_viewer` serves when given no port


def web_viewer_url(grpc_uri: str, web_port: int | None = None) -> str:
    """The address to open in a browser: the served web viewer, told which gRPC stream to
    read (its `url` query parameter)."""
    port = DEFAULT_WEB_PORT if web_port is None else web_port
    return f"http://127.0.0.1:{port}/?url={quote(grpc_uri, safe='')}"


def has_display(environ: Mapping[str, str] | None = None) -> bool:
    """Whether a native viewer could open a window: on Linux, an X11 or Wayland display is
    named in the environment; elsewhere, assumed so."""
    env = os.environ if environ is None else environ
    if not sys.platform.startswith("linux"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def viewer_executable() -> str | None:
    """The `rerun` viewer: on PATH, else beside this Python (a venv run without activating it,
    as `.venv/bin/mqs run --view`); None if neither has it."""
    found = shutil.which("rerun")
    if found is not None:
        return found
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None


def min_pairwise_distance_m(pos_m: np.ndarray) -> np.ndarray:
    """Smallest distance between two agents at each row of pos_m (K, N, 3): (K,)."""
    diff = pos_m[:, :, None, :] - pos_m[:, None, :, :]
    dist = np.sqrt(np.einsum("kijc,kijc->kij", diff, diff))
    n = pos_m.shape[1]
    dist[:, np.arange(n), np.arange(n)] = np.inf
    return dist.min(axis=(1, 2))


class LiveView:
    """Run observer streaming each step to `recording` in blocks: every `flush_interval_s`
    seconds of `clock` (wall clock by default) or every `block_steps` steps, whichever first.

    certificate_fn(t_s (K,)) → σ_min(Q(t))·d_min (K,) in m fills the certificate series, called
    once per block (NaN without it: a step does not carry Q). leader_paths_m (M, 3, 3): the
    leaders' planned paths, static.
    Use as a context manager, or call `close()` after the run.
    """

    def __init__(
        self,
        recording: rr.RecordingStream,
        scene: SceneInfo,
        *,
        certificate_fn: Callable[[np.ndarray], np.ndarray] | None = None,
        leader_paths_m: np.ndarray | None = None,
        options: ViewOptions | None = None,
        block_steps: int = 2000,
        flush_interval_s: float = 0.25,
        clock: Callable[[], float] = time.monotonic,
        blueprint: bool = True,
    ) -> None:
        if not isinstance(block_steps, int) or block_steps < 1:
            raise VizError(f"block_steps must be an integer >= 1, got {block_steps!r}")
        if not flush_interval_s > 0:
            raise VizError(
                f"flush_interval_s must be > 0 (s of wall clock), got {flush_interval_s}"
            )
        self.flush_interval_s = float(flush_interval_s)
        self.clock = clock
        self._last_flush = clock()
        self.recording = recording
        self.scene = scene
        self.options = options or ViewOptions()
        self.certificate_fn = certificate_fn
        self.block_steps = block_steps
        self._buf = RunSeries.allocate(block_steps, scene.n_agents)
        self._var = np.zeros((block_steps, scene.n_agents, 3))
        self._fill = 0
        self._step0: int | None = None
        self._trail_history = np.zeros((0, scene.n_agents, 3))
        self.steps_seen = 0
        self.closed = False
        if blueprint:
            recording.send_blueprint(default_blueprint())
        log_static_scene(recording, scene, leader_paths_m=leader_paths_m, options=self.options)

    def on_step(self, data: StepData) -> None:
        """A step of the in-process engine (a `RunObserver`)."""
        self.add(**data.view_fields())

    def add(
        self,
        *,
        step: int,
        t_s: float,
        pos_true_m: np.ndarray,
        desired_m: np.ndarray,
        pos_est_m: np.ndarray,
        rotor_speed_rad_s: np.ndarray,
        euler_rad: np.ndarray,
        pos_var_m2: np.ndarray,
    ) -> None:
        """One step from any source (the SITL's evaluation feed): positions (N, 3) ENU m,
        rotor speeds (N, 4) rad/s, φ θ ψ (N, 3) rad (NaN: unknown), the estimate's position
        variances (N, 3) m²."""
        if self.closed:
            raise VizError("LiveView is closed; it cannot take more steps")
        if self._fill == 0:
            self._step0 = step
        elif step != self._step0 + self._fill:
            raise VizError(
                f"LiveView expected step {self._step0 + self._fill}, got {step} "
                "(steps must arrive in order, one at a time)"
            )
        # Copies only: every derived quantity is computed per block in flush().
        r, b = self._fill, self._buf
        b.t_s[r] = t_s
        b.pos_true_m[r] = pos_true_m
        b.pos_desired_m[r] = desired_m
        b.pos_est_m[r] = pos_est_m
        b.rotor_speed_rad_s[r] = rotor_speed_rad_s
        b.euler_rad[r] = euler_rad
        self._var[r] = pos_var_m2
        self._fill += 1
        self.steps_seen += 1
        if (
            self._fill == self.block_steps
            or self.clock() - self._last_flush >= self.flush_interval_s
        ):
            self.flush()

    def flush(self) -> None:
        """Send the buffered steps now."""
        self._last_flush = self.clock()
        if self._fill == 0:
            return
        n = self._fill
        block = self._buf.truncate(n)
        block.tracking_error_m[:] = np.linalg.norm(block.pos_true_m - block.pos_desired_m, axis=2)
        block.estimation_error_m[:] = np.linalg.norm(block.pos_est_m - block.pos_true_m, axis=2)
        block.min_separation_m[:] = min_pairwise_distance_m(block.pos_true_m)
        block.obstacle_clearance_m[:] = np.nan  # not shown in the view
        if self.certificate_fn is None:
            block.certificate_m[:] = np.nan
        else:
            block.certificate_m[:] = self.certificate_fn(block.t_s)
        send_series(
            self.recording,
            self.scene,
            block,
            step0=self._step0,
            pos_std_m=np.sqrt(np.maximum(self._var[:n], 0.0)),
            trail_history_m=self._trail_history,
            options=self.options,
        )
        steps = self._step0 + np.arange(n)
        keep = steps % self.options.trail_stride_steps == 0
        if keep.any():
            window = self.options.trail_window_rows(self.scene.dt_s)
            hist = np.concatenate([self._trail_history, block.pos_true_m[keep]])
            self._trail_history = hist[-window:].copy()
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
