"""`mqs vehicle` and `mqs gcs`: the two kinds of SITL process, runnable on their own hosts."""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import numpy as np

from gcs.command import OneLineParser, mission_time, non_negative, positive, step_count
from gcs.errors import MqsError, Terminated
from gcs.scenario import Scenario, load_scenario
from gcs.sitl import refuse_for_clock
from gcs.summary import format_clock, format_link_age, format_run
from mavwire.ids import GCS_SYSID, MAX_SWARM_AGENTS
from mavwire.signing import DEFAULT_ENV_VAR as KEY_ENV

# A vehicle started by hand gives up on a fusion center silent this long (wall s). Longer than
# anything a live run can be silent for: the fusion center's default loss timeout
# (`mqs gcs --step-timeout`, 30 s) plus the longest delay a link fault can put on a frame
# (latency + jitter, each at most `mavwire.faults.MAX_DELAY_S` = 60 s), with 30 s to spare for
# starting the other processes by hand.
EXIT_AFTER_S = 180.0


def parse_addr(text: str) -> tuple[str, int]:
    """argparse type: HOST:PORT."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(
            f"expected HOST:PORT with a port in 1..65535, got {text!r}"
        )
    return host, int(port)


def parse_addrs(text: str) -> list[tuple[str, int]]:
    """argparse type: comma-separated HOST:PORT addresses."""
    return [parse_addr(a) for a in text.split(",")]


def parse_ports(text: str) -> list[int]:
    """argparse type: comma-separated UDP ports."""
    try:
        ports = [int(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ports, got {text!r}") from None
    if any(not 0 < p < 65536 for p in ports):
        raise argparse.ArgumentTypeError(f"ports must be in 1..65535, got {text!r}")
    return ports


def parse_xyz(text: str) -> tuple[float, float, float]:
    """argparse type: X,Y,Z in metres (ENU)."""
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}") from None
    if not all(np.isfinite((x, y, z))):
        raise argparse.ArgumentTypeError(f"X,Y,Z must be finite, got {text!r}")
    return x, y, z


def signing_key(args: argparse.Namespace):
    """The run's key: --key-file, else $MQS_SIGNING_KEY, else none with --no-signing."""
    from mavwire.signing import SigningKey

    if args.no_signing:
        return None
    if args.key_file:
        return SigningKey.from_file(args.key_file)
    if os.environ.get(KEY_ENV):
        return SigningKey.from_env(KEY_ENV)
    raise MqsError(
        f"MAVLink 2 signing is on by default: give --key-file FILE or set {KEY_ENV} "
        "(64 hex digits), or pass --no-signing"
    )


def add_signing_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()  # both given: which one was meant?
    g.add_argument("--key-file", metavar="FILE", help=f"signing key file (default: ${KEY_ENV})")
    g.add_argument("--no-signing", action="store_true", help="send and accept unsigned frames")


def parse_speedup(text: str) -> float:
    """argparse type: a finite speed-up > 0."""
    try:
        x = float(text)
    except ValueError:
        x = float("nan")
    if not 0 < x < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return x


def add_clock_args(p: argparse.ArgumentParser) -> None:
    """--clock, --speedup; None when not given (a manifest says them instead), see
    `resolve_placement`."""
    p.add_argument("--clock", choices=("lockstep", "realtime"),
                   help="lockstep (deterministic, as fast as possible; default) or "
                        "realtime")  # fmt: skip
    p.add_argument("--speedup", type=parse_speedup, metavar="X",
                   help="realtime: sim time = wall time × X (default 1)")  # fmt: skip


# What a manifest says for every process, so that all hosts agree: refused beside --manifest.
_PLACED = {
    "vehicle": {"gcs": "--gcs", "host": "--host", "truth_ports": "--truth-ports",
                "truth_peers": "--truth-peers", "truth_log": "--truth-log", "clock": "--clock",
                "speedup": "--speedup"},
    "gcs": {"host": "--host", "port": "--port", "truth_log_port": "--truth-log-port",
            "truth_log": "--truth-log", "clock": "--clock", "speedup": "--speedup",
            "step_timeout": "--step-timeout", "retransmit": "--retransmit",
            "connect_timeout": "--connect-timeout"},
}  # fmt: skip


def apply_manifest(args: argparse.Namespace, given: list[str], why: str):
    """The manifest of ``args.manifest``, once the options it decides (``given``: those the
    user gave anyway) are refused with ``why`` it decides them; its scenario (unless it names
    none), clock and speed-up are put into ``args``."""
    from gcs.sitl.manifest import load_manifest

    if given:
        raise MqsError(f"{given[0]}: the manifest {args.manifest} {why}; drop it")
    manifest = load_manifest(args.manifest)
    if manifest.scenario is not None:
        if args.scenario is not None:
            raise MqsError(
                f"--scenario {args.scenario}: the manifest {args.manifest} names its "
                f"scenario ({manifest.scenario}); drop one of them"
            )
        args.scenario = str(manifest.scenario)
    args.clock, args.speedup = manifest.clock, manifest.speedup
    return manifest


def resolve_placement(args: argparse.Namespace, role: str):
    """`mqs vehicle|gcs`: with ``--manifest``, the addresses, clock and timeouts it gives (and
    its scenario, unless it names none), refusing the options it decides; without, the
    options' defaults. The manifest (or None)."""
    manifest = None
    if args.manifest is not None:
        given = [flag for name, flag in _PLACED[role].items() if getattr(args, name) is not None]
        manifest = apply_manifest(
            args,
            given,
            "says where every process is and how the run is clocked and timed, so "
            "that all hosts agree",
        )
    args.clock = args.clock or "lockstep"
    args.speedup = 1.0 if args.speedup is None else args.speedup
    return manifest


def add_overrun_args(p: argparse.ArgumentParser, defaults: bool = True) -> None:
    """--on-overrun, --overrun-steps; defaults False: None when not given (`mqs run`, which
    refuses them where they mean nothing)."""
    from gcs.sitl.realtime import OVERRUN_POLICIES, OVERRUN_STEPS

    p.add_argument("--on-overrun", choices=OVERRUN_POLICIES, default="slow" if defaults else None,
                   help="real time: a fusion center more than --overrun-steps behind its clock "
                        "slows the run's speed-up to what it keeps (slow, default) or stops it, "
                        "status 4 (stop)")  # fmt: skip
    p.add_argument(
        "--overrun-steps",
        type=step_count,
        default=OVERRUN_STEPS if defaults else None,
        metavar="N",
        help=f"real time: how far behind is an overrun (default {OVERRUN_STEPS})",
    )


def check_clock_args(args: argparse.Namespace) -> None:
    """`--speedup` other than 1, `--on-overrun` and `--overrun-steps` only with `--clock
    realtime` (lockstep has no speed-up and never falls behind a clock)."""
    if args.clock == "lockstep" and args.speedup != 1.0:
        raise MqsError(
            f"--speedup {args.speedup:g} needs --clock realtime (lockstep has no speed-up: it "
            "steps as fast as the processes answer)"
        )
    overrun = [getattr(args, n, None) for n in ("on_overrun", "overrun_steps")]
    if args.clock == "lockstep" and any(v is not None for v in overrun):
        raise MqsError(
            "--on-overrun / --overrun-steps: what a real-time run does when it falls behind "
            "its clock; add --clock realtime (lockstep never falls behind)"
        )


def check_swarm_size(scenario: Scenario) -> None:
    """A SITL swarm's vehicles are MAVLink system ids 1..N below the fusion center's
    (`mavwire.ids.MAX_SWARM_AGENTS`): one line naming the bound, before anything starts."""
    if scenario.n_agents > MAX_SWARM_AGENTS:
        raise MqsError(
            f"{scenario.source} has {scenario.n_agents} agents; the SITL gives each the MAVLink "
            f"system id of its agent id and the fusion center is {GCS_SYSID}, so it flies at "
            f"most {MAX_SWARM_AGENTS} (the in-process engine, --engine fast, has no such bound)"
        )


def add_fault_args(p: argparse.ArgumentParser) -> None:
    from mavwire.faults import link_faults_arg

    p.add_argument("--link-faults", type=link_faults_arg, metavar="SPEC",
                   help="seeded faults on every radio link, replacing the scenario's "
                        "[sitl.link_faults], e.g. loss=0.2,latency=0.01,jitter=0.005,"
                        "duplicate=0.01,reorder=0.05,seed=3")  # fmt: skip


def fault_plan(args: argparse.Namespace, sc: Scenario):
    """The run's `LinkFaultPlan`: --link-faults on every link, else the scenario's."""
    from mavwire.faults import LinkFaultPlan

    spec = getattr(args, "link_faults", None)
    return sc.sitl.link_faults if spec is None else LinkFaultPlan(spec)


def start_position(scenario: Scenario, agent_id: int) -> tuple[float, float, float]:
    """Where agent `agent_id` starts: its place in the planned configuration at t = 0."""
    from gcs.planning.plan import plan_for_time, plan_path

    traj = plan_for_time(plan_path(scenario), scenario, 1.0).trajectory
    lead0 = traj.leader_reference(0.0)[:, 0, :]  # (3 axes, 3 leaders)
    pos = np.asarray(scenario.formation.H)[agent_id - 1] @ lead0.T
    return float(pos[0]), float(pos[1]), float(pos[2])


def parse_origin(text: str) -> tuple[float, float, float]:
    """argparse type: LAT,LON,ALT (degrees, degrees, metres AMSL), validated."""
    from mavwire.errors import WireError
    from mavwire.frames import GeodeticOrigin

    try:
        lat, lon, alt = (float(v) for v in text.split(","))
        GeodeticOrigin(lat, lon, alt)
    except ValueError as e:
        detail = str(e) if isinstance(e, WireError) else "three numbers"
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}: {detail}") from None
    return lat, lon, alt


def cmd_standalone(args: argparse.Namespace, sc: Scenario) -> int:
    from mavwire.frames import GeodeticOrigin
    from vehicle_sim.standalone import StandaloneConfig, run_standalone

    start = args.start or (0.0, 0.0, 0.0)
    if start[2] != 0.0:
        raise MqsError(f"--start {start}: a standalone vehicle starts landed; Z must be 0")
    cfg = StandaloneConfig(
        agent_id=args.sysid,
        params=sc.quad,
        gains=sc.gains,
        yaw_gains=sc.yaw_gains,
        dt_s=sc.dt_s,
        station_addr=args.gcs,
        origin=GeodeticOrigin(*args.origin),
        start_xy_m=(start[0], start[1]),
        bind_host=args.host,
        bind_port=args.port,
        key=signing_key(args),
        speedup=args.speedup,
    )
    return run_standalone(cfg)


def cmd_vehicle(args: argparse.Namespace) -> int:
    try:
        return _cmd_vehicle(args)
    except Terminated:  # told to stop before its loop took SIGTERM over: as told in it, 0
        return 0


def _cmd_vehicle(args: argparse.Namespace) -> int:
    from vehicle_sim.process import VehicleConfig, VehicleProcess

    if args.standalone and args.manifest is not None:
        raise MqsError("--manifest places swarm vehicles; a --standalone vehicle takes --gcs")
    manifest = resolve_placement(args, "vehicle")
    sc = load_scenario(args.scenario)
    if not args.standalone:
        check_clock_args(args)
    if args.standalone:
        args.gcs = args.gcs or DEFAULT_GCS
        args.host = args.host or "127.0.0.1"
        return cmd_standalone(args, sc)
    n = sc.n_agents
    if not 1 <= args.sysid <= n:
        raise MqsError(f"--sysid {args.sysid} is not an agent of {sc.source} (valid: 1..{n})")
    if manifest is not None:
        manifest.check_scenario(sc)
        place, fc = manifest.vehicles[args.sysid], manifest.fusion_center
        truth_addrs = manifest.truth_addrs()
        args.gcs, args.truth_log, args.host = fc.swarm_addr, fc.truth_log_addr, place.bind
        # as `mqs run` gives its vehicles: half the fusion center's loss timeout, so that a
        # follower that waited for a dead neighbour still answers in time
        if args.truth_timeout is None:
            args.truth_timeout = manifest.loss_timeout_s / 2
        if args.exit_after is None:
            args.exit_after = manifest.exit_after_s
        if args.setpoint_timeout is None and args.clock == "lockstep":
            args.setpoint_timeout = LOCKSTEP_SETPOINT_TIMEOUT_S
    else:
        truth_addrs = _truth_addrs(args, n)
    args.gcs = args.gcs or DEFAULT_GCS
    args.truth_timeout = 30.0 if args.truth_timeout is None else args.truth_timeout
    args.exit_after = EXIT_AFTER_S if args.exit_after is None else args.exit_after
    i = args.sysid - 1
    graph = sc.graph
    from gcs.latency import max_delay_steps

    # [[faults]] of this vehicle: it dies at its step (lockstep: the step is the run's), or
    # flies through a cut on the last answer it had, carried (as under [latency])
    mine = [f for f in sc.faults if f.agent_id == args.sysid]
    dies_at = next((f.steps(sc.dt_s)[0] for f in mine if f.kind == "vehicle_loss"), None)
    cut_steps = max(
        (k1 - k0 + 2 for f in mine if f.kind == "link_cut" for k0, k1 in [f.steps(sc.dt_s)]),
        default=0,
    )  # the answer flown last before a cut is this old when the first after it comes
    cfg = VehicleConfig(
        agent_id=args.sysid,
        n_agents=n,
        in_neighbour_ids=tuple(j + 1 for j in graph.in_neighbours[i]),
        out_neighbour_ids=tuple(a + 1 for a, nbrs in enumerate(graph.in_neighbours) if i in nbrs),
        params=sc.quad,
        gains=sc.gains,
        yaw_gains=sc.yaw_gains,
        snap_feedforward=sc.snap_feedforward,
        dt_s=sc.dt_s,
        orders=sc.measured_orders,
        measurement_sigma=sc.noise.measurement_sigma,
        disturbance_sigma_m_s2=sc.noise.disturbance_accel_sigma_m_s2,
        seed=sc.seed,
        start_pos_m=args.start or start_position(sc, args.sysid),
        gcs_addr=args.gcs,
        truth_addrs=truth_addrs,
        truth_log_addr=args.truth_log,
        bind_host=args.host,
        key=signing_key(args),
        setpoint_timeout_s=args.setpoint_timeout,
        truth_timeout_s=args.truth_timeout,
        clock=args.clock,
        speedup=args.speedup,
        link_faults=fault_plan(args, sc).uplink(args.sysid),
        truth_board=args.truth_board,
        # a cut vehicle carries its last answer whatever [latency] says (it has no delays)
        latency_compensation=sc.latency.compensate or not sc.latency.active,
        delayed_answers=(sc.latency.active or cut_steps > 0) and args.clock == "lockstep",
        max_delay_steps=max(max_delay_steps(sc.latency, sc.dt_s), cut_steps),
        dies_at_step=dies_at,
        planned_deaths={
            f.agent_id: f.steps(sc.dt_s)[0] for f in sc.faults if f.kind == "vehicle_loss"
        },
    )
    vehicle = VehicleProcess(cfg)
    if args.exit_after > 0:  # a vehicle of `mqs run` passes 0: its lifeline ends it
        from gcs.sitl.lifeline import watch_silence

        def say(text: str) -> None:
            print(f"vehicle {cfg.agent_id}: {text}", file=sys.stderr, flush=True)

        watch_silence(lambda: vehicle.st.last_fc_wall_s, args.exit_after, say)
    return vehicle.run()


DEFAULT_GCS = ("127.0.0.1", 14560)
# lockstep: a vehicle waits for its peers; only a long silence means the fusion center is gone
# (then it holds position). What `mqs run` gives its vehicles, and a manifest's.
LOCKSTEP_SETPOINT_TIMEOUT_S = 30.0


def _truth_addrs(args: argparse.Namespace, n: int) -> dict[int, tuple[str, int]]:
    """Every vehicle's truth-channel address from --truth-peers (HOST:PORT each) or
    --truth-ports (ports on --host); the bind address (--host) defaults to this vehicle's own
    truth peer's host."""
    if args.truth_peers is not None:
        addrs, flag = args.truth_peers, "--truth-peers"
    elif args.truth_ports is not None:
        host = args.host or "127.0.0.1"
        addrs, flag = [(host, p) for p in args.truth_ports], "--truth-ports"
    else:
        raise MqsError(
            "--truth-peers (or --truth-ports, or --manifest) is required for a swarm vehicle "
            "(or pass --standalone)"
        )
    if len(addrs) != n:
        raise MqsError(f"{flag} lists {len(addrs)} addresses; the scenario has {n} vehicles")
    if args.host is None:
        args.host = addrs[args.sysid - 1][0]
    return {j + 1: a for j, a in enumerate(addrs)}


def _open_log(args: argparse.Namespace, sc: Scenario, key, plan, traj, faults):
    """The fusion center's run log: every datagram as it passes, estimates each step."""
    from gcs.engine import n_steps_for
    from gcs.foxglove.scene import foxglove_scene
    from gcs.logbook.runinfo import RunInfo
    from gcs.logbook.runlog import RunLog

    # raw datagrams, and each frame decoded as JSON (Foxglove plots) unless --no-decoded-log;
    # the offload child decodes and writes, off the fusion center's step
    log = RunLog(args.log, offload=True, decode=None if args.decoded_log else ())
    info = RunInfo(
        args.scenario_name or sc.source,
        sc.text,
        sc.seed,
        tuple(sys.argv),
        f"sitl-{args.clock}",
        "" if key is None else key.fingerprint,
    )
    log.start(
        info,
        dt_s=sc.dt_s,
        total_time_s=traj.total_time_s,
        settle_s=args.settle,
        n_steps=n_steps_for(traj.total_time_s, sc.dt_s, args.settle),
        waypoints_m=plan.path.waypoints_m,
        extra={"link_faults": json.dumps(faults.describe(sc.agent_ids))},
    )
    log.scene(foxglove_scene(sc, traj))
    return log


def _close_log(log, run, dt_ns: int) -> None:
    """Link counters and the result; close (truth and safety went in step by step)."""
    t_end = (len(run.truth) - 1) * dt_ns
    log.link_stats(t_end, {int(i): _link_counters(r) for i, r in run.link_report.items()})
    log.close(run_dict(run) | {"link_faults": run.link_faults})


def _link_counters(report: dict) -> dict[str, int]:
    """A vehicle's link counters for the log (flat integers, as `mqs inspect` reads them)."""
    out = dict(report.get("rejected", {}))
    out["retransmits"] = report.get("retransmits", 0)
    for name, n in report.get("measurements", {}).items():
        if isinstance(n, int):  # the counts; the arrival ages are in the summary
            out[f"measurements_{name}"] = n
    return out


def run_dict(run) -> dict:
    """The run's result as JSON: `RunResult.to_dict()` (with the swarm's `changes` and the
    agent ids `lost`: silent on their link, or declared lost)."""
    return run.result.to_dict()


def _live_view(args: argparse.Namespace, sc: Scenario, plan, traj):
    """The fusion center's live Rerun view: `--view`/`--serve` (saving to `--rrd` too), or
    `--rrd` alone (a file written as the run flies); None without them."""
    if not (args.view or args.serve or args.rrd):
        return None
    from gcs.viz.cli import live_view_from_args

    # twice a second: the fusion center's CPU is the lockstep's critical path (a block costs
    # ~5–15 ms of CPU, bench/bench_sitl_view.py)
    return live_view_from_args(args, sc, plan, traj, file_only=True, flush_interval_s=0.5)


def _progress_file(path: str):
    """A fusion center's progress callback: "STEPS_DONE STEPS" written to ``path`` (replaced
    whole, so a reader never sees half a line), for the launcher's progress line."""
    tmp = f"{path}.tmp"

    def write(done: int, total: int) -> None:
        with open(tmp, "w") as f:
            f.write(f"{done} {total}\n")
        os.replace(tmp, path)

    return write


def cmd_gcs(args: argparse.Namespace) -> int:
    from gcs.foxglove.live import foxglove_from_args
    from gcs.mission import plan_mission
    from gcs.planning.plan import plan_for_time
    from gcs.safety import EXIT_STOPPED, exit_status
    from gcs.sitl.evaluation_feed import EvaluationFeed, log_sink, view_sink
    from gcs.sitl.fusion_process import FusionCenterProcess
    from gcs.sitl.realtime import OVERRUN_STEPS, clock_report, uplink_age

    manifest = resolve_placement(args, "gcs")
    check_clock_args(args)
    sc = load_scenario(args.scenario)
    check_swarm_size(sc)
    refuse_for_clock(sc, args.clock)
    if args.truth_log is not None and args.truth_log_port is not None:
        raise MqsError("--truth-log HOST:PORT and --truth-log-port P: give one of them")
    if manifest is not None:
        manifest.check_scenario(sc)
        fc_place = manifest.fusion_center
        args.host, args.port = fc_place.bind, fc_place.port
        args.truth_log = (fc_place.bind, fc_place.truth_log_port)
        args.step_timeout = manifest.loss_timeout_s
        args.retransmit = manifest.retransmit_s
        args.connect_timeout = manifest.connect_timeout_s
    args.host = args.host or "127.0.0.1"
    args.port = 14560 if args.port is None else args.port
    if args.truth_log is None:
        args.truth_log = (args.host, args.truth_log_port or 0)
    args.step_timeout = 30.0 if args.step_timeout is None else args.step_timeout
    if args.settle is None:
        args.settle = sc.safety.settle_s
    key = signing_key(args)  # before planning: a bad key file fails at once
    plan = plan_mission(sc, args.total_time)
    if plan.total_time_s is None:
        raise MqsError(f"no feasible total time for {sc.source}: {plan.tstar.reason}")
    traj = plan_for_time(plan.path, sc, plan.total_time_s).trajectory
    faults = fault_plan(args, sc)
    view = _live_view(args, sc, plan, traj)  # first: a bad --rrd or port leaves no log open
    fox = log = None
    try:
        fox = foxglove_from_args(args, sc, traj)
        log = _open_log(args, sc, key, plan, traj, faults) if args.log else None
    except BaseException:
        for v in (view, fox):
            if v is not None:
                v.close()
        raise
    dt_ns = int(round(sc.dt_s * 1e9))
    holder: dict = {}
    sinks = [] if log is None else [log_sink(log, dt_ns)]
    sinks += [view_sink(v) for v in (view, fox) if v is not None]
    feed = EvaluationFeed(sinks)

    def step_observer(k: int, out) -> None:
        if log is not None:
            log.estimate(k, k * dt_ns, out.estimate, out.p_diag)
        feed.on_step(k, out)

    fc = None
    try:  # a fusion center that cannot start (its port taken) still closes the log it opened
        fc = FusionCenterProcess(
            sc,
            traj,
            host=args.host,
            port=args.port,
            truth_log=args.truth_log,
            retransmit_s=args.retransmit,
            connect_timeout_s=args.connect_timeout or 60.0,
            placement=None if manifest is None else manifest.describe,
            key=key,
            settle_s=args.settle,
            step_timeout_s=args.step_timeout,
            clock=args.clock,
            speedup=args.speedup,
            link_faults=faults,
            truth_board=args.truth_board,
            on_overrun=args.on_overrun or "slow",
            overrun_steps=OVERRUN_STEPS if args.overrun_steps is None else args.overrun_steps,
            observer=None
            if log is None
            else log.link_observer(lambda: holder["fc"].current_step * dt_ns),
            on_reject=None
            if log is None
            else log.rejection_observer(lambda: holder["fc"].current_step * dt_ns),
            step_observer=step_observer if sinks else None,
        )
        holder["fc"] = feed.process = fc
        if not args.quiet:
            print(
                f"fusion center listening on {args.host}:{fc.port}; evaluation truth on "
                f"{args.truth_log[0]}:{fc.truth_log_port} (mqs vehicle --truth-log)",
                flush=True,
            )
        run = fc.run(progress=None if args.progress is None else _progress_file(args.progress))
        feed.finish()
    except BaseException as exc:
        if log is not None:
            log.close(status="aborted", error=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        if fc is not None:
            fc.close()
        for v in (view, fox):
            if v is not None:
                v.close()
    if log is not None:
        _close_log(log, run, dt_ns)
    # Agents (not lost) whose truth never reached the evaluation port: their safety is
    # unknown, not failed (vehicles started by hand without --truth-log).
    lost_ids = set(run.lost)
    no_truth = [
        i + 1
        for i in range(sc.n_agents)
        if i + 1 not in lost_ids and np.isnan(run.truth[:, i]).all()
    ]
    summary = {
        "run": run_dict(run),
        "truth_missing": no_truth,
        "link_faults": run.link_faults,
        "clock": {"mode": run.clock, "speedup": args.speedup}
        | (
            clock_report(args.speedup, run.result.sim_time_s, run.result.wall_time_s)
            | {"uplink_age_ms": uplink_age(run.links)}
            if run.clock == "realtime"
            else {}
        ),
        "links": run.link_report,
        "sends_skipped": run.sends_skipped,
        "overrun": run.overrun,
        "step_latency_ms": run.step_latency_ms(),
        "truth_gaps": run.truth_gaps,
        "peers": {a: vars(s) | {"dropped": s.dropped} for a, s in run.peer_stats.items()},
        # CPU seconds of this process and of its finished children (the log's writer)
        "cpu_s": {
            "fusion_center": time.process_time(),
            "children": resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
            + resource.getrusage(resource.RUSAGE_CHILDREN).ru_stime,
        },
    }
    if args.result:
        np.savez(args.result, estimates=run.estimates, setpoints=run.setpoints, truth=run.truth)
    if args.summary:
        with open(args.summary, "w") as fh:
            json.dump(summary, fh)
    if no_truth:
        where = f"{args.truth_log[0]}:{fc.truth_log_port}"
        print(
            f"mqs gcs: no truth from agents {no_truth} reached the evaluation port {where}, "
            f"so the run's safety cannot be judged; start each vehicle with --truth-log {where}",
            file=sys.stderr,
        )
        return EXIT_STOPPED
    if not args.quiet:
        print(format_run(sc, run.result))
        for line in (format_link_age(summary), format_clock(summary)):
            if line is not None:
                print(line)
    if (run.overrun or {}).get("stopped_at_step") is not None:
        if args.quiet:  # the one line says why, quiet or not
            print(format_clock(summary), file=sys.stderr)
        return EXIT_STOPPED
    return exit_status(run.result.feasible, len(run.lost))


def register(sub: argparse._SubParsersAction) -> None:
    v = sub.add_parser("vehicle", help="run one simulated quadcopter (a SITL vehicle process)")
    v.add_argument("--sysid", type=int, required=True, help="agent id = MAVLink system id")
    v.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: embedded)")
    v.add_argument("--manifest", metavar="FILE",
                   help="swarm manifest (TOML, docs/manifest.md): this vehicle's addresses, its "
                        "peers', the fusion center's, the clock and timeouts")  # fmt: skip
    v.add_argument("--gcs", type=parse_addr, metavar="HOST:PORT",
                   help="the fusion center's UDP address (default 127.0.0.1:14560)")  # fmt: skip
    v.add_argument("--host", help="address to bind (default: this vehicle's --truth-peers "
                                  "host, else 127.0.0.1)")  # fmt: skip
    peers = v.add_mutually_exclusive_group()
    peers.add_argument("--truth-peers", type=parse_addrs, metavar="H1:P1,H2:P2,…",
                       help="truth-channel address of every vehicle, in agent order (this "
                            "vehicle binds its own)")  # fmt: skip
    peers.add_argument("--truth-ports", type=parse_ports, metavar="P1,P2,…",
                       help="truth-channel UDP port of every vehicle on --host, in agent "
                            "order (every vehicle on this host)")  # fmt: skip
    v.add_argument("--standalone", action="store_true",
                   help="no fusion center: fly for a ground station at --gcs")  # fmt: skip
    v.add_argument("--port", type=int, default=0,
                   help="standalone: UDP port to bind (default: any free port)")  # fmt: skip
    v.add_argument("--origin", type=parse_origin, default=(47.397742, 8.545594, 488.0),
                   metavar="LAT,LON,ALT",
                   help="standalone: geodetic origin (deg, deg, m AMSL)")  # fmt: skip
    add_clock_args(v)
    add_fault_args(v)
    v.add_argument("--truth-log", type=parse_addr, metavar="HOST:PORT",
                   help="evaluation port recording truth (never read by the filter)")  # fmt: skip
    v.add_argument("--truth-board", metavar="FILE",
                   help="lockstep, every vehicle on this host: the truth channel through this "
                        "shared-memory board (mqs run makes one) instead of datagrams")  # fmt: skip
    v.add_argument("--start", type=parse_xyz, metavar="X,Y,Z",
                   help="start position, m ENU (default: its planned place at t=0)")  # fmt: skip
    v.add_argument("--truth-timeout", type=positive, metavar="S",
                   help="measure the others after S s without an in-neighbour's truth "
                        "(default 30; with --manifest, half its loss_timeout_s)")  # fmt: skip
    v.add_argument("--setpoint-timeout", type=float, metavar="S",
                   help="hold position after S s without setpoints (lockstep: wall, default 10;"
                        " realtime: sim time, default 2)")  # fmt: skip
    v.add_argument("--exit-after", type=non_negative, metavar="S",
                   help="exit (status 0, one line on stderr) after S wall seconds without a "
                        "frame from the fusion center, counted from the start or its last one "
                        f"(default {EXIT_AFTER_S:g}: more than its 30 s loss timeout plus the "
                        "120 s of delay a link fault can add; 0: never; a vehicle of mqs run "
                        "ends with its launcher instead)")  # fmt: skip
    add_signing_args(v)
    v.set_defaults(handler=cmd_vehicle)

    g = sub.add_parser("gcs", help="run the fusion center (a SITL ground-station process)")
    g.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: embedded)")
    g.add_argument("--scenario-name", metavar="NAME",
                   help="the scenario's name for the log (default: the --scenario path; mqs run "
                        "gives the user's file, not its temporary copy)")  # fmt: skip
    g.add_argument("--T", dest="total_time", type=mission_time, metavar="SECONDS",
                   help="total time (default: scenario's, else T* by bisection)")  # fmt: skip
    g.add_argument("--settle", type=non_negative, metavar="S",
                   help="how long to fly on after T, holding the goal, still checked "
                        "(default: the scenario's [safety] settle_s)")  # fmt: skip
    g.add_argument("--manifest", metavar="FILE",
                   help="swarm manifest (TOML, docs/manifest.md): the fusion center's addresses, "
                        "where each vehicle runs, the clock and timeouts")  # fmt: skip
    g.add_argument("--host", help="address to bind (default 127.0.0.1)")
    g.add_argument("--port", type=int, help="the swarm's UDP port (default 14560)")
    g.add_argument("--truth-log-port", type=int,
                   help="evaluation truth port on --host (default: any free port)")  # fmt: skip
    g.add_argument("--truth-log", type=parse_addr, metavar="HOST:PORT",
                   help="evaluation truth address to bind (or --truth-log-port)")  # fmt: skip
    g.add_argument("--retransmit", type=positive, metavar="S",
                   help="lockstep: send a tick again after S wall seconds without its "
                        "acknowledgement (default 1 on a clean link; a few round trips of "
                        "the network)")  # fmt: skip
    g.add_argument("--connect-timeout", type=positive, metavar="S",
                   help="give up once no new vehicle announced itself for S s "
                        "(default 60)")  # fmt: skip
    g.add_argument("--truth-board", metavar="FILE",
                   help="lockstep: also read the evaluation truth from the vehicles' "
                        "shared-memory board")  # fmt: skip
    g.add_argument("--step-timeout", type=positive, metavar="S",
                   help="mark a vehicle lost after this many seconds of silence "
                        "(default 30)")  # fmt: skip
    add_fault_args(g)
    g.add_argument("--result", metavar="FILE.npz", help="write estimates/setpoints/truth")
    g.add_argument("--summary", metavar="FILE.json", help="write the run summary as JSON")
    g.add_argument("--log", metavar="FILE.mcap", help="write the run's MCAP log (a new file)")
    g.add_argument("--decoded-log", action=argparse.BooleanOptionalAction, default=True,
                   help="log each frame decoded as JSON too (default; Foxglove plots)")  # fmt: skip
    g.add_argument("--quiet", action="store_true", help="print nothing")
    g.add_argument("--progress", metavar="FILE",
                   help="write 'DONE STEPS' to FILE as it flies (mqs run reads it)")  # fmt: skip
    from gcs.viz.cli import add_view_args

    add_view_args(g)  # --view / --serve / --rrd: a live Rerun view fed by this process
    from gcs.foxglove.live import add_foxglove_args

    add_foxglove_args(g)  # --foxglove: the same steps to the Foxglove app
    add_clock_args(g)
    add_overrun_args(g, defaults=False)
    add_signing_args(g)
    g.set_defaults(handler=cmd_gcs)


def build_parser() -> argparse.ArgumentParser:
    """`mqs` with only the process commands (`vehicle`, `gcs`): what a launcher's forked
    vehicle runs (`gcs.sitl.launcher.start_child`), without the rest of the CLI."""
    parser = OneLineParser(prog="mqs")
    register(parser.add_subparsers(dest="command", metavar="COMMAND"))
    return parser
