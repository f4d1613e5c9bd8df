"""The Python API (`gcs.swarm.Swarm`, through the `mqs_swarm` pytest fixture): a SITL flight
equals the in-process one, and hostile frames injected while it flies change nothing."""

from __future__ import annotations

import base64
import time

import numpy as np
import pytest
from engine_scenarios import short_scenario

from gcs.errors import MqsError
from gcs.logbook import topics
from gcs.logbook.inspect import inspect_log
from gcs.logbook.reader import open_log
from gcs.summary import rejections
from mavwire.endpoint import UdpEndpoint
from mavwire.generated import mqs as mav
from mavwire.link import Link

T_S = 6.0


@pytest.fixture(scope="module")
def scenario():
    return short_scenario()


@pytest.mark.slow
def test_a_sitl_flight_is_the_in_process_one(mqs_swarm, scenario):
    fast = mqs_swarm(scenario, engine="fast").fly(T_S)
    sitl = mqs_swarm(scenario, engine="sitl", timeout_s=180).fly(T_S)
    assert (sitl.engine, fast.engine) == ("sitl", "fast")
    assert sitl.result.n_steps == fast.result.n_steps == sitl.result.steps_run
    assert np.abs(sitl.pos_est_m - fast.pos_est_m).max() <= 1e-9 * np.abs(fast.pos_est_m).max()
    # truth crosses the evaluation channel as float32
    assert np.abs(sitl.pos_true_m - fast.pos_true_m).max() <= 1e-5 * np.abs(fast.pos_true_m).max()
    assert sitl.result.feasible == fast.result.feasible
    assert sitl.summary is not None and fast.summary is None and sitl.lost == []


@pytest.mark.slow
def test_hostile_frames_while_it_flies_change_nothing(mqs_swarm, scenario, tmp_path):
    """#23 item 8 too: what the link refused is in the log under its sender's address and
    reason (`/link/rejected`, `mqs inspect`), never in a vehicle's topics or counts."""
    clean = mqs_swarm(scenario, timeout_s=180).fly(T_S)
    sent = {"foreign": 0, "unsigned": 0, "garbage": 0, "empty": 0}
    where: dict[str, str] = {}

    def attack(swarm) -> None:
        intruder = swarm.link(9)  # the run's key, a system id outside the run
        with (
            Link(UdpEndpoint(), 2, 1, None) as stranger,  # unsigned, posing as vehicle 2
            UdpEndpoint() as noise,  # bytes that are no frame, and empty datagrams
        ):
            where["foreign"] = "{}:{}".format(*intruder.endpoint.address)
            where["unsigned"] = "{}:{}".format(*stranger.endpoint.address)
            where["garbage"] = where["empty"] = "{}:{}".format(*noise.address)
            fake = mav.MAVLink_local_position_ned_message(10, 500.0, 0.0, -10.0, 0, 0, 0)
            while swarm.flying.is_set():
                intruder.send([fake], swarm.fusion_center)
                stranger.send([fake], swarm.fusion_center)
                noise.send(b"\x00not a frame", swarm.fusion_center)
                noise.send(b"", swarm.fusion_center)
                for reason in sent:
                    sent[reason] += 1
                time.sleep(0.01)

    log_path = tmp_path / "hostile.mcap"
    swarm = mqs_swarm(scenario, timeout_s=180, log_path=log_path)
    hostile = swarm.fly(T_S, during=attack)
    assert np.array_equal(hostile.pos_est_m, clean.pos_est_m)  # lockstep: bit for bit
    assert np.array_equal(hostile.pos_true_m, clean.pos_true_m)
    peers = hostile.summary["peers"]
    for reason, addr in where.items():
        got = peers[addr]
        assert got["received"] == 0, (reason, got)  # never delivered as anyone's
        if reason != "empty":  # an empty datagram moves no counter: it has no frame
            assert 1 <= got[reason] <= sent[reason], (reason, got)

    report = inspect_log(log_path)
    n = scenario.n_agents
    assert [v.sysid for v in report.vehicles] == list(range(1, n + 1))  # no phantom sender
    assert all(v.drops == 0 for v in report.vehicles), [v.drops for v in report.vehicles]
    by_address = report.rejected["by_address"]
    for reason, addr in where.items():
        if reason != "empty":
            assert by_address[addr][reason] == peers[addr][reason], (reason, by_address)
    assert by_address[where["empty"]]["empty"] >= 1
    # the log's records and the link's counters tell the same story (an empty datagram has
    # no frame, so no counter: it is only in the records)
    logged = dict(report.rejected["by_reason"])
    assert logged.pop("empty") == by_address[where["empty"]]["empty"]
    assert logged == rejections(peers)["by_reason"]
    with open_log(log_path) as log:
        forged = [
            j.obj
            for t in log.topics()
            if t.startswith("/decoded/in/") and t.endswith("/LOCAL_POSITION_NED")
            for j in log.json([t])
        ]
        assert not [f for f in forged if f.get("x") == 500.0]  # the forger's frame is not there
        # nor in the raw inbound topics, every frame (the decoded ones are every 4th step):
        # the run is signed, and the forgery is not
        inbound = [t for t in log.topics() if topics.parse_datagram_topic(t) is not None
                   and t.startswith("/mavlink/in/")]  # fmt: skip
        n_frames = 0
        for _topic, _t, _w, data in log.raw_messages(inbound):
            at = 0
            while at < len(data):
                assert data[at] == 0xFD and data[at + 2] & 1, "an unsigned frame was logged"
                at += 12 + data[at + 1] + 13
                n_frames += 1
        assert n_frames > 1000
        refused = [j.obj for j in log.json([topics.REJECTED])]
    assert {r["address"] for r in refused} == set(where.values())
    some = next(r for r in refused if r["address"] == where["unsigned"])
    assert some["reasons"] == {"unsigned": 1}
    assert base64.b64decode(some["data_base64"])[5] == 2  # the bytes as they came: "vehicle 2"


@pytest.mark.slow
def test_a_during_function_that_never_ends_is_named_not_waited_for(mqs_swarm, monkeypatch):
    import threading

    import gcs.swarm

    monkeypatch.setattr(gcs.swarm, "DURING_GRACE_S", 0.5)
    release = threading.Event()
    try:
        swarm = mqs_swarm(short_scenario(), timeout_s=180)
        with pytest.raises(MqsError, match="during= function was still running 0.5 s after"):
            swarm.fly(1.0, during=lambda s: release.wait(120))  # ignores swarm.flying
    finally:
        release.set()


def test_bad_arguments_are_refused_in_one_line(scenario):
    from gcs.swarm import Swarm

    with pytest.raises(MqsError, match="engine='warp'; valid: sitl, fast"):
        Swarm(scenario, engine="warp")
    with pytest.raises(MqsError, match="clock: options of the SITL engine"):
        Swarm(scenario, engine="fast", clock="realtime")
    with Swarm(scenario, engine="fast") as swarm, pytest.raises(MqsError, match="during="):
        swarm.fly(1.0, during=lambda s: None)
    with pytest.raises(MqsError, match="closed"):
        swarm.fly(1.0)
