"""Real-time SITL on loopback: wall clock × speed-up, lateness tolerated, same tracking order
as lockstep; the link report accounts for every measurement frame; watchdog and bad settings.

Real-time runs depend on the machine's load: they run a 4-vehicle swarm (3 leaders and one
follower measuring them) so that one fusion center keeps up at speed-up 5 on 2 cores, and at a
speed-up the machine can hold right now: the lockstep run just before measures how fast the
machine flies this swarm (sim seconds per wall second), and real time asks at most half that.
A loaded machine then flies slower in wall time, never off its clock, so the test runs (and can
fail) at any load.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from engine_scenarios import edited_default

from gcs.planning.plan import plan_for_time, plan_path
from gcs.scenario import parse_scenario
from gcs.sitl.fusion_process import FusionCenterProcess, SitlConfigError
from gcs.sitl.launcher import free_udp_ports, launch_sitl
from gcs.sitl.realtime import StepInbox, clock_report, fill_gaps
from gcs.summary import format_clock
from mavwire import codec
from mavwire.clock import RealTimeClock
from mavwire.domain import LeaderMeasurement, RelativeMeasurement
from mavwire.endpoint import UdpEndpoint
from mavwire.ids import GCS_SYSID
from mavwire.link import Link
from vehicle_sim.dead_reckoning import taylor
from vehicle_sim.process import ProcessConfigError, VehicleConfig, VehicleProcess

T_S = 8.0
SPEEDUP = 5.0
# Real time asks at most 1/HEADROOM of the speed the lockstep run reached: per step it costs
# the machine about what lockstep costs, and it must have time to spare to keep the clock.
HEADROOM = 2.0
MIN_SPEEDUP = 0.5  # a machine slower than this (lockstep < 1x) still runs the test, slowly


def four_vehicles(dt_s: float = 0.01):
    text = edited_default(extra={"dt_s": repr(dt_s)})
    a, b = text.index("[[agents]]\nid = 5"), text.index("# Who measures whom")
    return parse_scenario(text[:a] + text[b:], "<4 vehicles>")


@pytest.fixture(scope="module")
def small():
    return four_vehicles()


@pytest.fixture(scope="module")
def small_coarse():
    # Δt = 20 ms halves the frame rate one real-time second asks of the 2 shared cores
    return four_vehicles(0.02)


@pytest.mark.slow
def test_realtime_run_tracks_like_lockstep_and_accounts_for_its_frames(small_coarse) -> None:
    sc = small_coarse
    lock = launch_sitl(sc, T_S, key=None, timeout_s=180)
    capacity = lock.summary["run"]["speed_vs_real_time"]  # what the machine holds right now
    speedup = float(min(SPEEDUP, max(MIN_SPEEDUP, capacity / HEADROOM)))
    rt = launch_sitl(sc, T_S, key=None, timeout_s=180, clock="realtime", speedup=speedup)
    clock = rt.summary["clock"]
    assert (clock["mode"], clock["speedup"]) == ("realtime", speedup)
    run = rt.summary["run"]
    assert run["steps_run"] == lock.summary["run"]["steps_run"]
    # the loop kept its clock (a stall, e.g. a kernel compiled inside step 0, makes it lag)
    late = {a: (lk["measurements"]["late"], lk["measurements"]["steps_incomplete"])
            for a, lk in rt.summary["links"].items()}  # fmt: skip
    why = (
        f"speed-up {speedup:g} (lockstep flew at {capacity:.2f}x); estimation errors "
        f"{run['max_estimation_error_m']}; (late rows, incomplete steps) by agent {late}; the "
        "vehicles' catch-ups are on stderr"
    )
    # accounting, not the machine's speed: the clock report is the run's own figure, and a
    # clock not kept is said (a loaded machine may not keep it; no test asserts its speed)
    assert clock["achieved_speedup"] == pytest.approx(run["speed_vs_real_time"])
    if not clock["kept"]:
        assert format_clock(rt.summary) is not None, why
    else:  # flown on time, it flies as lockstep does, within the latency real time adds
        assert format_clock(rt.summary) is None  # no warning printed
        e_rt = np.array(run["safety"]["max_tracking_error_m"])
        e_ls = np.array(lock.summary["run"]["safety"]["max_tracking_error_m"])
        assert np.all(e_rt < 3.0 * e_ls + 0.05), (e_rt, e_ls, why)
        est_rt = np.array(run["max_estimation_error_m"])
        est_ls = np.array(lock.summary["run"]["max_estimation_error_m"])
        assert np.all(est_rt < 3.0 * est_ls), (est_rt, est_ls, why)
        assert run["feasible"]
        # real time differs from lockstep by the latency it adds: the in-process engine with
        # the latency this run measured tracks as it did
        age = clock["uplink_age_ms"]
        assert age["mean"] <= age["max"] and age["measurements"] > 0
        model = _with_measured_latency(sc, max(age["mean"], 0.0))  # a clock ahead: < 0
        e_model = np.array(model.safety["max_tracking_error_m"])
        assert np.all(np.abs(e_rt - e_model) <= 0.5 * e_model + 0.02), (e_rt, e_model, why)
    n_steps = run["n_steps"]
    for agent, link in rt.summary["links"].items():
        m = link["measurements"]
        # each measurement frame is one row; a leader has 1 row, the follower 3
        rows = 1 if int(agent) <= 3 else 3
        applied = m["on_time"] + m["early"] + m["late_applied"]  # late: at their own step
        assert applied <= rows * n_steps
        assert m["steps_incomplete"] <= n_steps
        assert applied >= rows * (n_steps - m["steps_incomplete"])  # complete steps had all
        assert link["frames_in"] >= applied + m["late"] + m["duplicate"]
        assert link["last_heard_s_ago"] is not None and link["frame_rate_hz"] > 0
        assert set(link["rejected"]) >= {"unsigned", "bad_signature", "replayed"}
        assert link["lost_at_step"] is None


def _with_measured_latency(sc, latency_ms: float):
    """The in-process engine on ``sc`` with its links delayed by ``latency_ms`` each way."""
    from gcs.engine import run_mission
    from gcs.scenario import LatencySpec, with_latency

    late = with_latency(sc, LatencySpec(latency_ms))
    return run_mission(late, plan_for_time(plan_path(late), late, T_S).trajectory)


def test_the_inbox_applies_a_row_once_keeps_early_ones_and_drops_late_ones(small) -> None:
    traj = plan_for_time(plan_path(small), small, 2.0).trajectory
    fc = FusionCenterProcess(small, traj, clock="realtime", speedup=SPEEDUP)
    try:
        with UdpEndpoint() as ep:
            sender = Link(ep, 1, 1, None)
            follower = Link(UdpEndpoint(), 4, 1, None)
            dt_us = fc.dt_us
            values = np.arange(12.0).reshape(4, 3)

            def leader_at(step: int) -> list:
                m = LeaderMeasurement(1, step * dt_us, (0, 1, 2, 3), values)
                data = sender.pack(codec.encode_leader_measurement(m))
                return sender_parse(fc, data)

            def sender_parse(fc, data):
                return fc.link.parse_datagram(data, ("127.0.0.1", 1))

            inbox = StepInbox(fc)
            inbox.route(leader_at(5), 5)
            inbox.route(leader_at(5), 5)  # the same row again: a duplicate
            inbox.route(leader_at(7), 5)  # ahead: kept for step 7
            inbox.route(leader_at(4), 5)  # behind: late
            rel = RelativeMeasurement(4, 1, 5 * dt_us, (0, 1, 2, 3), values)
            rdata = follower.pack([codec.encode_relative_measurement(rel)])
            inbox.route(fc.link.parse_datagram(rdata, ("127.0.0.1", 2)), 5)
            follower.close()
        ls1, ls4 = fc.links[1], fc.links[4]
        assert (ls1.on_time, ls1.duplicate, ls1.early, ls1.late) == (1, 1, 1, 1)
        assert ls4.on_time == 1
        y, mask = inbox.arrays(5)
        row = fc.edge_row[(3, 0)]
        assert mask[0] and mask[row] and mask.sum() == 2
        # y[axis, order, row]: the leader's measured orders along each axis
        np.testing.assert_array_equal(y[:, :, 0], values.T)
        assert inbox.arrays(7)[1][0]
        inbox.done(5)
        assert 5 not in inbox.pending and 7 in inbox.pending
    finally:
        fc.close()


def test_fill_gaps_carries_the_previous_step_and_counts() -> None:
    a = np.arange(2 * 5 * 3, dtype=float).reshape(5, 2, 3)
    a[2, 1] = np.nan
    a[3, 1, 0] = np.nan
    a[0, 0] = np.nan  # before the first frame: stays NaN
    out, n = fill_gaps(a)
    assert n == 2
    np.testing.assert_array_equal(out[2, 1], a[1, 1])
    np.testing.assert_array_equal(out[3, 1], a[1, 1])
    assert np.isnan(out[0, 0]).all() and not np.isnan(out[1:]).any()


def test_taylor_carries_a_polynomial_exactly() -> None:
    # r(t) = 1 + 2t + 3t^2/2 + 4t^3/6 + 5t^4/24 along x; derivatives at 0 and at 0.3 s
    rows = np.zeros((5, 3))
    rows[:, 0] = [1, 2, 3, 4, 5]
    t = 0.3
    want = [
        1 + 2 * t + 3 * t**2 / 2 + 4 * t**3 / 6 + 5 * t**4 / 24,
        2 + 3 * t + 4 * t**2 / 2 + 5 * t**3 / 6,
        3 + 4 * t + 5 * t**2 / 2,
        4 + 5 * t,
        5,
    ]
    np.testing.assert_allclose(taylor(rows, t)[:, 0], want, rtol=1e-14)
    assert np.array_equal(taylor(rows, 0.0), rows)


def _vehicle_config_kwargs(small) -> dict:
    """A valid leader VehicleConfig's keyword arguments, for tests that vary one field."""
    return dict(
        agent_id=1,
        n_agents=4,
        in_neighbour_ids=(),
        out_neighbour_ids=(4,),
        params=small.quad,
        gains=small.gains,
        yaw_gains=small.yaw_gains,
        snap_feedforward=False,
        dt_s=small.dt_s,
        orders=small.measured_orders,
        measurement_sigma=0.1,
        disturbance_sigma_m_s2=0.1,
        seed=1,
        start_pos_m=(0.0, 0.0, 1.0),
        gcs_addr=("127.0.0.1", 1),
        truth_addrs={},
    )


@pytest.mark.parametrize(
    "kw, field",
    [({"clock": "fast"}, "clock"), ({"speedup": 0.0}, "speedup"), ({"speedup": -1}, "speedup")],
)
def test_bad_clock_settings_name_the_field(small, kw, field) -> None:
    traj = plan_for_time(plan_path(small), small, 2.0).trajectory
    with pytest.raises(SitlConfigError, match=field):
        FusionCenterProcess(small, traj, **kw)
    with pytest.raises(SitlConfigError, match="speedup"):
        FusionCenterProcess(small, traj, speedup=5.0)  # lockstep has no speed-up
    base = _vehicle_config_kwargs(small)
    with pytest.raises(ProcessConfigError, match=field):
        VehicleConfig(**(base | kw))
    assert issubclass(SitlConfigError, ValueError) and issubclass(ProcessConfigError, ValueError)


def test_watchdog_timeouts_scale_with_the_clock(small) -> None:
    base = _vehicle_config_kwargs(small)
    rt = VehicleConfig(**base, clock="realtime", speedup=5.0, setpoint_timeout_s=2.0)
    assert rt.hold_after_s == 2.0 and rt.hold_after_wall_s == pytest.approx(0.4)
    ls = VehicleConfig(**base, setpoint_timeout_s=30.0)
    assert ls.hold_after_wall_s == 30.0  # lockstep: sim time stands still, the timeout is wall


def test_a_run_that_lost_its_clock_says_so() -> None:
    kept = clock_report(5.0, 8.0, 1.65)
    assert kept["kept"] and kept["achieved_speedup"] == pytest.approx(8.0 / 1.65)
    behind = {"clock": {"mode": "realtime"} | clock_report(5.0, 8.0, 5.0), "sends_skipped": 37}
    assert not behind["clock"]["kept"]
    line = format_clock(behind)
    assert "asked ×5, made ×1.60" in line and "37 steps" in line and "--speedup" in line
    assert format_clock({"clock": {"mode": "lockstep", "speedup": 1.0}}) is None


@pytest.mark.timeout(60)
def test_vehicles_signing_with_another_key_are_named_as_such(small) -> None:
    """A vehicle with the wrong key: its HEARTBEATs fail the signature check, and the fusion
    center's connect timeout says so (it only said that no HEARTBEAT came)."""
    from gcs.errors import MqsError
    from mavwire.domain import FlightMode, VehicleStatus
    from mavwire.signing import SigningKey

    traj = plan_for_time(plan_path(small), small, 2.0).trajectory
    fc = FusionCenterProcess(small, traj, key=SigningKey.generate(), connect_timeout_s=0.5)
    try:
        with UdpEndpoint() as ep:
            other = Link(ep, 1, 1, SigningKey.generate())
            hb = codec.encode_heartbeat(VehicleStatus(1, False, FlightMode.HOLD))
            other.send([hb], ("127.0.0.1", fc.port))
            with pytest.raises(MqsError) as exc:
                fc.wait_for_vehicles()
    finally:
        fc.close()
    msg = str(exc.value)
    assert "sent no HEARTBEAT" in msg and "failed the signature check" in msg, msg
    assert "key" in msg
    assert exc.value.exit_status == 4  # mqs gcs: the run could not finish, not bad input


def _realtime_vehicle(small, agent_id: int, nbrs: tuple[int, ...], fc: Link) -> VehicleProcess:
    """A real-time vehicle process's objects (not running), answering to the test's ``fc``."""
    ports = free_udp_ports(4)
    kw = _vehicle_config_kwargs(small) | dict(
        agent_id=agent_id,
        in_neighbour_ids=nbrs,
        out_neighbour_ids=(),
        gcs_addr=fc.endpoint.address,
        truth_addrs={i + 1: ("127.0.0.1", p) for i, p in enumerate(ports)},
        clock="realtime",
        speedup=5.0,
    )
    v = VehicleProcess(VehicleConfig(**kw))
    v.rt_clock = RealTimeClock(v.dt_us, 5.0)
    return v


def test_a_vehicle_held_up_flies_each_missed_step_on_the_answer_computed_for_it(small) -> None:
    """The answers of steps 0..9 all wait in the socket (the OS held the process up): the
    catch-up flies step k on step k's setpoint and estimate, not all ten on the newest."""
    with UdpEndpoint() as ep:
        fc = Link(ep, GCS_SYSID, 190, None)
        v = _realtime_vehicle(small, 1, (), fc)
        try:
            dt_us, start = v.dt_us, np.asarray(v.cfg.start_pos_m)

            def answer(k: int) -> None:
                ref = np.vstack([start + [0.01 * k, 0.0, 0.0], np.zeros((4, 3))])[None]
                one = np.ones((1, 3))
                frames = codec.encode_swarm_step(k * dt_us, [1], ref, ref[:, 0], 0 * one, one, one)
                ep.send(fc.pack(frames[0]), v.link.endpoint.address)

            for k in range(10):
                answer(k)
            time.sleep(0.05)
            v._rt_receive()
            assert len(v.st.refs_due) == len(v.st.ests_due) == 10
            v.st.step, flown = 0, []
            for _ in range(10):
                v._rt_advance()
                flown.append((v.st.ref_t_us, v.st.est_t_us, v.st.ref[0, 0] - start[0]))
            assert [f[:2] for f in flown] == [(k * dt_us, k * dt_us) for k in range(10)]
            np.testing.assert_allclose([f[2] for f in flown], 0.01 * np.arange(10), atol=1e-6)
            # an answer older than the newest received is stale: counted, never flown
            answer(3)
            time.sleep(0.05)
            v._rt_receive()
            assert v.st.stale_frames == 2 and not v.st.refs_due and not v.st.ests_due
        finally:
            v.link.close()
            v.truth_link.close()


def test_a_vehicle_waiting_at_its_step_still_sends_a_heartbeat_a_second(small) -> None:
    """#24: set back by a slow-down, a vehicle can wait many seconds before its next step;
    silent that long it was taken for lost. Its wait now sends a heartbeat each second."""
    with UdpEndpoint() as ep:
        fc = Link(ep, GCS_SYSID, 190, None)
        v = _realtime_vehicle(small, 2, (), fc)
        try:
            v.rt_clock.set_speedup(0.01, at_step=0)  # far behind the vehicle's step
            v.st.step, v.next_hb_wall_s = 50, 0.0
            assert v.rt_clock.current_step() < v.st.step
            v._rt_keepalive()
            time.sleep(0.05)
            got = [f for f in fc.receive() if f.msg.get_type() == "HEARTBEAT"]
            assert [f.sysid for f in got] == [2]
            assert v.next_hb_wall_s > time.monotonic() + 0.5  # the next one a second later
        finally:
            v.link.close()
            v.truth_link.close()


def test_a_follower_does_not_measure_a_neighbour_whose_truth_stopped_coming(small) -> None:
    """In-neighbour 3's truth is 0.4 s old (its process held up): carried that far it would
    be reported as where 3 is now, so the follower sends rows to 1 and 2 only, and counts it."""
    with UdpEndpoint() as ep:
        fc = Link(ep, GCS_SYSID, 190, None)
        v = _realtime_vehicle(small, 4, (1, 2, 3), fc)
        try:
            dt_us = v.dt_us
            v.st.step = 100
            t_us = 100 * dt_us
            truth = np.zeros((4, 3))
            ages_us = {1: dt_us, 2: 0, 3: 400_000}
            v.st.neighbours = {j: (t_us - age, truth + j) for j, age in ages_us.items()}
            v._rt_emit()
            time.sleep(0.05)
            rel = [f for f in fc.receive() if f.msg.get_type() == "MQS_RELATIVE_STATE"]
            got = sorted(codec.decode_relative_measurement(f.msg).neighbour_id for f in rel)
            assert got == [1, 2] and v.st.stale_neighbour_rows == 1
        finally:
            v.link.close()
            v.truth_link.close()
