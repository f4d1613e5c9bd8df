"""Latency as a quantity of the model (`[latency]`): whole-step delays drawn from the seed, a
fusion center that filters a late measurement at its own step, vehicles that carry a late
setpoint and estimate to now, and the accounting of all three."""

from __future__ import annotations

import numpy as np
import pytest
from engine_scenarios import short_scenario

from estimator.filters import make_filter
from estimator.kalman import FilterSettings
from gcs.cli import main
from gcs.engine import run_mission
from gcs.errors import MqsError
from gcs.fusion import FusionCenter
from gcs.latency import DelayLine, delay_steps
from gcs.planning.plan import make_plan
from gcs.scenario import LatencySpec, ScenarioError, parse_scenario, with_latency
from vehicle_sim.dead_reckoning import InertialHistory, carry_estimate, taylor

T_S = 8.0


@pytest.fixture(scope="module")
def scenario():
    return short_scenario()


@pytest.fixture(scope="module")
def trajectory(scenario):
    return make_plan(scenario, T_S).trajectory


# --- the delays -----------------------------------------------------------------------------


def test_delays_are_whole_steps_rounded_up_and_repeatable() -> None:
    exact = delay_steps(LatencySpec(20.0), 0.01, 7, 500, 8)
    assert (exact == 2).all()  # 20 ms at 10 ms steps: usable two steps later, not three
    jit = delay_steps(LatencySpec(20.0, 5.0), 0.01, 7, 4000, 8)
    assert set(np.unique(jit)) == {2, 3}  # 15 … 25 ms
    assert np.array_equal(jit, delay_steps(LatencySpec(20.0, 5.0), 0.01, 7, 4000, 8))
    assert not np.array_equal(jit, delay_steps(LatencySpec(20.0, 5.0), 0.01, 8, 4000, 8))
    assert (delay_steps(LatencySpec(0.0, 3.0), 0.01, 1, 1000, 4) >= 0).all()  # never negative
    assert (delay_steps(LatencySpec(), 0.01, 1, 100, 4) == 0).all()


# --- the filter goes back -------------------------------------------------------------------


@pytest.mark.parametrize("form", ["axis", "full", "steady"])
def test_filter_restored_from_a_checkpoint_repeats_itself_bit_for_bit(scenario, form) -> None:
    fc = FusionCenter(scenario, make_plan(scenario, T_S).trajectory, 60)
    filt = make_filter(fc.model, scenario.dt_s, FilterSettings(form=form), fc.filter.x)
    rng = np.random.default_rng(3)
    ys = rng.normal(size=(40, 3, fc.n_orders, fc.n_rows))
    masks = rng.random((40, fc.n_rows)) < 0.8
    for k in range(10):
        filt.step(fc.lead_all[k - 1] if k else None, ys[k], masks[k])
    cp = filt.checkpoint()
    first = [filt.step(fc.lead_all[k - 1], ys[k], masks[k]) for k in range(10, 40)]
    filt.restore(cp)
    for k in range(10, 25):  # somewhere else first
        filt.step(fc.lead_all[k - 1], -ys[k], ~masks[k])
    filt.restore(cp)
    again = [filt.step(fc.lead_all[k - 1], ys[k], masks[k]) for k in range(10, 40)]
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))


def _measurements(fc: FusionCenter, n_steps: int, seed: int) -> list[dict[int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        {i: rng.normal(size=(fc.n_orders, len(fc.rows[i]), 3)) for i in range(fc.n_agents)}
        for _ in range(n_steps)
    ]


def test_late_measurements_filtered_at_their_own_step_equal_the_on_time_filter(
    scenario, trajectory
) -> None:
    n_steps, history = 80, 6
    on_time = FusionCenter(scenario, trajectory, n_steps)
    late = FusionCenter(scenario, trajectory, n_steps, history_steps=history)
    meas = _measurements(on_time, n_steps, 5)
    delay = np.random.default_rng(9).integers(0, history + 1, size=(n_steps, late.n_agents))
    delay[n_steps - 2 * history - 1 :] = 0  # so that the last steps have everything in
    arriving: dict[int, list] = {}
    for k in range(n_steps):
        for i, z in meas[k].items():
            arriving.setdefault(k + int(delay[k, i]), []).append((k, i, z))
    arrived_by = np.maximum.accumulate(np.arange(n_steps) + delay.max(axis=1))
    compared = 0
    for k in range(n_steps):
        want = on_time.step(k, *on_time.assemble(meas[k]))
        y, mask = late.empty_measurements()
        for j, i, z in arriving.get(k, []):
            if j == k:
                late.put(y, mask, i, z)
            else:
                assert late.put_late(j, i, z)
        got = late.step(k, y, mask)
        if arrived_by[k] <= k:  # every measurement of steps 0 … k is in
            assert np.array_equal(got.estimate, want.estimate)
            assert np.array_equal(got.ref, want.ref)
            compared += 1
        else:
            assert not np.array_equal(got.estimate, want.estimate)
    assert compared >= history + 1
    assert late.late_dropped == 0
    assert late.late_applied == int((delay > 0).sum())


def test_a_measurement_older_than_the_history_is_counted_and_dropped(scenario, trajectory) -> None:
    fc = FusionCenter(scenario, trajectory, 20, history_steps=3)
    meas = _measurements(fc, 20, 2)
    for k in range(10):  # agent 4's measurements of steps 6 … 9 are late
        fc.step(k, *fc.assemble({i: z for i, z in meas[k].items() if k < 6 or i != 4}))
    assert fc.put_late(7, 4, meas[7][4])  # steps 7, 8, 9 are kept
    assert not fc.put_late(7, 4, meas[7][4])  # in already: a duplicate, not counted
    assert not fc.put_late(6, 4, meas[6][4])
    assert not fc.put_late(10, 4, meas[10][4])  # not filtered yet: not late
    assert (fc.late_applied, fc.late_dropped) == (1, 2)
    fc.step(10, *fc.assemble(meas[10]))
    assert fc.steps_refiltered == 3


# --- the vehicle carries what it was told to now --------------------------------------------


def test_taylor_of_a_batch_equals_each_vehicle_alone() -> None:
    rows = np.random.default_rng(1).normal(size=(4, 5, 3))
    ages = np.array([0.0, 0.01, 0.03, 0.25])
    batch = taylor(rows, ages)
    for i in range(4):
        assert np.array_equal(batch[i], taylor(rows[i], ages[i]))
    assert np.array_equal(taylor(rows, np.zeros(4)), rows)


def test_dead_reckoning_is_exact_for_constant_jerk_and_stops_at_each_age() -> None:
    dt, n_back = 0.01, 7
    rng = np.random.default_rng(4)
    p0, v0, a0, j = (rng.normal(size=(3, 3)) for _ in range(4))
    hist = InertialHistory(n_back, 3)
    for m in range(n_back):  # the inertial data of each step of a constant-jerk motion
        t = m * dt
        hist.push(np.stack([a0 + j * t, np.broadcast_to(j, (3, 3))], axis=1))
    ages = np.array([n_back, 3, 0])
    pos, vel = carry_estimate(p0, v0, hist.recent(), ages, dt)
    for b, age in enumerate(ages):
        t0 = (n_back - age) * dt  # the estimate was valid `age` steps before now
        acc0 = a0[b] + j[b] * t0
        tau = age * dt
        want_p = p0[b] + v0[b] * tau + acc0 * tau**2 / 2 + j[b] * tau**3 / 6
        want_v = v0[b] + acc0 * tau + j[b] * tau**2 / 2
        np.testing.assert_allclose(pos[b], want_p, rtol=0, atol=1e-13)
        np.testing.assert_allclose(vel[b], want_v, rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="within the 7 steps"):
        carry_estimate(p0, v0, hist.recent(), np.array([8, 0, 0]), dt)


def test_delay_line_hands_each_vehicle_its_newest_answer_and_counts_the_overtaken() -> None:
    delays = np.zeros((2, 6, 2), dtype=np.int64)
    delays[1, :, 0] = [3, 1, 0, 0, 0, 0]  # vehicle 1: step 0's answer overtaken by step 1's
    line = DelayLine(LatencySpec(10.0, compensate=False), delays, np.zeros((2, 3)), 0.01)
    seen = []
    for k in range(5):
        ref = np.full((2, 5, 3), float(k))
        line.send_down(k, ref, ref[:, 0], ref[:, 1])
        got, _, _ = line.flown(k, np.zeros((2, 2, 3)))
        seen.append((got[0, 0, 0], got[1, 0, 0]))
    assert seen == [(0, 0), (0, 1), (2, 2), (3, 3), (4, 4)]  # 0: its launch hold
    assert line.stale_answers == 1


# --- the closed loop --------------------------------------------------------------------------


def _run(sc, traj, **kw):
    return run_mission(sc, traj, record=True, **kw)


def test_the_default_history_covers_the_longest_delay_and_a_short_one_is_refused(
    scenario, trajectory
) -> None:
    long = with_latency(scenario, LatencySpec(250.0, 50.0))
    assert long.latency.history_steps(long.dt_s) == 31  # 300 ms + one step
    run = run_mission(long, make_plan(long, 2.0).trajectory, record=False)
    assert run.latency["late_dropped"] == 0 and run.latency["late_applied"] > 0
    assert scenario.latency.fusion_history_steps(scenario.dt_s, realtime=True) == 20
    with pytest.raises(ScenarioError, match="latency.history_ms = 100.0: must cover"):
        parse_scenario(
            scenario.text
            + "\n[latency]\none_way_ms = 100.0\njitter_ms = 20.0\nhistory_ms = 100.0\n",
            "<t>",
        )


@pytest.fixture(scope="module")
def latency_runs(scenario, trajectory):
    spec = dict(one_way_ms=40.0, jitter_ms=8.0)
    runs = {
        c: _run(with_latency(scenario, LatencySpec(**spec, compensate=c)), trajectory)
        for c in (True, False)
    }
    return runs, _run(scenario, trajectory)


def test_compensation_keeps_tracking_near_the_loop_without_latency(latency_runs) -> None:
    runs, none = latency_runs
    err = {c: r.series.tracking_error_m.max() for c, r in runs.items()}
    est = {c: r.series.estimation_error_m.max() for c, r in runs.items()}
    base = none.series.tracking_error_m.max()
    assert err[True] < 1.25 * base < err[False]  # 40 ms each way costs the raw loop dearly
    assert est[True] < est[False]
    assert runs[True].steps_run == runs[False].steps_run == none.steps_run


def test_latency_accounting_matches_the_drawn_delays(scenario, latency_runs) -> None:
    run = latency_runs[0][True]
    lat = run.latency
    up, down = delay_steps(LatencySpec(40.0, 8.0), scenario.dt_s, scenario.seed, run.n_steps, 8)
    arrive = np.arange(run.n_steps)[:, None] + up
    # every measurement that reached the fusion center before the run ended and came late
    assert lat["late_applied"] == int(((up > 0) & (arrive < run.steps_run)).sum())
    assert lat["late_dropped"] == 0  # 48 ms at most, inside the 200 ms history
    assert lat["uplink_steps_max"] == up.max() and lat["downlink_steps_max"] == down.max()
    assert lat["history_steps"] == 20
    assert latency_runs[0][False].latency["late_applied"] == 0


def test_both_vehicle_backends_agree_under_latency(scenario, trajectory) -> None:
    sc = with_latency(scenario, LatencySpec(20.0, 6.0))
    traj = make_plan(sc, 3.0).trajectory
    a = run_mission(sc, traj, backend="numba")
    b = run_mission(sc, traj, backend="numpy")
    np.testing.assert_allclose(a.series.pos_true_m, b.series.pos_true_m, rtol=0, atol=1e-9)
    assert a.latency == b.latency


# --- bad input --------------------------------------------------------------------------------


def test_latency_table_errors_name_the_key(scenario) -> None:
    base = scenario.text
    for body, key in (
        ("one_way_ms = -1.0", "latency.one_way_ms = -1.0"),
        ("jitter_ms = 5000.0", "latency.jitter_ms = 5000.0"),
        ("compensate = 1", "latency.compensate = 1"),
        ("delay_ms = 3.0", "unknown key 'latency.delay_ms'"),
    ):
        with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
            parse_scenario(base + f"\n[latency]\n{body}\n", "<t>")
    with_table = parse_scenario(base + "\n[latency]\none_way_ms = 5.0\n", "<t>")
    with pytest.raises(ScenarioError, match="own \\[latency\\] table"):
        with_latency(with_table, LatencySpec(1.0))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["plan", "--no-latency-compensation"], "add --latency-ms"),
        (["run", "--clock", "realtime", "--latency-ms", "20", "--no-log"], "--link-faults"),
        (["run", "--engine", "fast", "--latency-ms", "-3"], "--latency-ms"),
        (["plan", "--latency-ms", "2000"], "at most 1000 ms"),
    ],
)
def test_latency_flags_refuse_what_cannot_be_flown(argv, message, capsys) -> None:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own refusals
        code = exc.code
    assert code == 2
    assert message in capsys.readouterr().err


def test_real_time_refuses_a_latency_model_and_says_how_to_delay_its_links(scenario, trajectory):
    from gcs.sitl.fusion_process import FusionCenterProcess

    late = with_latency(scenario, LatencySpec(20.0, 5.0))
    with pytest.raises(MqsError, match="latency=0.015,jitter=0.01"):
        FusionCenterProcess(late, trajectory, clock="realtime")
    FusionCenterProcess(late, trajectory).close()  # lockstep models it


# --- real time: the SITL's own latency ------------------------------------------------------


def test_a_realtime_fusion_center_filters_a_late_frame_at_its_own_step(scenario, trajectory):
    """The real-time inbox hands a frame of a step already filtered to the history: the
    estimate then equals one that had the frame on time; a frame older than the history,
    and one whose rows are in already, are counted apart."""
    from gcs.sitl.fusion_process import FusionCenterProcess
    from gcs.sitl.realtime import StepInbox
    from mavwire import codec
    from mavwire.domain import LeaderMeasurement
    from mavwire.endpoint import UdpEndpoint
    from mavwire.link import Link

    fc = FusionCenterProcess(scenario, trajectory, clock="realtime")
    ref = FusionCenter(scenario, trajectory, fc.n_steps)
    assert fc.fusion.history_steps == 20  # the default 200 ms at 10 ms steps
    try:
        with UdpEndpoint() as ep:
            leader = Link(ep, 1, 1, None)
            values = np.arange(12.0).reshape(4, 3)

            def frame(step: int):
                m = LeaderMeasurement(1, step * fc.dt_us, scenario.measured_orders, values)
                data = leader.pack(codec.encode_leader_measurement(m))
                return fc.link.parse_datagram(data, ("127.0.0.1", 1))

            inbox = StepInbox(fc)
            for k in range(30):
                if k != 25:
                    inbox.route(frame(k), k)
                y, mask = inbox.arrays(k)
                fc.fusion.step(k, y, mask)
                ref.step(k, *_leader_only(ref, k, values, scenario))
                inbox.done(k)
            inbox.route(frame(25), 30)  # five steps late: filtered at step 25
            inbox.route(frame(25), 30)  # and again: its row is in
            inbox.route(frame(3), 30)  # 27 steps late: beyond the history
            y, mask = inbox.arrays(30)
            got = fc.fusion.step(30, y, mask)
            want = ref.step(30, *ref.empty_measurements())
        ls = fc.links[1]
        assert (ls.late_applied, ls.duplicate, ls.late) == (1, 1, 1)
        assert np.array_equal(got.estimate, want.estimate)
        assert fc.fusion.steps_refiltered == 5
    finally:
        fc.close()


def _leader_only(fc: FusionCenter, k: int, values: np.ndarray, sc) -> tuple:
    """Step k's (y, mask) with leader 1's measurement `values` (orders, axes) alone."""
    y, mask = fc.empty_measurements()
    fc.put(y, mask, 0, values[:, None, :])
    return y, mask


def test_a_realtime_vehicle_carries_its_late_estimate_by_dead_reckoning(scenario) -> None:
    from vehicle_sim.process import VehicleConfig, VehicleProcess

    kw = dict(
        agent_id=1, n_agents=8, in_neighbour_ids=(), out_neighbour_ids=(),
        params=scenario.quad, gains=scenario.gains, yaw_gains=scenario.yaw_gains,
        snap_feedforward=False, dt_s=scenario.dt_s, orders=scenario.measured_orders,
        measurement_sigma=0.1, disturbance_sigma_m_s2=0.1, seed=1, start_pos_m=(0.0, 0.0, 1.0),
        gcs_addr=("127.0.0.1", 1), truth_addrs={1: ("127.0.0.1", 0)}, clock="realtime",
    )  # fmt: skip
    flown = {}
    for comp in (True, False):
        v = VehicleProcess(VehicleConfig(**kw, latency_compensation=comp))
        try:
            st, dt_us = v.st, v.dt_us
            rng = np.random.default_rng(0)
            acc_jerk = rng.normal(size=(6, 1, 2, 3))
            for row in acc_jerk:
                v.inertial.push(row)
            st.ref = rng.normal(size=(5, 3))
            st.ref_t_us = st.est_t_us = 4 * dt_us  # valid two steps before step 6
            st.fb_pos_m, st.fb_vel_m_s = rng.normal(size=3), rng.normal(size=3)
            flown[comp] = v._rt_flown(6 * dt_us)
            if comp:
                pos, vel = carry_estimate(
                    st.fb_pos_m[None], st.fb_vel_m_s[None], acc_jerk, np.array([2]),
                    scenario.dt_s,
                )  # fmt: skip
                assert np.array_equal(flown[comp][1], pos[0])
                assert np.array_equal(flown[comp][2], vel[0])
                assert np.array_equal(flown[comp][0], taylor(st.ref, 2 * scenario.dt_s))
            else:
                assert flown[comp][0] is st.ref and flown[comp][1] is st.fb_pos_m
        finally:
            v.link.close()
            v.truth_link.close()


# --- the log of a run with latency replays bit for bit ----------------------------------------


@pytest.mark.parametrize("compensate", [True, False])
def test_a_latency_run_replays_from_its_log_bit_for_bit(scenario, tmp_path, compensate):
    from gcs.logbook.engine_observer import run_logged
    from gcs.logbook.replay import replay

    sc = with_latency(scenario, LatencySpec(30.0, 10.0, compensate))
    traj = make_plan(sc, 3.0).trajectory
    path = tmp_path / "late.mcap"
    run = run_logged(sc, traj, path, decode=())
    assert run.latency["compensate"] is compensate
    rep = replay(path)
    assert rep.steps == rep.steps_compared == run.steps_run
    assert rep.bit_exact, (rep.first_diff_step, rep.max_abs_diff)


# --- the lockstep SITL with the same latency ---------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("compensate", [True, False])
def test_lockstep_sitl_with_latency_equals_the_engine(scenario, compensate, tmp_path) -> None:
    """The fusion center delays measurements and answers by the engine's own seeded whole
    steps; vehicles carry late answers themselves: the runs agree to 1e-9, and the log of
    the SITL run replays bit for bit."""
    from gcs.logbook.replay import replay
    from gcs.sitl.launcher import launch_sitl

    class Collect:
        def __init__(self) -> None:
            self.est, self.truth = [], []

        def on_step(self, data) -> None:
            self.est.append(data.fusion.estimate)
            self.truth.append(data.truth)

    sc = with_latency(scenario, LatencySpec(25.0, 10.0, compensate))
    traj = make_plan(sc, 4.0).trajectory
    seen = Collect()
    run = run_mission(sc, traj, observers=[seen])
    log = tmp_path / "late.mcap"
    out = launch_sitl(sc, 4.0, key=None, timeout_s=240, log_path=log)
    est, truth = np.array(seen.est), np.array(seen.truth)
    assert out.estimates.shape == est.shape
    assert np.abs(out.estimates - est).max() <= 1e-9 * np.abs(est).max()
    from mavwire.codec import to_wire_precision

    assert np.abs(out.truth - to_wire_precision(truth)).max() <= 1e-9 * np.abs(truth).max()
    assert out.summary["run"]["feasible"] == run.feasible
    assert out.summary["run"]["latency"] == run.latency  # the same draws, the same handling
    rep = replay(log)
    assert rep.steps_compared == len(est) and rep.bit_exact
