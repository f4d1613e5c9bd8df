"""Link faults, a vehicle's death and divergence in the multi-process SITL, on loopback.

Lockstep with faults: the fusion center sends a tick again when it is not acknowledged, a
vehicle answers a repeated tick with a bare acknowledgement and never flies a step twice, and
the filter uses the measurements that arrived (late ones counted, duplicates applied once).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from engine_scenarios import edited_default, short_scenario
from test_sitl import _children_of

from gcs.engine import run_mission
from gcs.planning.plan import plan_for_time, plan_path
from gcs.scenario import parse_scenario
from gcs.sitl.launcher import launch_sitl
from mavwire.faults import FaultSpec
from mavwire.signing import SigningKey

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def _engine(sc, t_s):
    traj = plan_for_time(plan_path(sc), sc, t_s).trajectory
    est: list[np.ndarray] = []

    class Collect:
        def on_step(self, data) -> None:
            est.append(data.fusion.estimate)

    run = run_mission(sc, traj, observers=[Collect()])
    return run, np.array(est)


def test_duplicated_datagrams_are_applied_once_so_the_run_equals_the_engine():
    """Duplicates on every link (unsigned: the fusion center and the vehicles dedupe them
    themselves) change nothing: the same estimates as the in-process engine, bit for bit."""
    sc = short_scenario()
    t_s = 3.0
    run, est = _engine(sc, t_s)
    out = launch_sitl(
        sc, t_s, key=None, timeout_s=240, link_faults=FaultSpec(duplicate=0.3, seed=2)
    )
    assert np.abs(out.estimates - est).max() <= 1e-9 * np.abs(est).max()
    assert out.summary["run"]["feasible"] == run.feasible
    links = out.summary["links"]
    dups = sum(ls["measurements"]["duplicate"] for ls in links.values())
    n_steps = est.shape[0]
    # every vehicle sends one measurement datagram a step: ~30 % of them come twice
    assert 0.2 * 8 * n_steps < dups / np.mean([len(sc.graph.rows_of(i)) for i in range(8)])
    assert all(ls["measurements"]["steps_incomplete"] == 0 for ls in links.values())
    assert out.summary["link_faults"]["downlink_injected"]["duplicated"] > 0.2 * 8 * n_steps


def test_a_lossy_signed_lockstep_run_completes_with_the_loss_it_was_given(tmp_path):
    sc = short_scenario()
    t_s = 4.0
    log = tmp_path / "lossy.mcap"
    spec = FaultSpec(loss=0.2, duplicate=0.05, reorder=0.05, seed=11)
    key = SigningKey.generate()
    out = launch_sitl(sc, t_s, key=key, timeout_s=280, log_path=log, link_faults=spec)
    n_steps = out.estimates.shape[0]
    links = out.summary["links"]
    assert all(ls["lost_at_step"] is None for ls in links.values()), links
    for ls in links.values():
        missing = ls["measurements"]["steps_incomplete"]
        # lost or reordered behind its own bare acknowledgement: 20-25 %, within 5 sigma
        p = 0.2
        assert abs(missing - p * n_steps) <= 5 * np.sqrt(n_steps * p * (1 - p)) + 0.05 * n_steps
        assert ls["retransmits"] > 0
        assert ls["rejected"]["duplicate"] > 0 or ls["measurements"]["late"] >= 0
    # the filter carried on with what arrived: estimates stay bounded
    pos_err = np.linalg.norm(
        out.estimates[:, :, 0, :].transpose(0, 2, 1) - out.truth[:, :, 0, :], axis=2
    )
    assert np.isfinite(pos_err).all() and pos_err.max() < 0.6
    faults = out.summary["link_faults"]
    assert faults["downlink"].startswith("loss=0.2,") and len(faults["uplinks"]) == 8
    assert faults["downlink_injected"]["dropped"] > 0
    # the log says which faults were on, and mqs inspect reads it
    from mcap.reader import make_reader

    with open(log, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    logged = json.loads(next(v["link_faults"] for v in meta.values() if "link_faults" in v))
    assert logged["downlink"] == faults["downlink"]
    from gcs.logbook import topics
    from gcs.logbook.reader import open_log

    with open_log(log) as rd:
        (result,) = [j.obj for j in rd.json(topics.RUN_RESULT)]
    assert result["link_faults"]["downlink_injected"] == faults["downlink_injected"]
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "inspect", str(log), "--json"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report
    # and replay through the same parser and filter gives the logged estimates bit for bit
    from gcs.logbook.replay import replay

    rep = replay(log)
    assert rep.steps_compared == n_steps and rep.max_abs_diff == 0.0


def _short_run(tmp_path, total_time_s: int, *options: str) -> list[str]:
    """`mqs run` of the short test scenario (written into tmp_path) for T = total_time_s."""
    scen = tmp_path / "short.toml"
    scen.write_text(edited_default())
    return [sys.executable, "-m", "gcs.cli", "run", "--scenario", str(scen), "--T",
            str(total_time_s), *options]  # fmt: skip


def _kill_last_child_when(pid_of_parent: int, n: int, flying) -> None:
    """SIGKILL the last started of the n + 1 children of `pid_of_parent` (vehicle n) once
    `flying()`. By start time (ticks of 10 ms), then pid: pid order alone breaks where pids
    wrap at pid_max."""
    deadline = time.monotonic() + 150
    while time.monotonic() < deadline and os.path.exists(f"/proc/{pid_of_parent}"):
        kids = _children_of(pid_of_parent)
        if len(kids) == n + 1 and flying():
            os.kill(_last_started(kids), signal.SIGKILL)
            return
        time.sleep(0.1)


def _log_grew(folder, min_bytes: int):
    """True once a run log in `folder` holds `min_bytes` (the flight is under way)."""
    return lambda: any(p.stat().st_size >= min_bytes for p in folder.glob("*.mcap"))


def _run_killing_vehicle_8(cmd: list[str], flying, timeout_s: float):
    """Run `cmd` (an 8-vehicle `mqs run`), SIGKILL its vehicle 8 once `flying()`; (process,
    stdout, stderr). The run is killed if it outlives `timeout_s`."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killer = threading.Thread(target=_kill_last_child_when, args=(proc.pid, 8, flying), daemon=True)
    killer.start()
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        killer.join(timeout=10)  # never left running into the next test (it forks only alone)
    return proc, stdout, stderr


def test_mqs_run_flies_on_when_a_vehicle_dies_and_says_what_it_did(tmp_path):
    cmd = _short_run(tmp_path, 12, "--json", "--no-signing", "--out", str(tmp_path))
    proc, stdout, stderr = _run_killing_vehicle_8(cmd, _log_grew(tmp_path, 300_000), 280)
    assert proc.returncode == 3, (stderr[-2000:], stdout[-3000:])
    out = json.loads(stdout)
    run = out["run"]
    assert run["lost"] == [8]
    (lost,) = run["changes"]  # declared after loss_timeout_steps without a word from it
    assert lost["kind"] == "lost" and lost["agent_id"] == 8
    sc = parse_scenario(edited_default(), "x")
    silent_from = out["links"]["8"]["lost_at_step"]
    assert lost["step"] == silent_from + sc.membership.loss_timeout_steps - 1
    assert lost["t_s"] == pytest.approx(lost["step"] * run["dt_s"])
    # every follower that measured it measures three of the living instead (re-selected)
    followers = {f + 1 for f, nb in enumerate(sc.graph.in_neighbours) if 7 in nb}
    assert {int(f) for f in lost["reselected"]} == followers and followers
    for old, new in lost["reselected"].values():
        assert 8 in old and 8 not in new and len(new) == 3
    assert lost["unanchored"] == []
    # the lost vehicle is not a violation of its own: its missing truth is left out
    assert run["feasible"] and run["first_violation"] is None
    assert np.isfinite(run["safety"]["max_tracking_error_m"]).all()
    assert run["safety"]["max_tracking_error_m"][7] < sc.safety.delta_m
    # nobody sent anything the link refused: nothing by reason, no address (#23 item 8)
    assert out["rejected"] == {"by_reason": {}, "by_address": {}}
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "inspect", out["log"]],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    time.sleep(0.3)
    assert not _children_of(proc.pid)


def test_real_time_loses_a_killed_vehicle_by_sim_time_and_reselects(tmp_path):
    # real time: the fusion center hears a vehicle by its frames; silent for
    # loss_timeout_steps of sim time, it is lost and its out-neighbours measure others
    cmd = _short_run(tmp_path, 10, "--json", "--no-signing", "--no-log", "--clock", "realtime")
    started = time.monotonic()

    def flying() -> bool:  # a few seconds into the flight (start-up takes a few)
        return time.monotonic() - started > 9.0

    proc, stdout, stderr = _run_killing_vehicle_8(cmd, flying, 200)
    assert proc.returncode in (1, 3), (stderr[-2000:], stdout[-3000:])
    run = json.loads(stdout)["run"]
    assert 8 in run["lost"]
    lost = [c for c in run["changes"] if c["kind"] == "lost" and c["agent_id"] == 8]
    assert lost, run["changes"]
    sc = parse_scenario(edited_default(), "x")
    followers = {f + 1 for f, nb in enumerate(sc.graph.in_neighbours) if 7 in nb}
    assert {int(f) for f in lost[0]["reselected"]} == followers
    assert "in-neighbours now" in stderr  # the followers were told (MQS_NEIGHBOURS)
    time.sleep(0.3)
    assert not _children_of(proc.pid)


def test_real_time_takes_back_a_vehicle_stopped_longer_than_the_timeout(tmp_path):
    # SIGSTOP a follower for 1 s (four times the loss timeout of sim time), then SIGCONT: it
    # is lost, heard again, taken back and answered once its measurement is in
    cmd = _short_run(tmp_path, 12, "--json", "--no-signing", "--no-log", "--clock", "realtime")
    flying_since: list[float] = []

    def vehicle_8(kids: list[int]) -> int | None:
        # two seconds into the flight, however long the processes took to start: the fusion
        # center writes its progress file at its first step
        if not flying_since:
            if _flight_started(kids):
                flying_since.append(time.monotonic())
            return None
        if time.monotonic() - flying_since[0] < 2.0:
            return None
        # real time starts each vehicle as a fresh `mqs vehicle --sysid i` process
        return next(k for k in kids if _sysid_of(k) == 8)

    proc, stdout, stderr = _run_stopping(cmd, vehicle_8, stop_s=1.0, timeout_s=200)
    assert proc.returncode in (0, 1, 3), stderr[-2000:]
    run = json.loads(stdout)["run"]
    kinds = [(c["kind"], c["agent_id"]) for c in run["changes"]]
    assert ("lost", 8) in kinds and ("rejoined", 8) in kinds, kinds
    assert kinds.index(("lost", 8)) < kinds.index(("rejoined", 8))
    assert run["lost"] == [8]  # once, though lost and back
    time.sleep(0.3)
    assert not _children_of(proc.pid)


def _run_stopping(cmd: list[str], pick, stop_s: float, timeout_s: float):
    """Run `cmd` (an 8-vehicle `mqs run`); once `pick(children)` names a child, SIGSTOP it
    for `stop_s`, then SIGCONT. (process, stdout, stderr); the run is killed if it outlives
    `timeout_s`."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def stop_and_go() -> None:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and proc.poll() is None:  # ends with the run
            kids = _children_of(proc.pid)
            victim = pick(kids) if len(kids) == 9 else None
            if victim is not None:
                os.kill(victim, signal.SIGSTOP)
                time.sleep(stop_s)
                os.kill(victim, signal.SIGCONT)
                return
            time.sleep(0.1)

    t = threading.Thread(target=stop_and_go, daemon=True)
    t.start()
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        t.join(timeout=10)  # never left running into the next test (it forks only alone)
    return proc, stdout, stderr


def _last_started(pids: list[int]) -> int:
    """The last started of `pids`, by start time (ticks of 10 ms), then pid (pids wrap)."""
    started = {}
    for k in pids:
        with open(f"/proc/{k}/stat") as fh:
            started[k] = int(fh.read().rsplit(")", 1)[1].split()[19])  # starttime
    return max(pids, key=lambda k: (started[k], k))


def _flight_started(kids: list[int]) -> bool:
    """Whether the fusion center among `kids` has flown its first step (its --progress file,
    which the launcher always asks for, is written then)."""
    for pid in kids:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                args = fh.read().split(b"\x00")
        except FileNotFoundError:  # gone meanwhile
            continue
        if b"gcs" in args and b"--progress" in args:
            return os.path.exists(args[args.index(b"--progress") + 1].decode())
    return False


def _sysid_of(pid: int) -> int | None:
    """The --sysid of an `mqs vehicle` process (None for another)."""
    with open(f"/proc/{pid}/cmdline", "rb") as fh:
        args = fh.read().split(b"\x00")
    return int(args[args.index(b"--sysid") + 1]) if b"--sysid" in args else None


def test_mqs_run_stop_on_loss_stops_the_run(tmp_path):
    cmd = _short_run(tmp_path, 60, "--no-signing", "--no-log", "--stop-on-loss")
    proc, _, stderr = _run_killing_vehicle_8(cmd, lambda: True, 200)
    assert proc.returncode == 4, stderr[-2000:]
    assert "vehicle 8" in stderr and "died early" in stderr


def test_a_real_time_run_that_diverges_ends_as_diverged_not_as_a_crash():
    # real time has no lockstep to stop the swarm at the step that diverged: vehicles and the
    # fusion center each meet values beyond the wire's range (own truth, a neighbour's
    # carried-forward truth, an estimate) and must report them, not exit with a codec error
    sc = short_scenario(extra={"disturbance_accel_sigma_m_s2": "1e3"})
    out = launch_sitl(sc, 3.0, key=None, timeout_s=200, clock="realtime", speedup=1.0)
    run = out.summary["run"]
    assert run["safety"]["violation_counts"].get("diverged", 0) >= 1, run["safety"]
    assert 0 < run["steps_run"] < run["n_steps"] and not run["feasible"]
    reported = [v["diverged_at_step"] for v in out.summary["links"].values()]
    first = min(s for s in reported if s is not None)
    # the run ends where the fusion center was: at the reported step, or before it when the
    # fusion center lagged the free-running vehicles (a loaded machine)
    assert first >= run["steps_run"]
    assert run["first_violation"]["t_s"] == pytest.approx(first * sc.dt_s)


@pytest.mark.parametrize(
    "extra, t_s",
    [
        # the disturbance throws a vehicle's true state beyond the wire: the vehicle reports it
        ({"disturbance_accel_sigma_m_s2": "1e3"}, 3.0),
        # far too short a mission: the fusion center's own setpoint or estimate of a vehicle
        # leaves the wire's range first, while every truth is still tens of metres out
        ({}, 1.0),
    ],
    ids=["truth", "estimate"],
)
def test_a_diverging_run_ends_as_diverged_like_the_engine(extra, t_s):
    sc = short_scenario(extra=extra)
    run, _ = _engine(sc, t_s)
    assert run.first_violation is not None and run.first_violation.condition == "diverged"
    out = launch_sitl(sc, t_s, key=SigningKey.generate(), timeout_s=200)
    got = out.summary["run"]
    want = run.first_violation.to_dict()
    assert np.isnan(got["first_violation"].pop("value")) and np.isnan(want.pop("value"))
    assert got["first_violation"] == want
    assert got["steps_run"] == run.steps_run and not got["feasible"]
    assert got["lost"] == []
    agent = run.first_violation.agent_id
    assert out.summary["links"][str(agent)]["diverged_at_step"] == run.steps_run


def test_lockstep_takes_back_a_vehicle_stopped_longer_than_the_loss_timeout(tmp_path):
    # SIGSTOP vehicle 8 for 3 s (the loss timeout is 1 s wall), then SIGCONT: the fusion
    # center flew on without it, kept ticking it, hears it again and takes it back
    cmd = _short_run(
        tmp_path, 12, "--json", "--no-signing", "--out", str(tmp_path), "--loss-timeout", "1"
    )
    flying = _log_grew(tmp_path, 300_000)

    def vehicle_8(kids: list[int]) -> int | None:
        return _last_started(kids) if flying() else None  # forked: vehicle 8 started last

    proc, stdout, stderr = _run_stopping(cmd, vehicle_8, stop_s=3.0, timeout_s=280)
    assert proc.returncode in (1, 3), stderr[-2000:]
    out = json.loads(stdout)
    run = out["run"]
    kinds = [(c["kind"], c["agent_id"]) for c in run["changes"]]
    assert kinds == [("lost", 8), ("rejoined", 8)], kinds
    assert run["lost"] == [8] and out["links"]["8"]["lost_at_step"] is None
    # the stopped stretch is out of the checks, not a violation of missing truth
    fv = run["first_violation"]
    assert (
        fv is None
        or fv["agent_id"] != 8
        or fv["condition"] != "tracking_error"
        or (fv["t_s"] >= run["changes"][1]["t_s"])
    ), fv
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "replay", out["log"]],
                       capture_output=True, text=True, timeout=200)  # fmt: skip
    assert r.returncode == 0 and "bit for bit" in r.stdout, (r.stdout, r.stderr)
    time.sleep(0.3)
    assert not _children_of(proc.pid)
