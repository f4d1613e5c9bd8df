"""No orphan, ever: every process `mqs run` starts ends with it, by whatever signal it ends
(SIGKILL included), and the run's temporary folder and truth board go too. Also the lifeline
module alone (`gcs.sitl.lifeline`), and a hand-started vehicle's `--exit-after`."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil
import pytest

from gcs.sitl.launcher import free_udp_ports
from gcs.sitl.lifeline import EXIT_ORPHANED, FD_ENV_VAR, REMOVE_ENV_VAR

MQS = [sys.executable, "-m", "gcs"]
N_CHILDREN = 9  # the default scenario: a fusion center and 8 vehicles
STARTED = re.compile(r"started the fusion center and \d+ vehicles \(pids \[([\d, ]+)\]\)")


def _gone(procs: list[psutil.Process]) -> list[psutil.Process]:
    """Those of ``procs`` still alive (a zombie waiting for its reaper counts as gone; a reused
    pid is told apart by its start time, which psutil checks)."""
    alive = []
    for p in procs:
        try:
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                alive.append(p)
        except psutil.NoSuchProcess:
            continue
    return alive


def _wait_gone(procs: list[psutil.Process], timeout_s: float) -> list[psutil.Process]:
    deadline = time.monotonic() + timeout_s
    while (alive := _gone(procs)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return alive


def _kill_all(procs: list[psutil.Process]) -> None:
    for p in _gone(procs):
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass


@dataclass
class Run:
    """A real `mqs run` in its own session, its output in files, its children found."""

    launcher: subprocess.Popen
    err_path: Path
    children: list[psutil.Process] = field(default_factory=list)
    tmp_dir: Path | None = None
    board: Path | None = None
    known: dict[int, psutil.Process] = field(default_factory=dict)

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def everyone(self) -> list[psutil.Process]:
        """The children and anything they started (the log writer, its resource tracker), as
        far as seen at this or any earlier call."""
        for c in self.children:
            self.known.setdefault(c.pid, c)
            try:
                for g in c.children(recursive=True):
                    self.known.setdefault(g.pid, g)
            except psutil.NoSuchProcess:
                pass
        return list(self.known.values())


@pytest.fixture
def sitl_run(tmp_path):
    """Start `mqs run --T 300` (its temporary folder under tmp_path), wait for "started";
    afterwards kill whatever it left and remove its board, whatever happened."""
    runs: list[Run] = []
    seen: list[psutil.Process] = []

    def start(*extra: str) -> Run:
        env = {**os.environ, "TMPDIR": str(tmp_path), "PYTHONUNBUFFERED": "1"}
        err_path = tmp_path / "stderr.txt"
        with open(tmp_path / "stdout.txt", "wb") as out, open(err_path, "wb") as err:
            launcher = subprocess.Popen(
                [*MQS, "run", "--T", "300", *extra],
                stdout=out,
                stderr=err,
                env=env,
                start_new_session=True,  # its own process group: a Ctrl-C of its own
            )
        run = Run(launcher, err_path)
        runs.append(run)
        deadline = time.monotonic() + 240  # the first run compiles kernels on a busy machine
        while not (m := STARTED.search(run.stderr())):
            assert launcher.poll() is None, f"mqs run exited early: {run.stderr()}"
            assert time.monotonic() < deadline, f"never started: {run.stderr()}"
            time.sleep(0.2)
        for pid in (int(p) for p in m.group(1).split(",")):
            try:
                run.children.append(psutil.Process(pid))
            except psutil.NoSuchProcess:
                pass
        seen.extend(run.children)
        assert len(run.children) == N_CHILDREN, run.stderr()
        fc_cmd = run.children[0].cmdline()
        assert fc_cmd[2:4] == ["gcs", "gcs"], fc_cmd  # python -m gcs gcs: the fusion center
        run.tmp_dir = Path(fc_cmd[fc_cmd.index("--scenario") + 1]).parent
        assert run.tmp_dir.name.startswith("mqs-sitl-") and run.tmp_dir.is_dir()
        if "--truth-board" in fc_cmd:  # lockstep only
            run.board = Path(fc_cmd[fc_cmd.index("--truth-board") + 1])
            assert run.board.name.startswith("mqs-truth-") and run.board.exists()
        seen.extend(run.everyone())
        return run

    try:
        yield start
    finally:
        for run in runs:
            seen.extend(run.everyone())
            if run.launcher.poll() is None:
                run.launcher.kill()
            run.launcher.wait(timeout=30)
        _kill_all(seen)
        _wait_gone(seen, 10)
        for run in runs:
            if run.board is not None:
                run.board.unlink(missing_ok=True)


def _assert_nothing_left(run: Run, timeout_s: float = 10.0) -> None:
    everyone = run.everyone()
    alive = _wait_gone(everyone, timeout_s)
    assert not alive, f"left running: {[(p.pid, p.cmdline()[2:5]) for p in alive]}"
    files = [run.tmp_dir] + ([] if run.board is None else [run.board])
    deadline = time.monotonic() + timeout_s
    while any(f.exists() for f in files) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [f for f in files if f.exists()], "left behind"


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize(
    "clock",
    [
        ("--clock", "lockstep"),  # vehicles forked from the launcher, a truth board
        ("--clock", "realtime", "--speedup", "1"),  # vehicles in fresh interpreters
    ],
    ids=["lockstep", "realtime"],
)
def test_sigkill_of_the_launcher_ends_every_child_and_removes_the_run_files(sitl_run, clock):
    run = sitl_run("--no-log", *clock)
    time.sleep(1.0)  # children importing, or flying: either way they must go
    run.launcher.kill()
    assert run.launcher.wait(timeout=30) == -signal.SIGKILL
    _assert_nothing_left(run)  # by their lifelines; the first to see it removes the files


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_sigterm_to_the_launcher_tears_down_and_exits_143(sitl_run, tmp_path):
    out = tmp_path / "logs"
    run = sitl_run("--out", str(out))
    deadline = time.monotonic() + 180
    while not [p for p in out.glob("*.mcap") if p.stat().st_size > 0]:  # its writer is up
        assert time.monotonic() < deadline and run.launcher.poll() is None, run.stderr()
        time.sleep(0.2)
    run.everyone()  # the log writer the fusion center started meanwhile
    run.launcher.send_signal(signal.SIGTERM)
    assert run.launcher.wait(timeout=60) == 143, run.stderr()
    _assert_nothing_left(run)
    err = run.stderr()
    assert "Traceback" not in err, err
    assert "mqs run: terminated (SIGTERM)" in err, err
    # the fusion center's log was closed, readable, as aborted
    logs = list(out.glob("*.mcap"))
    assert len(logs) == 1, logs
    shown = subprocess.run(
        [*MQS, "inspect", str(logs[0])], capture_output=True, text=True, timeout=120
    )
    assert shown.returncode == 0, shown.stderr
    assert "aborted" in shown.stdout, shown.stdout


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_ctrl_c_to_the_process_group_exits_130_without_a_traceback(sitl_run):
    run = sitl_run("--no-log")
    # at once: the fusion center may still be importing (it ignores SIGINT, and the launcher
    # tears it down), the vehicles not yet flying
    os.killpg(run.launcher.pid, signal.SIGINT)
    assert run.launcher.wait(timeout=60) == 130, run.stderr()
    _assert_nothing_left(run)
    err = run.stderr()
    assert "Traceback" not in err, err
    assert "mqs run: interrupted" in err, err


# --- the lifeline module alone ------------------------------------------------------------

_CHILD = """
import signal, sys, time
from gcs.sitl.lifeline import watch_from_env
if sys.argv[1] == "stops":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(7))  # its normal stop path
else:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # deaf: the grace's os._exit ends it
assert watch_from_env() is not None
print("watching", flush=True)
time.sleep(120)
"""


def _watching_child(how: str, read_fd: int, remove: list[Path]) -> subprocess.Popen:
    env = {**os.environ, FD_ENV_VAR: str(read_fd)}
    env[REMOVE_ENV_VAR] = os.pathsep.join(map(str, remove))
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, how],
        env=env,
        pass_fds=(read_fd,),
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout.readline() == "watching\n"
    return child


@pytest.mark.timeout(60)
@pytest.mark.parametrize("how, status", [("stops", 7), ("deaf", EXIT_ORPHANED)])
def test_a_child_ends_when_the_write_end_closes(tmp_path, how, status):
    run_dir = tmp_path / "mqs-sitl-test"
    run_dir.mkdir()
    (run_dir / "result.npz").write_bytes(b"x")
    other = tmp_path / "not-ours"  # not an mqs- name: never removed
    other.write_text("keep")
    r, w = os.pipe()
    child = None
    try:
        child = _watching_child(how, r, [run_dir, other])
        time.sleep(0.3)
        assert child.poll() is None  # the launcher is alive: the child too
        os.close(w)
        w = -1
        assert child.wait(timeout=20) == status
        assert not run_dir.exists() and other.read_text() == "keep"
    finally:
        for fd in (r, w):
            if fd >= 0:
                os.close(fd)
        if child is not None and child.poll() is None:
            child.kill()
            child.wait(timeout=10)
        if child is not None:
            child.stdout.close()


# --- a vehicle started by hand -------------------------------------------------------------


@pytest.mark.timeout(120)
def test_a_hand_started_vehicle_exits_after_its_fusion_center_stays_silent():
    ports = free_udp_ports(9)
    cmd = [*MQS, "vehicle", "--sysid", "1", "--no-signing", "--gcs", f"127.0.0.1:{ports[0]}"]
    cmd += ["--truth-ports", ",".join(map(str, ports[1:])), "--exit-after", "2"]
    env = {k: v for k, v in os.environ.items() if k not in (FD_ENV_VAR, REMOVE_ENV_VAR)}
    vehicle = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    try:
        _, err = vehicle.communicate(timeout=90)
    finally:
        if vehicle.poll() is None:
            vehicle.kill()
            vehicle.communicate(timeout=10)
    assert vehicle.returncode == 0, err
    lines = [ln for ln in err.splitlines() if "--exit-after" in ln]
    assert lines == ["vehicle 1: nothing from the fusion center for 2 s (--exit-after), exiting"]
    assert "Traceback" not in err
