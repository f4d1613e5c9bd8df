"""Multi-process SITL on loopback: same numbers as the in-process engine; clean teardown."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from engine_scenarios import short_scenario

from gcs.engine import run_mission
from gcs.planning.plan import plan_for_time, plan_path
from gcs.sitl.launcher import LaunchError, launch_sitl
from mavwire.codec import to_wire_precision
from mavwire.signing import SigningKey

pytestmark = pytest.mark.slow
T_S = 8.0


class Collect:
    def __init__(self) -> None:
        self.est: list[np.ndarray] = []
        self.ref: list[np.ndarray] = []
        self.truth: list[np.ndarray] = []

    def on_step(self, data) -> None:
        self.est.append(data.fusion.estimate)
        self.ref.append(data.fusion.ref)
        self.truth.append(data.truth)


class _LaunchedPids:
    """The launcher's pids as it names them (the fusion center's, then vehicle 1..N's), taken
    from its "started ..." progress line: pid order says nothing, pids wrap at pid_max."""

    def __init__(self) -> None:
        self.pids: list[int] = []

    def __call__(self, line: str) -> None:
        if m := re.search(r"\(pids \[([\d, ]+)\]\)", line):
            self.pids = [int(p) for p in m.group(1).split(",")]


def _children_of(pid: int) -> list[int]:
    """Live (non-zombie) child processes of `pid`, from /proc."""
    kids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            kids.append(int(entry))
    return sorted(kids)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture(scope="module")
def scenario():
    return short_scenario()


@pytest.mark.parametrize("signed", [True, False], ids=["signed", "unsigned"])
def test_lockstep_sitl_equals_the_in_process_engine(scenario, tmp_path, signed):
    if not signed:  # and with the scenario's own tail after T, flown and checked by both
        scenario = short_scenario(settle_s=None)
    before = set(_children_of(os.getpid()))
    traj = plan_for_time(plan_path(scenario), scenario, T_S).trajectory
    seen = Collect()
    run_mission(scenario, traj, observers=[seen])
    log_path = tmp_path / "sitl.mcap"
    key = SigningKey.generate() if signed else None
    out = launch_sitl(scenario, T_S, key=key, timeout_s=120, log_path=log_path)
    est, ref, truth = np.array(seen.est), np.array(seen.ref), np.array(seen.truth)
    assert out.estimates.shape == est.shape
    scale = np.abs(est).max()
    assert np.abs(out.estimates - est).max() <= 1e-9 * scale
    assert np.abs(out.setpoints - ref).max() <= 1e-9 * np.abs(ref).max()
    # truth reaches the evaluation port as float32: equal to the engine's truth so rounded
    assert np.array_equal(out.truth, to_wire_precision(truth))
    assert out.summary["run"]["feasible"]
    tail_steps = round(scenario.safety.settle_s / scenario.dt_s)
    assert est.shape[0] == round(T_S / scenario.dt_s) + 1 + tail_steps
    assert out.summary["run"]["safety"]["tail"]["from_s"] == T_S
    assert all(ls["lost_at_step"] is None for ls in out.summary["links"].values())
    assert set(_children_of(os.getpid())) <= before
    # the fusion center's log replays through the same parser and filter bit for bit
    from gcs.logbook.replay import replay

    rep = replay(log_path)
    assert rep.steps_compared == len(est) and rep.max_abs_diff == 0.0
    # and it draws: the views rebuilt from the SITL log hold its truth and estimates
    from gcs.viz.from_log import inputs_from_log

    series = inputs_from_log(log_path).series
    assert np.array_equal(series.pos_true_m, out.truth[:, :, 0, :])
    assert np.array_equal(series.pos_est_m, out.estimates[:, :, 0, :].transpose(0, 2, 1))
    # and Foxglove's 3D panel draws the same truth, at the log's decoded cadence (#22)
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from gcs.logbook.runlog import decode_stride

    stride = decode_stride(scenario.dt_s)
    with open(log_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        drawn = list(reader.iter_decoded_messages(topics=["/foxglove/poses/true"]))
    assert len(drawn) == len(range(0, len(est), stride))
    for (_s, _c, _m, msg), k in zip(drawn, range(0, len(est), stride), strict=True):
        pos = [[p.position.x, p.position.y, p.position.z] for p in msg.poses]
        assert np.array_equal(pos, out.truth[k, :, 0, :])


def test_a_killed_vehicle_stops_the_run_and_leaves_no_process(scenario):
    launched = _LaunchedPids()

    def kill_a_vehicle() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if len(launched.pids) == scenario.n_agents + 1:
                time.sleep(3.0)  # let the run get going
                os.kill(launched.pids[-1], signal.SIGKILL)
                return
            time.sleep(0.1)

    before = set(_children_of(os.getpid()))
    killer = threading.Thread(target=kill_a_vehicle, daemon=True)
    killer.start()
    with pytest.raises(LaunchError, match="died early"):
        launch_sitl(scenario, 60.0, key=None, timeout_s=120, progress=launched)
    killer.join(timeout=5)
    time.sleep(0.2)
    assert set(_children_of(os.getpid())) <= before


def test_every_vehicle_dead_ends_the_run_in_one_line_with_a_readable_log(scenario, tmp_path):
    """#23 item 3: SIGKILL of every vehicle mid-flight crashed the fusion center (a
    traceback from the codec); it must stop with status 4, one line, and a log that reads."""
    before = set(_children_of(os.getpid()))
    log = tmp_path / "run.mcap"
    launched = _LaunchedPids()

    def kill_every_vehicle() -> None:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            flying = log.exists() and log.stat().st_size > 300_000
            if len(launched.pids) == scenario.n_agents + 1 and flying:
                for pid in launched.pids[1:]:  # every vehicle, not the fusion center
                    os.kill(pid, signal.SIGKILL)
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_every_vehicle, daemon=True)
    killer.start()
    with pytest.raises(LaunchError, match="status 4"):
        launch_sitl(
            scenario, 60.0, key=None, timeout_s=200, keep_going=True, loss_timeout_s=2.0,
            log_path=log, progress=launched,
        )  # fmt: skip
    killer.join(timeout=5)
    from gcs.logbook.reader import open_log

    with open_log(log) as reader:  # closed as the run ended, every record readable
        assert any(t.startswith("/mavlink/in/") for t in reader.topics())
        # the scenario is recorded by its own name, not its temporary copy's (#23 item 11)
        assert reader.metadata()["mqs.run"]["scenario_name"] == scenario.source
    time.sleep(0.2)
    assert set(_children_of(os.getpid())) <= before


def test_interrupting_the_launcher_leaves_no_process(tmp_path):
    script = (
        "import sys; sys.path.insert(0, 'tests')\n"
        "from engine_scenarios import short_scenario\n"
        "from gcs.sitl.launcher import launch_sitl\n"
        "launch_sitl(short_scenario(), 120.0, key=None, timeout_s=120)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(_children_of(proc.pid)) < 9:
            time.sleep(0.2)
        kids = _children_of(proc.pid)
        assert len(kids) == 9
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        time.sleep(0.5)
        alive = [k for k in kids if k in _children_of(proc.pid) or _alive(k)]
        assert not alive, f"children left behind: {alive}"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def test_a_dead_vehicle_is_marked_lost_and_the_others_fly_on(scenario, tmp_path):
    """SIGKILL agent 8 (an in-neighbour of agent 7) mid-run with keep_going: the fusion center
    marks only 8 lost, agent 7 measures its other in-neighbours, the run completes."""
    before = set(_children_of(os.getpid()))
    log = tmp_path / "run.mcap"
    launched = _LaunchedPids()

    def kill_agent_8() -> None:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            # kill mid-flight: once the log holds some steps (start-up takes seconds)
            flying = log.exists() and log.stat().st_size > 300_000
            if len(launched.pids) == scenario.n_agents + 1 and flying:
                os.kill(launched.pids[8], signal.SIGKILL)
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_agent_8, daemon=True)
    killer.start()
    out = launch_sitl(
        scenario,
        30.0,
        key=None,
        timeout_s=200,
        keep_going=True,
        loss_timeout_s=3.0,
        log_path=log,
        progress=launched,
    )
    killer.join(timeout=5)
    links = out.summary["links"]
    lost = {int(i): ls["lost_at_step"] for i, ls in links.items() if ls["lost_at_step"] is not None}
    assert list(lost) == [8], links
    assert 0 < lost[8] < out.estimates.shape[0]
    # after the loss the others are still estimated from what arrives (no NaN, bounded error)
    k = lost[8] + 50
    est = out.estimates[k, :, 0, :7].T  # positions of agents 1..7
    truth = out.truth[k, :7, 0, :]
    assert np.isfinite(est).all()
    assert np.linalg.norm(est - truth, axis=1).max() < 1.0
    time.sleep(0.2)
    assert set(_children_of(os.getpid())) <= before


def _free_udp_ports(n: int) -> list[int]:
    import socket

    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _fly_by_hand(tmp_path, *, truth_log_for: set[int]) -> tuple[int, str, str, dict]:
    """`mqs gcs` (not --quiet) and one `mqs vehicle` per agent on ports of our choosing, as the
    README's by-hand SITL; vehicles in `truth_log_for` report truth to the evaluation port.
    Returns the gcs's status, stdout, stderr and summary."""
    import json

    from engine_scenarios import edited_default

    path = tmp_path / "short.toml"
    path.write_text(edited_default())
    mqs = [sys.executable, "-m", "gcs.cli"]
    gcs_port, truth_log_port, *truth = _free_udp_ports(10)
    summary = tmp_path / "summary.json"
    fc = subprocess.Popen(
        [*mqs, "gcs", "--scenario", str(path), "--T", str(T_S), "--no-signing"]
        + ["--port", str(gcs_port), "--truth-log-port", str(truth_log_port)]
        + ["--summary", str(summary)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    vehicles = []
    try:
        first = fc.stdout.readline()
        expected = (
            f"fusion center listening on 127.0.0.1:{gcs_port}; evaluation truth on "
            f"127.0.0.1:{truth_log_port} (mqs vehicle --truth-log)\n"
        )
        assert first == expected, first + fc.stderr.read() if fc.poll() is not None else first
        ports = ",".join(map(str, truth))
        for i in range(1, 9):
            cmd = [*mqs, "vehicle", "--sysid", str(i), "--truth-ports", ports]
            cmd += ["--gcs", f"127.0.0.1:{gcs_port}", "--no-signing", "--scenario", str(path)]
            if i in truth_log_for:
                cmd += ["--truth-log", f"127.0.0.1:{truth_log_port}"]
            vehicles.append(
                subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            )
        out, err = fc.communicate(timeout=200)
        for v in vehicles:  # a vehicle outlives its fusion center (it holds position) until
            v.terminate()  # it is told to stop, as `mqs run` does with SIGTERM
        for v in vehicles:
            v.wait(timeout=30)
            assert "Traceback" not in v.stderr.read()
        return fc.returncode, first + out, err, json.loads(summary.read_text())
    finally:
        for p in [fc, *vehicles]:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)


@pytest.mark.timeout(240)
def test_gcs_and_vehicles_started_by_hand_fly_and_say_where_they_listen(tmp_path):
    """`mqs gcs` crashed on its first line (UdpEndpoint had no `port`) before anything flew."""
    code, out, err, summary = _fly_by_hand(tmp_path, truth_log_for=set(range(1, 9)))
    assert code == 0 and "safe: yes" in out and "Traceback" not in err, (out, err)
    run = summary["run"]
    assert run["feasible"] and run["steps_run"] == run["n_steps"]
    assert summary["truth_missing"] == []


@pytest.mark.timeout(240)
def test_a_vehicle_without_truth_log_is_not_judged_unsafe(tmp_path):
    """A vehicle started without --truth-log: the gcs has no truth for it, so its safety is
    unknown. It said `safe: NO` (tracking error inf at t = 0); now one line naming the agent
    and the port, status 4 (the SITL could not finish its evaluation), no verdict."""
    code, out, err, summary = _fly_by_hand(tmp_path, truth_log_for=set(range(1, 8)))
    assert code == 4, (code, out, err)
    assert "safe:" not in out and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("mqs gcs:")]
    assert len(lines) == 1 and "agents [8]" in lines[0] and "--truth-log 127.0.0.1:" in lines[0]
    assert summary["truth_missing"] == [8]
