"""`mqs plan` and `mqs run`: thin layers over `gcs.mission`."""

from __future__ import annotations

import argparse
import sys
import time
from typing import TYPE_CHECKING, TextIO

from gcs import json_out
from gcs.command import mission_time, non_negative, positive, probability, runs_count
from gcs.errors import MqsError
from gcs.summary import (
    format_changes,
    format_clock,
    format_faults,
    format_link_age,
    format_plan,
    format_rejections,
    format_run,
    format_run_dict,
    rejections,
)

if TYPE_CHECKING:  # the engine, planner and numba load only when a mission command runs
    from gcs.mission import MissionPlan
    from gcs.robust_tstar import RobustCandidate
    from gcs.scenario import Scenario
    from gcs.tstar import Candidate

# mqs run (SITL): a vehicle silent this long (wall s) while the fusion center waits for its
# step is lost; the others fly on (lockstep sim time stands still meanwhile)
LOSS_TIMEOUT_S = 5.0


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        metavar="FILE",
        help="scenario TOML file (default: the embedded scenario; see `mqs scenario show`)",
    )
    p.add_argument("--json", action="store_true", help="print the result object as JSON")


class Progress:
    """Progress lines on stderr: one per T* candidate, a running percentage for long runs."""

    def __init__(
        self, stream: TextIO | None = None, enabled: bool = True, dt_s: float | None = None
    ) -> None:
        stream = sys.stderr if stream is None else stream  # at the call: it may be replaced
        self.stream = stream
        self.enabled = enabled
        self.dt_s = dt_s  # the step, s: the line then gives sim time, × real time and ETA
        self._tty = hasattr(stream, "isatty") and not stream.closed and stream.isatty()
        self._last_pct = -1
        self._t0: float | None = None

    def candidate(self, c: Candidate | RobustCandidate) -> None:
        if not self.enabled:
            return
        from gcs.robust_tstar import RobustCandidate

        if isinstance(c, RobustCandidate):
            what = c.describe()
        else:
            what = (
                "feasible"
                if c.feasible
                else ("infeasible" if c.first_violation is None else c.first_violation.describe())
            )
        print(f"  T* search: T = {c.total_time_s:9.3f} s  {what}", file=self.stream, flush=True)

    def steps(self, done: int, total: int) -> None:
        """A running line on a terminal (quiet elsewhere: a log or a pipe wants the result)."""
        if not (self.enabled and self._tty):
            return
        now = time.monotonic()
        if self._t0 is None:
            self._t0, self._done0 = now, done
        pct = int(100 * done / total)
        if pct == self._last_pct:
            return
        self._last_pct = pct
        print(f"\r  {self.line(done, total, now - self._t0, done - self._done0)}",
              end="\n" if done == total else "", file=self.stream)  # fmt: skip
        self.stream.flush()

    def line(self, done: int, total: int, wall_s: float, flown: int) -> str:
        """`flying: 37 % (t = 18.5 / 50.0 s, 3.9× real time, ETA 8 s)`: ``flown`` steps took
        ``wall_s`` so far."""
        text = f"flying: {int(100 * done / total):3d} %"
        if self.dt_s is None or wall_s <= 0 or flown <= 0:
            return f"{text} ({done}/{total} steps)"
        rate = flown / wall_s  # steps a wall second
        eta = (total - done) / rate
        return (
            f"{text} (t = {done * self.dt_s:.1f} / {total * self.dt_s:.1f} s, "
            f"{rate * self.dt_s:.1f}× real time, ETA {eta:.0f} s)   "
        )


def cmd_plan(args: argparse.Namespace) -> int:

    if args.seeds is None and (args.confidence is not None or args.success is not None):
        raise MqsError("--confidence and --success judge a search over seeds: add --seeds M")
    if args.seeds is not None and args.total_time is not None:
        raise MqsError("--seeds searches T*: drop --T (or --seeds)")
    sc = load_with_latency(args)
    prog = Progress(enabled=not args.json)
    if args.seeds is not None:
        plan = _robust_plan(sc, args, prog)
    else:
        from gcs.mission import plan_mission

        plan = plan_mission(sc, args.total_time, progress=prog.candidate)
    if args.json:
        print(json_out.dumps(plan.to_dict()))
    else:
        print(format_plan(sc, plan))
    return 0 if plan.total_time_s is not None else 1


def cmd_run(args: argparse.Namespace) -> int:
    if args.keep_serving and not args.serve:
        raise MqsError("--keep-serving keeps the --serve web viewer up: add --serve")
    if args.keep_serving and args.engine == "sitl":
        raise MqsError(
            "--keep-serving: the SITL's view is served by its fusion-center process, which ends "
            "with the run; serve the run afterwards with mqs view LOG --serve (or add "
            "--engine fast)"
        )
    if args.manifest is not None and args.engine != "sitl":
        raise MqsError("--manifest places SITL processes on hosts: drop --engine fast")
    if args.engine == "sitl":
        return cmd_run_sitl(args)
    args.clock = args.clock or "lockstep"
    return cmd_run_fast(args)


def _manifest_run(args: argparse.Namespace):
    """`mqs run --manifest M`: the manifest, once the options it decides were refused and its
    scenario, clock and speed-up put into ``args``."""
    from gcs.sitl.cli import apply_manifest

    decided = {
        "--clock": args.clock,
        "--speedup": args.speedup,
        "--loss-timeout": args.loss_timeout,
        # they would change the scenario on this host only
        "--latency-ms": args.latency_ms,
        "--jitter-ms": args.jitter_ms,
        "--no-latency-compensation": args.no_latency_compensation or None,
    }
    given = [flag for flag, value in decided.items() if value is not None]
    return apply_manifest(
        args,
        given,
        "gives every host the run's clock and timeouts, and its scenario (with its [latency])",
    )


def _shared_key(args: argparse.Namespace, manifest):
    """The signing key of a run spread over hosts: every host must hold it (--key-file, or
    $MQS_SIGNING_KEY), unless --no-signing; a run on this host alone makes its own."""
    import os

    from mavwire.signing import DEFAULT_ENV_VAR, SigningKey

    if args.no_signing:
        return None
    if args.key_file:
        return SigningKey.from_file(args.key_file)
    if os.environ.get(DEFAULT_ENV_VAR):
        return SigningKey.from_env(DEFAULT_ENV_VAR)
    if manifest is not None and not manifest.same_host():
        raise MqsError(
            f"the manifest {args.manifest} spreads the swarm over several hosts, which must "
            f"share one signing key: give every host the same --key-file FILE (or "
            f"${DEFAULT_ENV_VAR}), or pass --no-signing everywhere"
        )
    return SigningKey.generate()


def cmd_run_sitl(args: argparse.Namespace) -> int:
    from gcs.foxglove.live import foxglove_args
    from gcs.safety import EXIT_STOPPED, exit_status
    from gcs.sitl.launcher import LaunchError, launch_sitl

    manifest = None
    if args.manifest is not None:
        manifest = _manifest_run(args)
        if manifest.fusion_center.host not in manifest.local_hosts():
            return _run_vehicles_here(args, manifest)
    args.clock = args.clock or "lockstep"
    live = bool(args.view or args.serve)  # the fusion-center process streams the run
    if args.noise_free:
        raise MqsError(
            "--noise-free is for the in-process engine: add --engine fast, or set the "
            "[sensing] sigmas to 0 in the scenario for the SITL"
        )
    from gcs.sitl.cli import check_clock_args

    check_clock_args(
        argparse.Namespace(
            clock=args.clock, speedup=args.speedup or 1.0, on_overrun=args.on_overrun,
            overrun_steps=args.overrun_steps,
        )
    )  # fmt: skip
    if args.rrd and args.no_log and not live:
        raise MqsError("--rrd with the SITL engine is made from the run's log: drop --no-log")
    if args.rrd:
        from gcs.viz.errors import check_rrd_path

        check_rrd_path(args.rrd)

    sc = load_with_latency(args, realtime=args.clock == "realtime")
    from gcs.sitl import refuse_for_clock
    from gcs.sitl.cli import check_swarm_size

    check_swarm_size(sc)  # before planning: a swarm the SITL cannot fly fails at once
    refuse_for_clock(sc, args.clock)
    if not args.no_log:
        from gcs.logbook.writer import ensure_log_folder

        ensure_log_folder(args.out)  # and so does a bad --out
    prog = Progress(enabled=not args.json, dt_s=sc.dt_s)
    from gcs.mission import plan_mission

    plan = plan_mission(sc, args.total_time, progress=prog.candidate)
    if plan.total_time_s is None:
        return _no_feasible_time(sc, plan, args.json)
    key = _shared_key(args, manifest)
    if not args.json:
        print(format_plan(sc, plan))
        print()
        sig = "unsigned" if key is None else f"signed, key fingerprint {key.fingerprint}"
        clock = "lockstep" if args.clock == "lockstep" else f"real time ×{args.speedup or 1.0:g}"
        where = "" if manifest is None else f", placed by {args.manifest}"
        print(f"SITL: 1 fusion center + {sc.n_agents} vehicle processes, {clock}, {sig}{where}")
    from gcs.logbook.writer import default_log_path, release_unused_log_path

    log_path = None if args.no_log else default_log_path(args.out, scenario_stem(sc))
    try:
        out = launch_sitl(
            sc,
            plan.total_time_s,
            key=key,
            clock=args.clock,
            speedup=args.speedup or 1.0,
            log_path=log_path,
            progress=None if args.json else (lambda m: print("  " + m, file=sys.stderr)),
            on_steps=prog.steps,
            keep_going=not args.stop_on_loss,
            loss_timeout_s=args.loss_timeout or LOSS_TIMEOUT_S,
            manifest=manifest,
            link_faults=args.link_faults,
            on_overrun=args.on_overrun,
            overrun_steps=args.overrun_steps,
            fc_args=(_live_view_args(args) if live else [])
            + foxglove_args(args)
            + ([] if args.decoded_log else ["--no-decoded-log"]),
        )
    except LaunchError as exc:
        print(f"mqs run: {exc}", file=sys.stderr)
        return EXIT_STOPPED
    finally:
        release_unused_log_path(log_path)
    run = out.summary["run"]
    log = None if log_path is None else str(log_path)
    rejected = rejections(out.summary.get("peers", {}))
    if args.json:
        print(json_out.dumps({"plan": plan.to_dict(), "run": run, "links": out.summary["links"],
                              "rejected": rejected, "link_faults": out.summary.get("link_faults"),
                              "clock": out.summary.get("clock"),
                              "overrun": out.summary.get("overrun"), "log": log}))  # fmt: skip
    else:
        print(format_run_dict(sc, run))
        for line in (format_link_age(out.summary), format_clock(out.summary)):
            if line is not None:
                print(line)
        print(format_changes(run.get("changes", []), run.get("lost", [])))
        if (refused := format_rejections(rejected)) is not None:
            print(refused)
        faults = out.summary.get("link_faults") or {}
        if faults.get("downlink") or any((faults.get("uplinks") or {}).values()):
            print(format_faults(out.summary))
        if log is not None:
            from gcs.logbook.prune import log_line

            print(log_line(log))
    if args.rrd and not live:
        from gcs.viz.from_log import inputs_from_log
        from gcs.viz.rerun_view import save_recording

        save_recording(inputs_from_log(log_path), args.rrd)
        if not args.json:
            print(f"Rerun recording: {args.rrd}")
    if (out.summary.get("overrun") or {}).get("stopped_at_step") is not None:
        return EXIT_STOPPED  # the line above said where and why
    return exit_status(run["feasible"], len(run.get("lost", [])))


def _run_vehicles_here(args: argparse.Namespace, manifest) -> int:
    """`mqs run --manifest M` on a host without the fusion center: its vehicles only."""
    from gcs.safety import EXIT_STOPPED
    from gcs.sitl.launcher import LaunchError, run_vehicles_here

    others = {"--T": args.total_time, "--json": args.json or None, "--view": args.view or None,
              "--serve": args.serve or None, "--rrd": args.rrd}  # fmt: skip
    given = [flag for flag, value in others.items() if value is not None]
    if given:
        raise MqsError(
            f"{given[0]}: this host runs only vehicles of {args.manifest}; give it to mqs run "
            f"on the fusion center's host, {manifest.fusion_center.host} "
            f"({manifest.fusion_center.address})"
        )
    from gcs.scenario import load_scenario

    manifest.check_scenario(load_scenario(args.scenario))  # bad input here, not in each child
    try:
        return run_vehicles_here(
            manifest,
            key=_shared_key(args, manifest),
            scenario_path=None if manifest.scenario is not None else args.scenario,
            link_faults=args.link_faults,
            progress=lambda m: print("  " + m, file=sys.stderr),
        )
    except LaunchError as exc:
        print(f"mqs run: {exc}", file=sys.stderr)
        return EXIT_STOPPED


def _live_view_args(args: argparse.Namespace) -> list[str]:
    """`mqs gcs` options for the live view of `mqs run --view/--serve [--rrd F]`."""
    out = ["--view" if args.view else "--serve", "--grpc-port", str(args.grpc_port)]
    out += [] if args.web_port is None else ["--web-port", str(args.web_port)]
    return out + ([] if args.rrd is None else ["--rrd", str(args.rrd)])


def scenario_stem(sc: Scenario) -> str:
    """A short name for log files: the scenario file's stem, or "default"."""
    from pathlib import Path

    return "default" if sc.source.startswith("<") else Path(sc.source).stem


def _no_feasible_time(sc: Scenario, plan: MissionPlan, as_json: bool) -> int:
    """Either engine, when the T* search found no feasible T: the plan (JSON or text), exit 1."""
    from gcs.mission import MissionResult

    if as_json:
        print(json_out.dumps(MissionResult(plan, None).to_dict()))
    else:
        print(format_plan(sc, plan))
        print()
        print("no run: no feasible total time was found")
    return 1


def cmd_run_fast(args: argparse.Namespace) -> int:
    from gcs.safety import exit_status

    sitl_only = {
        "--link-faults": args.link_faults,
        "--loss-timeout": args.loss_timeout,
        "--stop-on-loss": args.stop_on_loss or None,
        "--clock realtime": True if args.clock == "realtime" else None,
        "--speedup": args.speedup,
        "--key-file": args.key_file,
        "--no-signing": args.no_signing or None,
        "--on-overrun": args.on_overrun,
        "--overrun-steps": args.overrun_steps,
    }
    given = [flag for flag, value in sitl_only.items() if value is not None]
    if given:
        loss = "; for lossy links in-process, bench/loss_table.py" if args.link_faults else ""
        raise MqsError(
            f"{', '.join(given)}: for the SITL engine (radio links, vehicle processes, its "
            f"clock); the in-process engine has no wire and flies as fast as it can{loss}"
        )
    from gcs.engine import run_mission
    from gcs.foxglove.live import foxglove_from_args
    from gcs.logbook.engine_observer import run_logged
    from gcs.logbook.writer import default_log_path, ensure_log_folder, release_unused_log_path
    from gcs.mission import MissionResult, plan_mission
    from gcs.planning.plan import plan_for_time
    from gcs.viz.cli import live_view_from_args

    if args.rrd:
        from gcs.viz.errors import check_rrd_path

        check_rrd_path(args.rrd)
    sc = load_with_latency(args)
    if not args.no_log:
        from gcs.logbook.engine_observer import refuse_faults

        refuse_faults(sc)  # before planning, as a bad --out
        ensure_log_folder(args.out)  # before planning: a bad --out fails at once
    prog = Progress(enabled=not args.json, dt_s=sc.dt_s)
    plan = plan_mission(sc, args.total_time, progress=prog.candidate)
    if plan.total_time_s is None:
        return _no_feasible_time(sc, plan, args.json)
    if not args.json:
        print(format_plan(sc, plan))
        print()
    traj = plan_for_time(plan.path, sc, plan.total_time_s).trajectory
    view = live_view_from_args(args, sc, plan, traj)
    try:
        fox = foxglove_from_args(args, sc, traj)
    except BaseException:
        if view is not None:
            view.close()
        raise
    observers = [v for v in (view, fox) if v is not None]
    log_path = None if args.no_log else default_log_path(args.out, scenario_stem(sc))
    try:
        if log_path is None:
            run = run_mission(
                sc, traj, noise_free=args.noise_free, observers=observers, progress=prog.steps
            )
        else:
            run = run_logged(
                sc,
                traj,
                log_path,
                argv=sys.argv,
                waypoints_m=plan.path.waypoints_m,
                # raw frames and (unless --no-decoded-log) each frame decoded as JSON: framed
                # here, decoded and written partly here, partly by a child process (both cores)
                decode=None if args.decoded_log else (),
                offload=True,
                noise_free=args.noise_free,
                observers=observers,
                progress=prog.steps,
            )
    finally:
        release_unused_log_path(log_path)
        if fox is not None:
            fox.close()
        if view is not None:
            view.close()
    if args.rrd and view is None:
        from gcs.viz.inputs import inputs_from_run
        from gcs.viz.rerun_view import save_recording

        save_recording(inputs_from_run(run, sc, plan), args.rrd)
    if args.json:
        out = MissionResult(plan, run).to_dict()
        out["log"] = None if log_path is None else str(log_path)
        print(json_out.dumps(out))
    else:
        print(format_run(sc, run))
        if run.changes or run.lost or sc.faults:
            print(format_changes(run.changes, run.lost))
        if log_path is not None:
            from gcs.logbook.prune import log_line

            print(log_line(log_path))
        if args.rrd:
            print(f"Rerun recording: {args.rrd}")
    status = exit_status(run.feasible, len(run.lost))
    if args.keep_serving and view is not None:
        from gcs.viz.cli import wait_for_interrupt

        sys.stdout.flush()
        print("Rerun web viewer: still serving the run; press Ctrl-C to stop", file=sys.stderr,
              flush=True)  # fmt: skip
        try:
            wait_for_interrupt()
        except KeyboardInterrupt:  # the way to stop serving: the run's status stands
            pass
    return status


def _robust_plan(sc: Scenario, args: argparse.Namespace, prog: Progress) -> MissionPlan:
    """`mqs plan --seeds M`: the path, and T* over M seeded runs a candidate."""
    from gcs.mission import MissionPlan
    from gcs.planning.plan import plan_path
    from gcs.robust_tstar import find_robust_tstar

    if sc.total_time_s is not None:
        raise MqsError(
            f"--seeds searches T*, but {sc.source} sets total_time_s = {sc.total_time_s:g} s: "
            "remove it from the scenario to search"
        )
    if sc.tstar.noise_free:
        raise MqsError(
            f"--seeds: {sc.source} sets [tstar] noise_free = true, so every seed flies the same "
            "run; set it false (or drop --seeds)"
        )
    path = plan_path(sc)
    confidence = 0.95 if args.confidence is None else args.confidence
    success = 0.95 if args.success is None else args.success
    ts = find_robust_tstar(
        sc, path, args.seeds, confidence=confidence, success=success, progress=prog.candidate
    )
    return MissionPlan(path, ts.t_star_s, ts)


def add_latency_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("latency (in-process engine, lockstep SITL; the scenario's [latency])")
    g.add_argument("--latency-ms", type=non_negative, metavar="L",
                   help="delay every datagram between a vehicle and the fusion center by L ms "
                        "each way, rounded up to whole steps")  # fmt: skip
    g.add_argument(
        "--jitter-ms",
        type=non_negative,
        metavar="J",
        help="plus U(-J, J) ms per datagram, drawn from the scenario's seed",
    )
    g.add_argument("--no-latency-compensation", action="store_true",
                   help="filter late measurements as they come and fly late setpoints and "
                        "estimates as they are (for comparison)")  # fmt: skip


def load_with_latency(args: argparse.Namespace, realtime: bool = False) -> Scenario:
    """The scenario of --scenario, with `[latency]` from the latency flags if any was given
    (realtime: the SITL's real-time clock, whose links have a latency of their own)."""
    from gcs.scenario import LatencySpec, load_scenario, with_latency

    sc = load_scenario(args.scenario)
    flags = (args.latency_ms, args.jitter_ms, args.no_latency_compensation or None)
    if all(f is None for f in flags):
        return sc
    spec = LatencySpec(
        one_way_ms=args.latency_ms or 0.0,
        jitter_ms=args.jitter_ms or 0.0,
        compensate=not args.no_latency_compensation,
    )
    from gcs.scenario import MAX_LATENCY_MS

    for flag, v in (("--latency-ms", spec.one_way_ms), ("--jitter-ms", spec.jitter_ms)):
        if v > MAX_LATENCY_MS:
            raise MqsError(f"{flag} {v:g}: must be at most {MAX_LATENCY_MS:g} ms")
    if not spec.active and not realtime:
        raise MqsError(
            "--no-latency-compensation compares ways of handling latency: add --latency-ms "
            "or --jitter-ms (or fly the SITL with --clock realtime, whose links have their own)"
        )
    return with_latency(sc, spec)


def add_time_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--T",
        dest="total_time",
        type=mission_time,
        metavar="SECONDS",
        help="fly this total time instead of searching T* by bisection",
    )


def register(sub: argparse._SubParsersAction) -> None:
    plan = sub.add_parser("plan", help="plan the path (A*) and find T* by bisection")
    add_scenario_args(plan)
    add_time_arg(plan)
    plan.add_argument("--seeds", type=runs_count, metavar="M",
                      help="robust T*: fly every candidate over M seeds (derived from the "
                           "scenario's) and call it safe when its success rate is shown >= "
                           "--success at --confidence (Clopper-Pearson; c = p = 0.95 needs "
                           "M >= 59)")  # fmt: skip
    plan.add_argument(
        "--confidence",
        type=probability,
        metavar="C",
        help="with --seeds: confidence of the lower bound (default 0.95)",
    )
    plan.add_argument(
        "--success",
        type=probability,
        metavar="P",
        help="with --seeds: the success rate to show (default 0.95)",
    )
    add_latency_args(plan)
    plan.set_defaults(handler=cmd_plan)

    run = sub.add_parser("run", help="plan and fly the mission (T* unless --T), print a summary")
    add_scenario_args(run)
    add_time_arg(run)
    run.add_argument(
        "--engine",
        choices=["sitl", "fast"],
        default="sitl",
        help="sitl (default): a fusion-center process and one process per vehicle over "
        "MAVLink 2 on loopback, in lockstep; fast: the in-process engine (same models and "
        "numbers, one process)",
    )
    run.add_argument(
        "--out", default="logs", metavar="DIR", help="folder for the run's MCAP log (logs/)"
    )
    run.add_argument("--no-log", action="store_true", help="write no MCAP log")
    run.add_argument(
        "--decoded-log",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="log every frame decoded as JSON too, for Foxglove plots (default; "
        "--no-decoded-log: raw frames only, a smaller log and a less busy writer)",
    )
    signing = run.add_mutually_exclusive_group()  # both given: which one was meant?
    signing.add_argument("--no-signing", action="store_true", help="SITL: unsigned MAVLink frames")
    run.add_argument(
        "--clock",
        choices=["lockstep", "realtime"],
        help="SITL clock: lockstep (deterministic, default) or realtime (wall × --speedup)",
    )
    run.add_argument("--manifest", metavar="FILE",
                     help="SITL over several hosts (docs/manifest.md): start the processes the "
                          "manifest places on this host; on the fusion center's, fly and wait "
                          "for the others to connect")  # fmt: skip
    run.add_argument("--speedup", type=positive, metavar="X", help="SITL realtime: ×X (default 1)")
    signing.add_argument("--key-file", metavar="FILE", help="SITL: signing key file")
    from gcs.sitl.cli import add_fault_args, add_overrun_args

    add_fault_args(run)
    add_overrun_args(run, defaults=False)
    run.add_argument(
        "--stop-on-loss",
        action="store_true",
        help="SITL: stop the whole run when a vehicle process dies (default: mark it lost "
        "and fly on with the others; exit status 3)",
    )
    run.add_argument(
        "--loss-timeout",
        type=positive,
        metavar="S",
        help=f"SITL: a vehicle silent for S wall seconds is lost (default {LOSS_TIMEOUT_S:g})",
    )
    run.add_argument(
        "--noise-free", action="store_true", help="fast engine: no sensor noise, no disturbance"
    )
    from gcs.viz.cli import add_view_args

    add_view_args(run)
    from gcs.foxglove.live import add_foxglove_args

    add_foxglove_args(run)
    run.add_argument("--keep-serving", action="store_true",
                     help="with --serve and --engine fast: keep serving the finished run to the "
                          "web viewer until Ctrl-C")  # fmt: skip
    add_latency_args(run)
    run.set_defaults(handler=cmd_run)
