"""`mqs run` for the multi-process SITL: plan, start the fusion center and N vehicle processes,
supervise them, tear everything down, summarise.

Every child is started by this process and ended by it: on completion, on Ctrl-C or SIGTERM
(children ignore Ctrl-C until they set their own handler: the launcher tears them down), or
(with `keep_going=False`) as soon as any vehicle dies early. Should the launcher itself die
without teardown (SIGKILL), each child ends on its own through its lifeline
(`gcs.sitl.lifeline`), and the first to see that removes the run's temporary folder and truth
board. A vehicle that reports its divergence
exits with `mavwire.status.EXIT_DIVERGED`: that is the run's result (the fusion center ends it
with a `diverged` violation), not a death. The signing key reaches children through the environment
(MQS_SIGNING_KEY), never a command line; logs keep only its fingerprint.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs.command import run_command
from gcs.errors import MqsError
from gcs.safety import EXIT_LOST, EXIT_SAFE, EXIT_STOPPED, EXIT_UNSAFE
from gcs.scenario import Scenario
from gcs.sitl import refuse_for_clock
from gcs.sitl.cli import LOCKSTEP_SETPOINT_TIMEOUT_S, check_swarm_size
from gcs.sitl.cli import build_parser as process_commands
from gcs.sitl.lifeline import Lifeline
from gcs.sitl.manifest import Manifest
from mavwire.faults import FaultSpec
from mavwire.signing import DEFAULT_ENV_VAR as KEY_ENV
from mavwire.signing import SigningKey
from mavwire.status import EXIT_DIVERGED
from mavwire.truth_board import create_board_file


class LaunchError(MqsError):
    """A SITL process failed to start, died early, or the run timed out."""


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """n distinct UDP ports free on `host` right now (bound, then released), below the
    operating system's ephemeral range where it can be read: a port the OS hands out for a
    bind to port 0 (every vehicle's own socket does that) could otherwise be taken before the
    process it was chosen for binds it."""
    low = _ephemeral_low()
    socks: list[socket.socket] = []
    try:
        if low is not None:
            for port in random.sample(range(_FIRST_PORT, low), low - _FIRST_PORT):
                if len(socks) == n:
                    break
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    s.bind((host, port))
                except OSError:
                    s.close()
                    continue
                socks.append(s)
        while len(socks) < n:  # no range known (or too few free below it): the OS's choice
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


_FIRST_PORT = 20000  # lowest port free_udp_ports picks below the ephemeral range


def _ephemeral_low() -> int | None:
    """The lowest port of Linux's ephemeral range, if it leaves room below it to pick from."""
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return low if low > _FIRST_PORT + 1000 else None


@dataclass
class SitlOutcome:
    """What the fusion center wrote, read back: its summary and the arrays for comparisons."""

    summary: dict
    estimates: np.ndarray
    setpoints: np.ndarray
    truth: np.ndarray
    wall_time_s: float


def _precompile() -> None:
    """Byte-compile the project once so N + 1 children do not each compile the 1.8 MB MAVLink
    bindings from source (~2.6 s apiece here when PYTHONDONTWRITEBYTECODE is set)."""
    import compileall

    import estimator
    import gcs
    import mavwire
    import vehicle_sim

    for pkg in (gcs, vehicle_sim, estimator, mavwire):
        compileall.compile_dir(Path(pkg.__file__).parent, quiet=1)
    # Compile numba's kernels once, into its on-disk cache, before N vehicles would each
    # compile them at once (seconds apiece on 2 cores, while their peers wait).
    import numpy as np

    from estimator.gains import OuterLoopGains
    from vehicle_sim.controller import YawGains
    from vehicle_sim.numba_backend import control_fast, output_derivatives_fast, rk4_step_fast
    from vehicle_sim.params import QuadParams
    from vehicle_sim.state import hover_state

    params = QuadParams()
    x = hover_state(np.zeros((1, 3)), params)
    z = np.zeros((1, 3))
    ctrl = control_fast(x, np.zeros((1, 5, 3)), z, z, params, OuterLoopGains(), YawGains())
    rk4_step_fast(x, ctrl.u_tilde, params, 0.01, disturbance_accel_m_s2=z)
    output_derivatives_fast(x, params)
    from gcs.sitl import step_traffic
    from mavwire import frame_kernels, truth_board
    from vehicle_sim import fast_step

    frame_kernels.precompile()  # every process's framing
    truth_board.precompile()  # the fusion center's read of the board
    fast_step.precompile()  # the vehicles' compiled lockstep step
    step_traffic.precompile()  # the fusion center's


def _lower_priority() -> None:
    """Vehicles run at a lower priority than the fusion center, so that its burst of N sends
    per step is not preempted by each woken vehicle (on 2 cores that preemption made every
    sendto cost ~0.7 ms)."""
    os.nice(5)


def _leave_ctrl_c_to_the_launcher() -> None:
    """A child ignores SIGINT (an ignored signal stays ignored across exec, and Python then
    installs no KeyboardInterrupt handler): Ctrl-C reaches the whole process group, and a
    child still importing would print a traceback. The launcher tears it down instead; a
    command that wants SIGINT (a vehicle's clean stop) sets its own handler."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _fresh_child_setup(nice: bool) -> Callable[[], None]:
    def setup() -> None:  # in the child, between fork and exec
        _leave_ctrl_c_to_the_launcher()
        if nice:
            _lower_priority()

    return setup


class ForkedChild:
    """A child started by :func:`start_child` as a fork of this process: the part of
    ``subprocess.Popen``'s interface the launcher uses (pid, poll, wait, send_signal, kill)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)  # −N: killed by signal N
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            time.sleep(0.01)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def start_child(
    args: list[str],
    env: dict[str, str],
    *,
    nice: bool = False,
    fork: bool = True,
    lifeline: Lifeline | None = None,
) -> subprocess.Popen | ForkedChild:
    """Start ``mqs ARGS`` as a child process. With ``fork``, forked from this process when it
    runs no other thread (fork copies only the calling thread): the child has the modules and
    numba kernels the launcher already loaded (`_precompile`), so a vehicle starts in ~0.1 s
    of CPU instead of ~1.2 s of imports and kernel loading, which at N = 8 on 2 cores was ~5 s
    before the first step. A forked child ends without the exit handlers (they are the
    launcher's: its temporary folder's cleanup among them), so only a command that closes what
    it opened itself may be forked: a vehicle does; the fusion center's log and Rerun
    recording are finished by exit handlers, so it takes a fresh interpreter, as does every
    child while another thread runs.

    With ``lifeline``, the child gets its read end and ends when this process does, however
    it ends (see `gcs.sitl.lifeline`). Either way the child ignores SIGINT until it sets its
    own handler (`_leave_ctrl_c_to_the_launcher`)."""
    if lifeline is not None:
        env = lifeline.child_env(env)
    if not fork or threading.active_count() > 1:
        return subprocess.Popen(
            [sys.executable, "-m", "gcs", *args],
            env=env,
            preexec_fn=_fresh_child_setup(nice),
            pass_fds=() if lifeline is None else (lifeline.read_fd,),
        )
    sys.stdout.flush()
    sys.stderr.flush()
    # SIGINT blocked across the fork: the child, born with the launcher's handler, must not
    # raise its KeyboardInterrupt before it ignores SIGINT; the launcher takes one after
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    pid = os.fork()
    if pid:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)
        return ForkedChild(pid)
    rc = 1
    try:  # the child: `mqs ARGS` as a fresh process would run it, then out
        if lifeline is not None:
            lifeline.close_in_fork()  # the launcher's end: only the launcher may hold it
        _leave_ctrl_c_to_the_launcher()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_SETMASK, held)
        os.environ.clear()
        os.environ.update(env)
        if nice:
            _lower_priority()
        rc = run_command(args, process_commands)
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 1
    except BaseException:  # what an interpreter would print before exiting 1
        import traceback

        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(rc)  # never the launcher's cleanup (temporary folders, atexit)


def _child_env(key: SigningKey | None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop(KEY_ENV, None)
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # let children use the compiled bytecode
    if key is not None:
        env[KEY_ENV] = key.to_hex()
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def launch_sitl(
    scenario: Scenario,
    total_time_s: float,
    *,
    key: SigningKey | None,
    host: str = "127.0.0.1",
    settle_s: float | None = None,
    timeout_s: float | None = None,
    setpoint_timeout_s: float | None = None,
    workdir: Path | None = None,
    progress: Callable[[str], None] | None = None,
    clock: str = "lockstep",
    speedup: float = 1.0,
    log_path: Path | None = None,
    keep_going: bool = False,
    loss_timeout_s: float | None = None,
    link_faults: FaultSpec | None = None,
    fc_args: Sequence[str] = (),
    on_started: Callable[[dict[str, tuple[str, int]]], None] | None = None,
    on_steps: Callable[[int, int], None] | None = None,
    on_overrun: str | None = None,
    overrun_steps: int | None = None,
    manifest: Manifest | None = None,
) -> SitlOutcome:
    """Fly `scenario` for T = `total_time_s` as N + 1 processes on `host`; `clock` "lockstep"
    (deterministic) or "realtime" (wall clock × `speedup`).

    keep_going: a vehicle that dies does not stop the run; the fusion center marks it lost
      after `loss_timeout_s` of silence and flies on with the others, whose followers measure
      the in-neighbours still alive (the summary's `links` say who was lost and when, its
      `run.lost` what that did to the survivors).
    link_faults: faults on every radio link, replacing the scenario's [sitl.link_faults]
      (each process derives its own link's stream from it, see `mavwire.faults`).
    fc_args: more `mqs gcs` options, e.g. `--serve` for a live Rerun view of the run.
    on_started: called once every process has started, with the run's addresses
      (``fusion_center``: the swarm port, ``truth_log``: the evaluation port), e.g. to inject
      traffic during the flight (`gcs.swarm.Swarm.fly`'s ``during``).
    on_steps: called with (steps flown, steps) as the fusion center reports them (every 100
      steps), e.g. for a progress line.
    on_overrun, overrun_steps: real time, a fusion center that falls behind its clock
      (`gcs.sitl.realtime.Overrun`); None: its defaults.
    manifest: a swarm manifest whose fusion center is on this host: the fusion center and the
      vehicles placed on this host are started with ``--manifest`` (its addresses, clock and
      timeouts; `host`, `clock`, `speedup` and `loss_timeout_s` here are then not used), the
      others are waited for, started on their hosts by the user (`mqs run --manifest` or `mqs
      vehicle --manifest` there); the fusion center names any that never connect. The truth
      channel goes through a shared-memory board when every process is on this host (in
      lockstep), else as datagrams.
    """
    check_swarm_size(scenario)
    refuse_for_clock(scenario, clock)
    planned_deaths = {f"vehicle {f.agent_id}" for f in scenario.faults if f.kind == "vehicle_loss"}
    if settle_s is None:  # the scenario's tail after T, still checked
        settle_s = scenario.safety.settle_s
    n = scenario.n_agents
    say = progress or (lambda _msg: None)
    here = list(range(1, n + 1))  # the vehicles this launcher starts
    if manifest is not None:
        manifest.check_scenario(scenario)
        local = manifest.local_hosts()
        if manifest.fusion_center.host not in local:
            raise LaunchError(
                f"the manifest's fusion center is on {manifest.fusion_center.host} "
                f"({manifest.fusion_center.address}), not this host"
            )
        clock, speedup = manifest.clock, manifest.speedup
        here = [i for i, v in manifest.vehicles.items() if v.host in local]
    away = [i for i in range(1, n + 1) if i not in here]
    _precompile()
    with tempfile.TemporaryDirectory(prefix="mqs-sitl-", dir=workdir) as tmp:
        tmpdir = Path(tmp)
        scen_path = tmpdir / "scenario.toml"
        scen_path.write_text(scenario.text)
        result_path = tmpdir / "result.npz"
        summary_path = tmpdir / "summary.json"
        progress_path = tmpdir / "progress"
        if manifest is None:
            ports = free_udp_ports(n + 2, host)
            gcs_port, truth_log_port, truth_ports = ports[0], ports[1], ports[2:]
            truth_arg = ",".join(f"{host}:{p}" for p in truth_ports)
            gcs_addr, truth_log_addr = (host, gcs_port), (host, truth_log_port)
            common = ["--scenario", str(scen_path)]
            if clock != "lockstep":
                common += ["--clock", clock, "--speedup", repr(float(speedup))]
            placed = ["--host", host]  # the fusion center's bind address
        else:
            gcs_addr = manifest.fusion_center.swarm_addr
            truth_log_addr = manifest.fusion_center.truth_log_addr
            # the manifest's scenario, else the launcher's (a copy of the same text)
            common = ["--manifest", str(manifest.path)]
            if manifest.scenario is None:
                common += ["--scenario", str(scen_path)]
            placed = []
        if key is None:
            common.append("--no-signing")
        if link_faults is not None:
            common += ["--link-faults", link_faults.to_text()]
        env = _child_env(key)
        fc_cmd = ["gcs", *common, *placed, "--scenario-name", scenario.source]
        fc_cmd += ["--T", repr(total_time_s), "--settle", repr(settle_s)]
        if manifest is None:
            fc_cmd += ["--port", str(gcs_port), "--truth-log-port", str(truth_log_port)]
        if on_overrun is not None:
            fc_cmd += ["--on-overrun", on_overrun]
        if overrun_steps is not None:
            fc_cmd += ["--overrun-steps", str(overrun_steps)]
        fc_cmd += ["--result", str(result_path), "--summary", str(summary_path), "--quiet"]
        if on_steps is not None:
            fc_cmd += ["--progress", str(progress_path)]
        if loss_timeout_s is not None and manifest is None:
            fc_cmd += ["--step-timeout", repr(loss_timeout_s)]
        if log_path is not None:
            fc_cmd += ["--log", str(log_path)]
        fc_cmd += list(fc_args)
        procs: list[tuple[str, subprocess.Popen | ForkedChild]] = []
        board: Path | None = None
        lifeline: Lifeline | None = None
        finished = False
        try:
            if clock == "lockstep" and not away:
                # every process on this host: the truth channel through shared memory
                board = create_board_file(n)
                fc_cmd += ["--truth-board", str(board)]
            # the launcher's SIGKILL leaves these to the first child that sees its lifeline end
            lifeline = Lifeline(remove=[tmpdir] + ([] if board is None else [board]))
            fc = start_child(fc_cmd, env, fork=False, lifeline=lifeline)
            procs.append(("fusion center", fc))
            for i in here:
                cmd = ["vehicle", "--sysid", str(i), *common]
                # the lifeline ends a vehicle with its launcher: no timer of its own
                cmd += ["--exit-after", "0"]
                if manifest is None:
                    cmd += ["--gcs", f"{host}:{gcs_port}", "--truth-peers", truth_arg]
                    cmd += ["--truth-log", f"{host}:{truth_log_port}"]
                if board is not None:
                    cmd += ["--truth-board", str(board)]
                if loss_timeout_s is not None and manifest is None:
                    # half the fusion center's: a follower that waited for a dead neighbour
                    # still answers before the fusion center would give up on it too
                    cmd += ["--truth-timeout", repr(loss_timeout_s / 2)]
                # lockstep: a vehicle waits for its peers; only a long silence means the
                # fusion center is gone (then the vehicle holds position). Real time: the
                # vehicle's own default, 2 s of sim time, unless given.
                if setpoint_timeout_s is not None or (clock == "lockstep" and manifest is None):
                    hold_s = LOCKSTEP_SETPOINT_TIMEOUT_S
                    hold_s = hold_s if setpoint_timeout_s is None else setpoint_timeout_s
                    cmd += ["--setpoint-timeout", repr(hold_s)]
                # real time: vehicles are the physics clock, they must not be starved, nor
                # start on a copy of the launcher's memory (its first writes fault page by
                # page while the clock runs): fresh interpreters, as before the fork
                lockstep = clock == "lockstep"
                child = start_child(cmd, env, nice=lockstep, fork=lockstep, lifeline=lifeline)
                procs.append((f"vehicle {i}", child))
            say(
                f"started the fusion center and {len(here)} vehicles "
                f"(pids {[p.pid for _, p in procs]})"
            )
            if away:
                say(f"waiting for vehicles {manifest.describe(away)} to connect")
            if on_started is not None:
                on_started({"fusion_center": gcs_addr, "truth_log": truth_log_addr})
            t0 = time.monotonic()
            seen = ""
            while True:
                if on_steps is not None:
                    seen = _report_steps(progress_path, seen, on_steps)
                rc = fc.poll()
                if rc is not None:
                    # safe, unsafe, or safe with a vehicle lost; anything else is a failure
                    done = (EXIT_SAFE, EXIT_UNSAFE, EXIT_LOST)
                    if rc == EXIT_STOPPED and _stopped_by_overrun(summary_path):
                        break  # a real-time run stopped where it fell behind: a result
                    if rc not in done or not summary_path.exists():
                        raise LaunchError(f"the fusion center exited with status {rc}")
                    break
                for name, p in procs[1:]:
                    rc_v = p.poll()
                    if name in planned_deaths:  # a [[faults]] vehicle_loss: the plan
                        continue
                    if rc_v is not None and rc_v != EXIT_DIVERGED and not keep_going:
                        raise LaunchError(
                            f"{name} (pid {p.pid}) died early with status {rc_v}; "
                            "the run was stopped"
                        )
                if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                    raise LaunchError(f"the SITL run did not finish within {timeout_s:g} s")
                time.sleep(0.1)
            wall = time.monotonic() - t0
            finished = True
        finally:
            with _signals_deferred(replay=finished):  # a 2nd Ctrl-C must not cut it short
                _teardown(procs)
                if lifeline is not None:
                    lifeline.close()  # after the teardown: no child may see it end before
                if board is not None:
                    board.unlink(missing_ok=True)
        summary = json.loads(summary_path.read_text())
        arrays = np.load(result_path)
        return SitlOutcome(
            summary=summary,
            estimates=arrays["estimates"],
            setpoints=arrays["setpoints"],
            truth=arrays["truth"],
            wall_time_s=wall,
        )


def run_vehicles_here(
    manifest: Manifest,
    *,
    key: SigningKey | None,
    scenario_path: str | None = None,
    link_faults: FaultSpec | None = None,
    progress: Callable[[str], None] | None = None,
    poll_s: float = 0.2,
) -> int:
    """`mqs run --manifest M` on a host without the fusion center: start the vehicles the
    manifest places on this host, each ending after the manifest's ``exit_after_s`` without a
    frame from its fusion center (the run is over, or the fusion center is gone), and
    supervise them until all have ended. Ctrl-C or SIGTERM tears them down; if this process
    is killed, their lifelines end them. The status: 0 if every vehicle ended on its own
    (done, or diverged and reported), else 4 with one line naming the vehicles that failed."""
    local = manifest.local_hosts()
    here = [i for i, v in manifest.vehicles.items() if v.host in local]
    if not here:
        hosts = ", ".join(f"{h} ({a})" for h, a in sorted(manifest.hosts.items()))
        raise LaunchError(
            f"no process of {manifest.path} runs on this host: none of its hosts' addresses is "
            f"an address of this machine ({hosts})"
        )
    say = progress or (lambda _msg: None)
    common = ["--manifest", str(manifest.path)]
    if scenario_path is not None:
        common += ["--scenario", scenario_path]
    if key is None:
        common.append("--no-signing")
    if link_faults is not None:
        common += ["--link-faults", link_faults.to_text()]
    lockstep = manifest.clock == "lockstep"
    if lockstep:
        _precompile()  # forked vehicles start with their kernels loaded
    env = _child_env(key)
    procs: list[tuple[str, subprocess.Popen | ForkedChild]] = []
    lifeline = Lifeline(remove=[])
    finished = False
    try:
        for i in here:
            cmd = ["vehicle", "--sysid", str(i), *common]
            child = start_child(cmd, env, nice=lockstep, fork=lockstep, lifeline=lifeline)
            procs.append((f"vehicle {i}", child))
        say(
            f"started vehicles {manifest.describe(here)} (pids {[p.pid for _, p in procs]}); "
            f"the fusion center is at {manifest.fusion_center.address}:"
            f"{manifest.fusion_center.port}"
        )
        while any(p.poll() is None for _, p in procs):
            time.sleep(poll_s)
        finished = True
    finally:
        with _signals_deferred(replay=finished):
            _teardown(procs)
            lifeline.close()
    failed = [
        f"{name} (pid {p.pid}) ended with status {p.returncode}"
        for name, p in procs
        if p.returncode not in (0, EXIT_DIVERGED)
    ]
    if failed:
        raise LaunchError("; ".join(failed))
    return EXIT_SAFE


def _stopped_by_overrun(summary_path: Path) -> bool:
    """Whether the fusion center's summary says it stopped on falling behind its clock."""
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, ValueError):
        return False
    return (summary.get("overrun") or {}).get("stopped_at_step") is not None


def _report_steps(path: Path, seen: str, on_steps: Callable[[int, int], None]) -> str:
    """``on_steps(done, total)`` if the fusion center's progress file changed since ``seen``
    (its last text); the text read."""
    try:
        text = path.read_text()
    except OSError:  # not written yet
        return seen
    if text != seen:
        done, total = (int(v) for v in text.split())
        on_steps(done, total)
    return text


@contextmanager
def _signals_deferred(*, replay: bool) -> Iterator[None]:
    """SIGINT and SIGTERM noted, not acted on, inside the block (the teardown, which ends
    every child and removes the run's files, must not stop half-way); with ``replay`` (no
    exception on its way out already) the first one noted is raised again after it."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers belong to the main thread
        return
    noted: list[int] = []
    stops = (signal.SIGINT, signal.SIGTERM)
    old = {sig: signal.signal(sig, lambda signum, _frame: noted.append(signum)) for sig in stops}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
        if noted and replay:
            signal.raise_signal(noted[0])


def _teardown(
    procs: list[tuple[str, subprocess.Popen | ForkedChild]], grace_s: float = 3.0
) -> None:
    """SIGTERM every child still running, then SIGKILL what is left: no orphans."""
    for _, p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for _, p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5.0)
