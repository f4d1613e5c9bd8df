"""Link faults, lost vehicles and divergence without processes: the fault plan and its
scenario table and flags, the safety monitor's lost vehicles, the divergence report, and a
vehicle that receives a tick twice."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from engine_scenarios import edited_default

from gcs.errors import ScenarioError
from gcs.safety import SafetyMonitor, lost_vehicles
from gcs.scenario import default_scenario_text, parse_scenario
from mavwire import codec
from mavwire.domain import LeaderMeasurement, Setpoint, StateEstimate, Tick, TickAck
from mavwire.endpoint import UdpEndpoint
from mavwire.faults import FaultSpec, LinkFaultPlan
from mavwire.inbox import decode_inbound
from mavwire.link import Link
from mavwire.status import diverged_step, encode_diverged
from vehicle_sim.process import VehicleConfig, VehicleProcess

pytestmark = pytest.mark.timeout(120)


def _with_faults(table: str):
    return parse_scenario(default_scenario_text() + "\n" + table, "faults.toml")


# --- the plan -------------------------------------------------------------------------------


def test_every_link_draws_its_own_stream_and_overrides_replace_one_uplink():
    sc = _with_faults(
        "[sitl.link_faults]\nloss = 0.2\nlatency = 0.01\nseed = 3\n"
        "[sitl.link_faults.uplink.8]\nloss = 0.5\n"
    )
    plan = sc.sitl.link_faults
    assert plan.active and plan.max_delay_s() == pytest.approx(0.01)
    specs = [plan.downlink(), *(plan.uplink(i) for i in sc.agent_ids)]
    assert len({s.seed for s in specs}) == len(specs)  # no two links share random numbers
    assert all(s.loss == 0.2 and s.latency_s == 0.01 for s in specs[:-1])
    assert specs[-1].loss == 0.5 and specs[-1].latency_s == 0.01  # the override's keys only
    # the command line's one spec gives the same plan in every process
    cli = LinkFaultPlan(FaultSpec(loss=0.2, latency_s=0.01, seed=3))
    assert cli.uplink(4) == plan.uplink(4) and cli.downlink() == plan.downlink()
    text = plan.describe(sc.agent_ids)
    assert text["uplinks"]["8"].startswith("loss=0.5,") and len(text["uplinks"]) == 8
    clean = parse_scenario(default_scenario_text(), "d").sitl.link_faults
    assert not clean.active and clean.downlink() is None and clean.uplink(1) is None


@pytest.mark.parametrize(
    "table, words",
    [
        ("[sitl.link_faults]\nloss = 1.5\n", ["sitl.link_faults", "loss=1.5", "[0, 1]"]),
        ("[sitl.link_faults]\nlos = 0.1\n", ["unknown key 'los'", "loss"]),
        ("[sitl.link_faults]\njitter = -1\n", ["jitter_s=-1", "[0, 60]"]),
        ("[sitl.link_faults]\nseed = 1.5\n", ["seed=1.5", "integer"]),
        ("[sitl]\nfaults = 1\n", ["sitl.faults", "link_faults"]),
        ("[sitl.link_faults.uplink.9]\nloss = 0.1\n", ["uplink.9", "agent id"]),
        ("[sitl.link_faults.uplink.4]\nloss = 'x'\n", ["uplink.4", "loss='x'"]),
    ],
)
def test_a_bad_fault_table_names_the_key_and_value(table, words):
    with pytest.raises(ScenarioError) as e:
        _with_faults(table)
    msg = str(e.value)
    assert msg.startswith("faults.toml: ") and "\n" not in msg
    assert all(w in msg for w in words), msg


@pytest.mark.parametrize("cmd", ["run", "gcs"])
def test_a_bad_link_faults_flag_is_one_line_and_status_2(cmd):
    r = subprocess.run(
        [sys.executable, "-m", "gcs.cli", cmd, "--link-faults", "loss=2,seed=1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "loss=2.0" in r.stderr and "[0, 1]" in r.stderr


# --- lost vehicles ----------------------------------------------------------------------------


def _monitor(n: int) -> SafetyMonitor:
    return SafetyMonitor(
        n_agents=n, delta_m=0.5, omega_max_rad_s=750.0, vehicle_radius_m=0.2, d_min_m=2.0
    )


def _block(pos, track, w2):
    c, n = track.shape
    clear = np.full((c, n), 10.0)
    return (np.arange(c) * 0.01, track, w2, np.zeros((c, n), bool), pos, clear, np.full(c, 5.0))


def test_a_lost_vehicle_is_left_out_of_every_check_and_the_others_are_still_checked():
    c, n = 20, 3
    pos = np.zeros((c, n, 3))
    pos[:, :, 0] = [0.0, 3.0, 6.0]
    track = np.full((c, n), 0.1)
    w2 = np.full((c, n, 4), 620.0**2)
    # agent 3 is lost from t = 0.10 s: after that its truth is NaN and its rotors unknown (0)
    pos[10:, 2] = np.nan
    track[10:, 2] = np.nan
    w2[10:, 2] = 0.0
    m = _monitor(n)
    m.mark_lost([0, 1, 2], [np.inf, np.inf, 0.10])
    assert m.observe(*_block(pos, track, w2)) is None and m.first is None
    assert np.isfinite(m.max_tracking_error_m).all() and m.min_separation_m == 3.0
    assert m.max_rotor_speed_rad_s.tolist() == [620.0] * 3
    # without the mark, its missing truth and rotors would be violations of its own
    assert _monitor(n).observe(*_block(pos, track, w2)) == 10
    # a survivor's violation after the loss is still caught
    track[15, 0] = 0.7
    m2 = _monitor(n)
    m2.mark_lost([2], [0.10])
    assert m2.observe(*_block(pos, track, w2)) == 15
    assert m2.first.condition == "tracking_error" and m2.first.agent_id == 1


def test_lost_vehicles_name_the_followers_that_lost_an_in_neighbour():
    sc = parse_scenario(edited_default(), "x")
    nbrs = sc.graph.in_neighbours
    (v,) = lost_vehicles(sc.graph, {8: 120}, sc.dt_s)
    want = {f + 1: tuple(j + 1 for j in nb if j != 7) for f, nb in enumerate(nbrs) if 7 in nb}
    assert v.agent_id == 8 and v.step == 120 and v.t_s == pytest.approx(1.2)
    assert v.followers == want and want and v.unanchored == ()
    assert "follower" in v.describe() and v.to_dict()["condition"] == "lost"
    # every leader lost: nobody is anchored any more
    out = lost_vehicles(sc.graph, {1: 5, 2: 5, 3: 7}, sc.dt_s)
    assert [r.agent_id for r in out] == [1, 2, 3]
    assert out[-1].unanchored == tuple(range(4, 9))


# --- divergence and repeated ticks ----------------------------------------------------------


def test_the_divergence_report_carries_its_step():
    with Link(UdpEndpoint(), 4, 1, None) as tx, Link(UdpEndpoint(), 250, 190, None) as rx:
        (f,) = rx.parse_datagram(tx.pack([encode_diverged(1234)]), ("127.0.0.1", 1))
        assert diverged_step(f.msg) == 1234
        other = tx.pack([codec.mav.MAVLink_statustext_message(0, b"diverged at step x")])
        (g,) = rx.parse_datagram(other, ("127.0.0.1", 1))
        assert diverged_step(g.msg) is None


def _leader(sc, fc_addr, truth_ports) -> VehicleProcess:
    cfg = VehicleConfig(
        agent_id=1, n_agents=sc.n_agents, in_neighbour_ids=(), out_neighbour_ids=(),
        params=sc.quad, gains=sc.gains, yaw_gains=sc.yaw_gains, snap_feedforward=False,
        dt_s=sc.dt_s, orders=sc.measured_orders, measurement_sigma=0.1,
        disturbance_sigma_m_s2=0.1, seed=1, start_pos_m=(0.0, 0.0, 10.0), gcs_addr=fc_addr,
        truth_addrs={i + 1: ("127.0.0.1", p) for i, p in enumerate(truth_ports)},
        backend="numpy",
    )  # fmt: skip
    return VehicleProcess(cfg)


def _deliver(v: VehicleProcess) -> None:
    assert v.link.wait(2.0)
    time.sleep(0.01)
    v._handle(v.link.receive())


def _answer(fc: Link):
    assert fc.wait(2.0)
    time.sleep(0.01)
    return decode_inbound(fc.receive()).items


def test_a_tick_received_twice_is_flown_once_and_answered_with_a_bare_ack():
    from gcs.sitl.launcher import free_udp_ports

    sc = parse_scenario(edited_default(), "x")
    with Link(UdpEndpoint(), 250, 190, None) as fc:
        v = _leader(sc, fc.endpoint.address, free_udp_ports(sc.n_agents))
        try:
            to = v.link.endpoint.address
            tick0 = fc.pack([codec.encode_tick(Tick(0, 0, 10_000, 1))])
            fc.endpoint.send(tick0, to)
            _deliver(v)
            kinds = [type(o) for _, o in _answer(fc)]
            assert LeaderMeasurement in kinds and TickAck in kinds
            x0, rng0 = v.st.x.copy(), v.rng.bit_generator.state
            fc.endpoint.send(tick0, to)  # the same datagram again (our ack was lost)
            _deliver(v)
            assert [type(o) for _, o in _answer(fc)] == [TickAck]
            assert np.array_equal(v.st.x, x0) and v.rng.bit_generator.state == rng0
            # step 1's datagram arrives together with a late copy of step 0's: the newest wins
            ref = np.zeros((5, 3))
            ref[0] = (0.0, 0.0, 10.0)
            step1 = codec.encode_setpoint(Setpoint(1, 0, ref))
            step1.append(codec.encode_state_estimate(
                StateEstimate(1, 0, np.array([0.0, 0.0, 10.0]), np.zeros(3),
                              np.full(3, 0.01), np.full(3, 0.01))
            ))  # fmt: skip
            step1.append(codec.encode_tick(Tick(1, 10_000, 10_000, 1)))
            fc.endpoint.send(fc.pack(step1), to)
            fc.endpoint.send(tick0, to)
            time.sleep(0.05)
            _deliver(v)
            assert v.st.step == 1 and not np.array_equal(v.st.x, x0)
            acks = [o.step for _, o in _answer(fc) if isinstance(o, TickAck)]
            assert acks == [1]
        finally:
            v.link.close()
            v.truth_link.close()


def test_sitl_only_flags_are_refused_by_the_in_process_engine():
    r = subprocess.run(
        [sys.executable, "-m", "gcs.cli", "run", "--engine", "fast", "--link-faults", "loss=0.1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "--link-faults" in r.stderr and "SITL" in r.stderr
