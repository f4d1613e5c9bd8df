"""`mqs report` and the live-view options of `mqs run`: thin layers over `gcs.viz`.

`register(sub)` adds `mqs report`, which plans, flies the mission with the in-process engine
and writes the figures, `summary.md`, `summary.json` (and, with `--rrd`, a Rerun recording) —
or, given a run log `LOG`, draws them from the log without flying — and `mqs view LOG`, which
converts a run log to a Rerun recording (`LOG.rrd` beside it by default) or streams it to a
viewer (`--spawn`, `--serve`).
`add_view_args(parser)` and `live_view_from_args(args, ...)` give any run command the
`--view` / `--serve` / `--rrd` options; the caller adds the returned `LiveView` to the run's
observers and closes it after the run.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gcs.command import mission_time
from gcs.viz.errors import VizError, check_rrd_path

if TYPE_CHECKING:
    from gcs.planning.trajectory import LeaderTrajectory
    from gcs.viz.live import LiveView

# Rerun, matplotlib and the engine are imported where a command needs them: every `mqs`
# process builds this parser, vehicle processes included, and those imports cost ~1 s.

DEFAULT_REPORT_DIR = Path("logs") / "report"


def tcp_port(text: str) -> int:
    """argparse type: a TCP port number 1..65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a TCP port number, got {text!r}") from None
    if not 0 < value < 65536:
        raise argparse.ArgumentTypeError(f"expected a TCP port 1..65535, got {value}")
    return value


def add_view_args(p: argparse.ArgumentParser) -> None:
    """`--view` (spawn the native viewer), `--serve` (web viewer), `--rrd FILE`, ports."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--view", action="store_true", help="stream the run live to a Rerun viewer")
    g.add_argument(
        "--serve", action="store_true", help="stream the run live to the Rerun web viewer"
    )
    p.add_argument("--rrd", metavar="FILE", help="also save the Rerun recording (.rrd) here")
    p.add_argument("--grpc-port", type=tcp_port, default=9876, help="Rerun gRPC port (9876)")
    p.add_argument("--web-port", type=tcp_port, default=None, help="web viewer port (--serve)")


def certificate_series(
    trajectory: LeaderTrajectory, d_min_m: float
) -> Callable[[np.ndarray], np.ndarray]:
    """t_s (K,) → σ_min(Q(t))·d_min (K,), m: the collision certificate along `trajectory`."""
    from gcs.safety import certificate_margin_m

    def certificate(t_s: np.ndarray) -> np.ndarray:
        q = trajectory.q_derivatives_many(np.asarray(t_s, dtype=float))[:, 0]
        return np.asarray(certificate_margin_m(q, d_min_m), dtype=float)

    return certificate


def live_view_from_args(
    args: argparse.Namespace,
    scenario: Any,
    plan: Any,
    trajectory: LeaderTrajectory,
    *,
    file_only: bool = False,
    flush_interval_s: float = 0.25,
) -> LiveView | None:
    """A `LiveView` for `--view` / `--serve` (saving to `--rrd` too), or None without them;
    with `file_only`, `--rrd` alone streams the run to that file as it flies. The view sends
    a block every `flush_interval_s` of wall clock (~5–15 ms of CPU a block here)."""
    from gcs.viz.inputs import scene_from_scenario
    from gcs.viz.live import LiveMode, LiveView, choose_web_port, open_live_stream, web_viewer_url

    mode = LiveMode.SPAWN if args.view else LiveMode.SERVE if args.serve else None
    if mode is None and file_only and args.rrd:
        mode = LiveMode.FILE
    if mode is None:
        return None
    if args.rrd is not None:
        check_rrd_path(args.rrd)
    web_port = choose_web_port(args.web_port) if mode is LiveMode.SERVE else None
    rec, uri = open_live_stream(
        mode,
        rrd_path=args.rrd,
        grpc_port=args.grpc_port,
        web_port=web_port,
    )
    if mode is LiveMode.SERVE:
        print(f"Rerun web viewer: {web_viewer_url(uri, web_port)} (open it in a browser; "
              f"gRPC {uri})", file=sys.stderr)  # fmt: skip
    elif uri is not None:
        print(f"Rerun: streaming to {uri}", file=sys.stderr)
    scene = scene_from_scenario(scenario, plan.path.waypoints_m, trajectory.total_time_s)
    return LiveView(
        rec,
        scene,
        certificate_fn=certificate_series(trajectory, scene.d_min_m),
        leader_paths_m=trajectory.leader_paths_m(),
        flush_interval_s=flush_interval_s,
    )


def _report_from_log(args: argparse.Namespace, out: Path) -> int:
    from gcs.viz.from_log import inputs_from_log, write_log_report
    from gcs.viz.rerun_view import save_recording

    given = [
        opt
        for opt, value in (
            ("--scenario", args.scenario),
            ("--T", args.total_time),
            ("--noise-free", args.noise_free or None),
        )
        if value is not None
    ]
    if given:
        raise VizError(
            f"{', '.join(given)} cannot be used with a LOG: the log fixes the scenario, T and "
            "noise (drop them, or drop LOG to fly a new run)"
        )
    inputs = inputs_from_log(args.log)
    files, skipped = write_log_report(inputs, out)
    print(f"summary: {files.summary_md}")
    for path in files.figures.values():
        print(f"figure:  {path}")
    for stem, why in skipped.items():
        print(f"skipped: {stem} ({why})")
    if args.rrd is not None:
        print(f"rerun:   {save_recording(inputs, args.rrd)}")
    return 0 if files.numbers.feasible else 1


def cmd_report(args: argparse.Namespace) -> int:
    from gcs.engine import run_mission
    from gcs.mission import plan_mission
    from gcs.planning.plan import plan_for_time
    from gcs.scenario import load_scenario
    from gcs.viz.inputs import PositionSigmaRecorder, inputs_from_run
    from gcs.viz.report import write_report
    from gcs.viz.rerun_view import save_recording

    out = Path(args.out)
    if args.rrd is not None:
        check_rrd_path(args.rrd)
    if args.log is not None:
        return _report_from_log(args, out)
    scenario = load_scenario(args.scenario)
    plan = plan_mission(scenario, args.total_time)
    if plan.total_time_s is None:
        print("mqs report: no feasible total time was found; nothing was flown", file=sys.stderr)
        return 1
    trajectory = plan_for_time(plan.path, scenario, plan.total_time_s).trajectory
    sigma = PositionSigmaRecorder()
    run = run_mission(scenario, trajectory, noise_free=args.noise_free, observers=[sigma])
    inputs = inputs_from_run(run, scenario, plan, pos_std_m=sigma.pos_std_m)
    t_star = None if plan.tstar is None else plan.tstar.t_star_s
    files = write_report(inputs, out, t_star_s=t_star)
    print(f"summary: {files.summary_md}")
    for path in files.figures.values():
        print(f"figure:  {path}")
    if args.rrd is not None:
        print(f"rerun:   {save_recording(inputs, args.rrd)}")
    return 0 if run.feasible else 1


def default_rrd_path(log_path: str | Path) -> Path:
    """Where `mqs view LOG` saves by default: LOG with its suffix replaced by `.rrd`."""
    return Path(log_path).with_suffix(".rrd")


def cmd_view(args: argparse.Namespace, wait: Callable[[], None] | None = None) -> int:
    """`mqs view LOG`: the log as a Rerun recording, saved and/or streamed to a viewer.

    `wait` blocks while a `--serve` viewer reads the recording (default: until Ctrl-C)."""
    from gcs.viz.from_log import inputs_from_log, missing_series
    from gcs.viz.live import LiveMode, choose_web_port, open_live_stream, web_viewer_url
    from gcs.viz.rerun_view import build_recording, save_recording

    mode = LiveMode.SPAWN if args.spawn else LiveMode.SERVE if args.serve else None
    rrd = args.rrd
    if rrd is None and mode is None:
        rrd = str(default_rrd_path(args.log))
    if rrd is not None:
        check_rrd_path(rrd)
    inputs = inputs_from_log(args.log)
    for name in missing_series(inputs):
        print(f"note: the log has no {name}: its plots stay empty", file=sys.stderr)
    if mode is None:
        print(f"rerun:   {save_recording(inputs, rrd)}")
        return 0
    web_port = choose_web_port(args.web_port) if mode is LiveMode.SERVE else None
    rec, uri = open_live_stream(mode, rrd_path=rrd, grpc_port=args.grpc_port, web_port=web_port)
    try:
        build_recording(inputs, recording=rec, blueprint=False)  # the sinks carry the blueprint
        rec.flush()
        if rrd is not None:
            print(f"rerun:   {rrd}")
        if mode is LiveMode.SERVE:
            print(f"Rerun web viewer: {web_viewer_url(uri, web_port)} (open it in a "
                  f"browser; gRPC {uri}); press Ctrl-C to stop", file=sys.stderr)  # fmt: skip
            try:
                (wait or wait_for_interrupt)()
            except KeyboardInterrupt:
                pass
    finally:
        rec.disconnect()
    return 0


def wait_for_interrupt() -> None:
    """Sleep until Ctrl-C (KeyboardInterrupt) or a signal's exception ends it."""
    while True:
        time.sleep(3600)


def register(sub: argparse._SubParsersAction) -> None:
    """Add `mqs report` and `mqs view` to the `mqs` subcommands."""
    v = sub.add_parser("view", help="convert a run log (MCAP) to a Rerun recording, or view it")
    v.add_argument("log", metavar="LOG", help="run log (.mcap) of either engine")
    v.add_argument("--rrd", metavar="FILE", help="save the recording here (default: LOG.rrd)")
    g = v.add_mutually_exclusive_group()
    g.add_argument("--spawn", action="store_true", help="stream to a spawned native viewer")
    g.add_argument("--serve", action="store_true", help="serve it to the Rerun web viewer")
    v.add_argument("--grpc-port", type=tcp_port, default=9876, help="Rerun gRPC port (9876)")
    v.add_argument("--web-port", type=tcp_port, default=None, help="web viewer port (--serve)")
    v.set_defaults(handler=cmd_view)

    p = sub.add_parser(
        "report",
        help="write the paper's figures (PNG) and a summary: of a run log, or of a new run "
        "flown in-process",
    )
    p.add_argument(
        "log",
        nargs="?",
        metavar="LOG",
        help="draw from this run log (.mcap) instead of flying (no --scenario/--T/--noise-free)",
    )
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: embedded)")
    p.add_argument(
        "--T",
        dest="total_time",
        type=mission_time,
        metavar="SECONDS",
        help="fly this total time instead of searching T* by bisection",
    )
    p.add_argument(
        "--out",
        default=str(DEFAULT_REPORT_DIR),
        metavar="DIR",
        help=f"folder for the figures and summary ({DEFAULT_REPORT_DIR})",
    )
    p.add_argument("--rrd", metavar="FILE", help="also save the Rerun recording (.rrd) here")
    p.add_argument("--noise-free", action="store_true", help="no sensor noise, no disturbance")
    p.set_defaults(handler=cmd_report)
