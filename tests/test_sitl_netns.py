"""The SITL spread over three hosts: real Linux network namespaces "ground" (the fusion
center), "hostA" (the leaders) and "hostB" (the followers) on one bridge, placed by a swarm
manifest, each host started as a user would (`mqs gcs --manifest`, `mqs run --manifest`).

Made and removed by each test (tests/netns_hosts.py); skipped, with the reason, where network
namespaces cannot be made (not root, no iproute2) or nftables is missing."""

from __future__ import annotations

import os
import subprocess
import time

import numpy as np
import pytest
from engine_scenarios import edited_default
from netns_hosts import Hosts, has_netem, leftover_namespaces, read_json

from gcs.engine import run_mission
from gcs.planning.plan import plan_for_time, plan_path
from gcs.scenario import load_scenario
from gcs.sitl.manifest import write_manifest
from mavwire.codec import to_wire_precision
from mavwire.signing import SigningKey

pytestmark = pytest.mark.slow
needs_netns = pytest.mark.requires("iproute2")
FC_PORT, TRUTH_LOG_PORT = 14560, 14561
# every datagram of the lockstep's step traffic is longer than this (UDP length, bytes): a
# measurement with its acknowledgement (>= 128 signed), a step's answer (>= 400); the
# start-up heartbeats (42), bare ticks (47) and acknowledgements (<= 45) are shorter
STEP_DATAGRAM_UDP_LEN = 100


class _Collect:
    def __init__(self) -> None:
        self.est, self.ref, self.truth = [], [], []

    def on_step(self, data) -> None:
        self.est.append(data.fusion.estimate)
        self.ref.append(data.fusion.ref)
        self.truth.append(data.truth)


@pytest.fixture
def hosts():
    with Hosts(["ground", "hostA", "hostB"]) as h:
        yield h
    assert leftover_namespaces() == []


def _setup(hosts: Hosts, tmp_path, **settings):
    scen = tmp_path / "short.toml"
    scen.write_text(edited_default())
    key = tmp_path / "key"
    SigningKey.generate().write(key)
    manifest = write_manifest(
        tmp_path / "swarm.toml",
        hosts.addr,
        ("ground", FC_PORT, TRUTH_LOG_PORT),
        [("hostA", [1, 2, 3], 15001), ("hostB", [4, 5, 6, 7, 8], 15004)],
        scenario="short.toml",
        **settings,
    )
    return scen, key, manifest


def _fly(hosts: Hosts, tmp_path, T: float, during=None, wait_s: float = 400, **settings):
    """The fusion center on ground (`mqs gcs --manifest`), each vehicle host's `mqs run
    --manifest`; ``during(progress_file)`` while it flies. The fusion center's status, its
    summary and arrays, and the vehicle hosts' processes (still running or not)."""
    scen, key, manifest = _setup(hosts, tmp_path, **settings)
    res, summ, prog = tmp_path / "r.npz", tmp_path / "s.json", tmp_path / "progress"
    common = ["--manifest", str(manifest), "--key-file", str(key)]
    err = open(tmp_path / "ground.err", "w")  # noqa: SIM115 (closed below)
    try:
        fc = hosts.start("ground", ["gcs", *common, "--T", repr(T), "--result", str(res),
                                    "--summary", str(summ), "--progress", str(prog),
                                    "--quiet"], stderr=err)  # fmt: skip
        veh = {
            role: hosts.start(role, ["run", *common], stderr=open(tmp_path / f"{role}.err", "w"))
            for role in ("hostA", "hostB")
        }
        deadline = time.monotonic() + wait_s
        if during is not None:
            during(prog, fc)
        while fc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert fc.poll() is not None, f"the fusion center did not finish within {wait_s} s"
    finally:
        err.close()
    errors = (tmp_path / "ground.err").read_text()
    assert "Traceback" not in errors, errors
    out = None
    if res.exists():
        arrays = np.load(res)
        out = {k: arrays[k] for k in ("estimates", "setpoints", "truth")}
    return fc.returncode, (read_json(summ) if summ.exists() else None), out, veh, scen


def _vehicle_errors(tmp_path) -> str:
    return "".join((tmp_path / f"{r}.err").read_text() for r in ("hostA", "hostB"))


@needs_netns
@pytest.mark.timeout(420)
def test_lockstep_across_namespaces_equals_the_in_process_engine(hosts, tmp_path):
    T = 8.0
    status, summary, out, veh, scen = _fly(hosts, tmp_path, T, exit_after_s=20.0)
    assert status == 0, (tmp_path / "ground.err").read_text()
    sc = load_scenario(scen)
    traj = plan_for_time(plan_path(sc), sc, T).trajectory
    seen = _Collect()
    run_mission(sc, traj, observers=[seen])
    est, ref, truth = np.array(seen.est), np.array(seen.ref), np.array(seen.truth)
    assert out["estimates"].shape == est.shape
    assert np.abs(out["estimates"] - est).max() <= 1e-9 * np.abs(est).max()
    assert np.abs(out["setpoints"] - ref).max() <= 1e-9 * np.abs(ref).max()
    assert np.array_equal(out["truth"], to_wire_precision(truth))
    links = summary["links"]
    # each vehicle was heard from its own host's address: the run did cross the bridge
    assert {links[str(i)]["address"].split(":")[0] for i in (1, 2, 3)} == {hosts.addr["hostA"]}
    assert {links[str(i)]["address"].split(":")[0] for i in range(4, 9)} == {hosts.addr["hostB"]}
    # the vehicle hosts end on their own once the fusion center has been silent for the
    # manifest's exit_after_s
    for role, p in veh.items():
        assert p.wait(timeout=60) == 0, (role, _vehicle_errors(tmp_path))
    assert "Traceback" not in _vehicle_errors(tmp_path)


@needs_netns
@pytest.mark.requires("nftables")
@pytest.mark.timeout(600)
def test_one_percent_kernel_loss_matches_the_retransmits_and_incomplete_steps(hosts, tmp_path):
    """1 % of the radio links' step datagrams dropped by the kernel (nftables on each
    receiving namespace's input hook, its own counters per sending host): the run completes
    every step, and a lost measurement stays lost (its rows masked). A leader waits for no
    one, so its lost datagrams are exactly its retransmissions: one per lost answer or
    measurement, and one incomplete step per lost measurement. A follower waits for its
    in-neighbours' truth before it answers, so one of its in-neighbours' lost ticks may
    (in a cycle of followers) bring it its own tick again, answered twice: its incomplete
    steps still match exactly, its retransmissions at least."""
    # delay and jitter would come from netem where the kernel has it; this test's loss is
    # the kernel's own either way (nftables), and it says which
    print(
        "netem:",
        "present, not used here"
        if has_netem(hosts.ns["ground"])
        else 'absent on this kernel ("Specified qdisc kind is unknown"): delay part skipped',
    )
    big = f"udp length > {STEP_DATAGRAM_UDP_LEN}"
    for role in ("hostA", "hostB"):  # uplinks, counted per sending host; downlinks
        hosts.drop("ground", f"ip saddr {hosts.addr[role]} udp dport {FC_PORT} {big}", 1, role)
        hosts.drop(role, f"udp sport {FC_PORT} {big}", 1, "down")
    T = 8.0
    status, summary, _out, veh, _ = _fly(hosts, tmp_path, T, retransmit_s=0.5)
    assert status in (0, 1), (tmp_path / "ground.err").read_text()
    run, links = summary["run"], summary["links"]
    assert run["steps_run"] == run["n_steps"] and run["lost"] == []
    groups = {"hostA": (1, 2, 3), "hostB": (4, 5, 6, 7, 8)}
    for role, ids in groups.items():
        up, down = hosts.dropped("ground", role), hosts.dropped(role, "down")
        retransmits = sum(links[str(i)]["retransmits"] for i in ids)
        incomplete = sum(links[str(i)]["measurements"]["steps_incomplete"] for i in ids)
        print(f"{role}: kernel drops {up} up, {down} down; {retransmits} retransmits, "
              f"{incomplete} incomplete steps")  # fmt: skip
        # a measurement lost answering the last tick is never gathered (the run is over)
        last = up - incomplete
        assert 0 <= last <= len(ids), (role, up, down, retransmits, incomplete)
        if role == "hostA":
            assert retransmits == down + up - last, (role, up, down, retransmits, incomplete)
        else:
            assert retransmits >= down + up - last, (role, up, down, retransmits, incomplete)
    for p in veh.values():
        assert p.poll() is None  # still flying (waiting), no crash
    assert "Traceback" not in _vehicle_errors(tmp_path)


@needs_netns
@pytest.mark.timeout(600)
def test_a_host_cut_off_longer_than_the_loss_timeout_is_lost_then_rejoins(hosts, tmp_path):
    """hostB's link down for over 6 s against the 5 s loss timeout, mid-run, then up: its
    followers are reported lost, then taken back, and no process crashes."""
    cut = {}

    def steps_done(progress) -> int:
        try:
            return int(progress.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return 0

    def cut_host_b(progress, fc) -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and fc.poll() is None and steps_done(progress) < 200:
            time.sleep(0.1)
        assert fc.poll() is None, "the run ended before the cut"
        at_cut = steps_done(progress)
        hosts.link("hostB", up=False)
        cut["at"] = time.monotonic()
        try:
            # down for at least 6 s, longer than the 5 s loss timeout, and until the fusion
            # center has declared hostB lost: it then flies on with hostA alone, and fast, so a
            # fixed 8 s cut could outlast the whole run on a quick machine
            while fc.poll() is None and time.monotonic() < cut["at"] + 60:
                if time.monotonic() - cut["at"] >= 6.0 and steps_done(progress) >= at_cut + 300:
                    break
                time.sleep(0.05)
        finally:
            hosts.link("hostB", up=True)
            cut["back_while_flying"] = fc.poll() is None
            cut["down_s"] = time.monotonic() - cut["at"]

    status, summary, _out, veh, _ = _fly(hosts, tmp_path, 100.0, during=cut_host_b,
                                         loss_timeout_s=5.0, exit_after_s=60.0)  # fmt: skip
    assert cut["back_while_flying"], "the run ended before hostB's link came back"
    assert cut["down_s"] > 5.0  # longer than the loss timeout
    assert status in (0, 1, 3), (tmp_path / "ground.err").read_text()
    run = summary["run"]
    assert run["steps_run"] == run["n_steps"]
    followers = set(range(4, 9))
    assert set(run["lost"]) == followers, run["lost"]
    kinds = {}
    for c in run["changes"]:
        kinds.setdefault(c["agent_id"], []).append(c["kind"])
    for i in followers:
        assert kinds.get(i, [])[:2] == ["lost", "rejoined"], (i, run["changes"])
    assert all(kinds.get(i) is None for i in (1, 2, 3)), run["changes"]
    for role, p in veh.items():
        assert p.poll() is None, (role, _vehicle_errors(tmp_path))  # none crashed
    assert "Traceback" not in _vehicle_errors(tmp_path)


@needs_netns
@pytest.mark.timeout(120)
def test_a_host_that_never_starts_is_named(hosts, tmp_path):
    """`mqs run --manifest` on ground with hostB never started: one line naming its agents
    and its host, status 4."""
    _scen, key, manifest = _setup(hosts, tmp_path, connect_timeout_s=5.0)
    common = ["--manifest", str(manifest), "--key-file", str(key)]
    a = hosts.start("hostA", ["run", *common], stderr=subprocess.DEVNULL)
    fc = hosts.start("ground", ["run", *common, "--T", "2", "--no-log"],
                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    out, err = fc.communicate(timeout=100)
    assert fc.returncode == 4, (out, err)
    assert f"4-8 on hostB ({hosts.addr['hostB']}) never connected" in err, err
    assert "Traceback" not in err
    assert a.poll() is None or a.returncode == 0
    assert os.path.exists(manifest)
