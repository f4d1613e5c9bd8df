"""The Python API (`gcs.swarm.Swarm`, through the `mqs_swarm` pytest fixture): a SITL flight
equals the in-process one, and hostile frames injected while it flies change nothing."""

from __future__ import annotations

import time

import numpy as np
import pytest
from engine_scenarios import short_scenario

from gcs.errors import MqsError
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
def test_hostile_frames_while_it_flies_change_nothing(mqs_swarm, scenario):
    clean = mqs_swarm(scenario, timeout_s=180).fly(T_S)
    sent = {"foreign": 0, "unsigned": 0}
    where: dict[str, str] = {}

    def attack(swarm) -> None:
        intruder = swarm.link(9)  # the run's key, a system id outside the run
        with Link(UdpEndpoint(), 2, 1, None) as stranger:  # unsigned, posing as vehicle 2
            where["foreign"] = "{}:{}".format(*intruder.endpoint.address)
            where["unsigned"] = "{}:{}".format(*stranger.endpoint.address)
            fake = mav.MAVLink_local_position_ned_message(10, 500.0, 0.0, -10.0, 0, 0, 0)
            while swarm.flying.is_set():
                intruder.send([fake], swarm.fusion_center)
                stranger.send([fake], swarm.fusion_center)
                sent["foreign"] += 1
                sent["unsigned"] += 1
                time.sleep(0.01)

    swarm = mqs_swarm(scenario, timeout_s=180)
    hostile = swarm.fly(T_S, during=attack)
    assert np.array_equal(hostile.pos_est_m, clean.pos_est_m)  # lockstep: bit for bit
    assert np.array_equal(hostile.pos_true_m, clean.pos_true_m)
    peers = hostile.summary["peers"]
    for reason, addr in where.items():
        got = peers[addr]
        assert 1 <= got[reason] <= sent[reason], (reason, got)
        assert got["received"] == 0, (reason, got)  # never delivered as anyone's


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
