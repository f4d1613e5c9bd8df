"""Losing and regaining vehicles (gcs.membership): re-selection among the living, the filter
re-formed, a lost leader's policy, a vehicle taken back, and `[[faults]]` flown the same by
the in-process engine and the lockstep SITL."""

from __future__ import annotations

import re

import numpy as np
import pytest
from engine_scenarios import edited_default

from estimator.filters import make_filter
from estimator.graph import build_graph
from estimator.kalman import FilterSettings
from estimator.network import build_network
from gcs.engine import run_mission
from gcs.fusion import FusionCenter
from gcs.membership import compose_reference, warp_to_stop
from gcs.planning.plan import make_plan
from gcs.scenario import ScenarioError, load_scenario, parse_scenario
from mavwire import codec
from mavwire.domain import Neighbours
from mavwire.errors import WireError
from mavwire.generated import mqs as mav

T_S = 12.0


def faulted(*faults: str, membership: str = "", settle_s: float | None = 0.0) -> str:
    """The short test scenario's text with `[membership]` lines and `[[faults]]` entries, each
    given as its TOML lines (e.g. 'kind = "vehicle_loss"\\nagent = 6\\nt_s = 4.0')."""
    text = edited_default(settle_s=settle_s)
    for line in filter(None, membership.splitlines()):  # into the default's [membership]
        key = line.split("=", 1)[0].strip()
        text, n = re.subn(rf"(?m)^{key} = .*$", line, text)
        if not n:
            text = text.replace("[membership]\n", f"[membership]\n{line}\n", 1)
    for f in faults:
        text += f"\n[[faults]]\n{f}\n"
    return text


def loss(agent: int, t_s: float) -> str:
    return f'kind = "vehicle_loss"\nagent = {agent}\nt_s = {t_s}'


def cut(agent: int, t_s: float, duration_s: float) -> str:
    return f'kind = "link_cut"\nagent = {agent}\nt_s = {t_s}\nduration_s = {duration_s}'


def fly(text: str, t_s: float = T_S, **kwargs):
    sc = parse_scenario(text, "<test>")
    return sc, run_mission(sc, make_plan(sc, t_s).trajectory, **kwargs)


# --- re-selection ---------------------------------------------------------------------------


def _nearest_living(ref, i, alive, n):
    d = np.linalg.norm(ref - ref[i], axis=1)
    d[i] = np.inf
    d[~alive] = np.inf
    order = np.lexsort((np.arange(len(ref)), d))
    return tuple(int(j) for j in order[:n] if np.isfinite(d[j]))


def test_proximity_reselects_each_survivors_nearest_living_agents():
    g = load_scenario(None).graph
    alive = np.ones(g.n_agents, dtype=bool)
    alive[5] = False  # agent 6
    new = g.among(alive)
    for i in range(3, g.n_agents):
        if alive[i]:
            assert new.in_neighbours[i] == _nearest_living(g.ref_xy_m, i, alive, 3)
        else:
            assert new.in_neighbours[i] == ()
    assert all(5 not in (i, j) for i, j in new.edges)
    assert new.unanchored == () and new.absent == frozenset({5})
    assert new.n_rows == 3 + 3 * 4  # five followers less one, three rows each
    # everybody alive again: the start's graph
    assert g.among(np.ones(g.n_agents, dtype=bool)).in_neighbours == g.in_neighbours


def test_a_table_keeps_its_living_members_and_tops_up_with_the_nearest():
    ref = load_scenario(None).ref_xy_m
    table = {3: [4, 6, 0], 4: [3, 5, 6], 5: [4, 1, 6], 6: [7, 3, 4], 7: [6, 2, 5]}
    g = build_graph(ref, table)
    alive = np.ones(8, dtype=bool)
    alive[6] = False  # agent 7, in four of the sets
    new = g.among(alive)
    for i, members in table.items():
        if i == 6:
            continue
        kept = [j for j in members if j != 6]
        assert list(new.in_neighbours[i][: len(kept)]) == kept
        assert len(new.in_neighbours[i]) == 3 and 6 not in new.in_neighbours[i]
        extra = [j for j in new.in_neighbours[i] if j not in kept]
        nearest = [j for j in _nearest_living(ref, i, alive, 7) if j not in kept]
        assert extra == nearest[: len(extra)]


def test_reselection_repairs_a_cluster_left_without_a_leader():
    # followers 4..7 sit far off to one side: their nearest living agents are each other once
    # follower 8, their one link to the leaders, is gone
    ref = np.array([[0, 0], [10, 0], [5, 8], [40, 0], [41, 0], [40, 1], [41, 1], [20, 0.5]])
    table = {3: [4, 5, 7], 4: [3, 5, 6], 5: [3, 4, 6], 6: [4, 5, 3], 7: [1, 0, 2]}
    g = build_graph(ref, table)
    alive = np.ones(8, dtype=bool)
    alive[7] = False
    shrunk = g.among(alive, reselect=False)
    assert set(shrunk.unanchored) == {3, 4, 5, 6}  # the paper's fixed graph loses them
    new = g.among(alive)
    assert new.unanchored == ()
    # one swap did it: the lowest unanchored follower measures its nearest leader instead of
    # its farthest in-neighbour
    assert new.in_neighbours[3] == (4, 5, 1)


def test_no_living_leader_leaves_the_survivors_unanchored_without_failing():
    g = load_scenario(None).graph
    alive = np.ones(8, dtype=bool)
    alive[:3] = False
    new = g.among(alive)
    assert set(new.unanchored) == {3, 4, 5, 6, 7}


# --- the filter re-formed -------------------------------------------------------------------


@pytest.mark.parametrize("form", ["axis", "full"])
def test_a_remodelled_filter_keeps_its_state_and_steps_as_one_built_on_the_new_graph(form):
    sc = load_scenario(None)
    settings = FilterSettings(form=form)
    model = build_network(sc.formation, sc.graph, sc.gains, sc.measured_orders)
    rng = np.random.default_rng(1)
    x0 = rng.normal(size=(3, 4, 8))
    f = make_filter(model, sc.dt_s, settings, x0)
    lead = rng.normal(size=(3, 5, 3))
    for _ in range(3):
        f.step(lead, rng.normal(size=(3, 4, sc.graph.n_rows)))
    alive = np.ones(8, dtype=bool)
    alive[5] = False
    new_model = build_network(sc.formation, sc.graph.among(alive), sc.gains, sc.measured_orders)
    g = f.remodel(new_model)
    np.testing.assert_array_equal(g.x, f.x)
    np.testing.assert_array_equal(g.p_post, f.p_post)
    ref = make_filter(new_model, sc.dt_s, settings, f.x)
    ref.p_post, ref.p_prior = f.p_post.copy(), f.p_prior.copy()
    y = rng.normal(size=(3, 4, new_model.graph.n_rows))
    np.testing.assert_array_equal(g.step(lead, y), ref.step(lead, y))


def test_forgetting_an_agent_uncouples_it_and_lets_its_next_measurement_decide():
    sc = load_scenario(None)
    model = build_network(sc.formation, sc.graph, sc.gains, sc.measured_orders)
    x0 = np.zeros((3, 4, 8))
    f = make_filter(model, sc.dt_s, FilterSettings(), x0)
    y = np.zeros((3, 4, sc.graph.n_rows))
    f.step(None, y)
    f.forget_agent(1, 100.0)  # leader 2
    idx = np.arange(4) * 8 + 1
    p = f.p_post
    assert np.all(p[np.ix_(idx, idx)] == 1e4 * np.eye(4))
    others = np.setdiff1d(np.arange(32), idx)
    assert not p[np.ix_(idx, others)].any()
    y[:, 0, 1] = [50.0, -20.0, 7.0]  # its GPS says it is 54 m away; nobody else measures it
    mask = np.array([not (r >= 3 and 1 in sc.graph.edges[r - 3]) for r in range(sc.graph.n_rows)])
    x = f.step(None, y, mask)
    np.testing.assert_allclose(x[:, 0, 1], [50.0, -20.0, 7.0], atol=1e-3)


# --- the fusion center's bookkeeping --------------------------------------------------------


def _fusion(text: str):
    sc = parse_scenario(text, "<test>")
    traj = make_plan(sc, T_S).trajectory
    return sc, FusionCenter(sc, traj, 200)


def test_a_vehicle_is_lost_after_exactly_its_timeout_and_answered_again_once_measured():
    sc, fc = _fusion(faulted(membership="loss_timeout_steps = 5"))
    heard = np.ones(8, dtype=bool)
    y, mask = fc.empty_measurements()
    full = np.ones(fc.n_rows, dtype=bool)
    for k in range(3):
        fc.step(k, y, full, heard=heard)
    heard[5] = False
    for k in range(3, 7):
        fc.step(k, y, full, heard=heard)
        assert fc.alive[5] and not fc.changes
    fc.step(7, y, full, heard=heard)  # the fifth silent step
    (c,) = fc.changes
    assert (c.kind, c.agent_id, c.step) == ("lost", 6, 7)
    assert c.reselected == {5: ((4, 6, 7), (4, 7, 8)), 8: ((7, 3, 6), (7, 3, 5))}
    assert fc.n_rows == 15 and not fc.answered[5]
    heard[5] = True
    y, mask = fc.empty_measurements()
    fc.step(8, y, np.ones(fc.n_rows, dtype=bool), heard=heard)  # heard: taken back
    assert fc.alive[5] and not fc.answered[5] and len(fc.changes) == 1
    y, mask = fc.empty_measurements()
    mask[:] = True
    mask[fc.rows[5]] = False  # its rows not in yet: still waiting
    fc.step(9, y, mask, heard=heard)
    assert not fc.answered[5]
    fc.step(10, y, np.ones(fc.n_rows, dtype=bool), heard=heard)
    assert fc.answered[5] and fc.changes[-1].kind == "rejoined" and fc.changes[-1].step == 10
    assert fc.graph.in_neighbours == sc.graph.in_neighbours


# --- a lost leader --------------------------------------------------------------------------


def test_the_hold_warp_is_smooth_and_stops_half_its_duration_on():
    t = np.linspace(9.0, 20.0, 11001)
    s = warp_to_stop(t, 10.0, 4.0)
    dt = t[1] - t[0]
    for order in range(1, 5):  # each derivative is the slope of the one before
        slope = np.gradient(s[:, order - 1], dt)
        np.testing.assert_allclose(slope[5:-5], s[5:-5, order], atol=2e-4 * 10**order)
    assert s[0, 0] == 9.0 and s[-1, 0] == pytest.approx(12.0)
    assert np.all(s[t <= 10.0, 1] == 1.0) and np.all(s[t >= 14.0, 1:] == 0.0)


def test_the_warped_reference_is_the_time_derivative_of_the_plan_at_warped_time():
    sc = load_scenario(None)
    traj = make_plan(sc, 50.0).trajectory
    t = np.linspace(20.0, 26.0, 6001)
    s = warp_to_stop(t, 21.0, 3.0)
    r = compose_reference(traj.leader_reference_many(s[:, 0]), s)
    dt = t[1] - t[0]
    for order in range(1, 5):
        slope = np.gradient(r[:, :, order - 1], dt, axis=0)
        scale = np.abs(r[:, :, order]).max() + 1e-3
        np.testing.assert_allclose(slope[5:-5], r[5:-5, :, order], atol=2e-3 * scale)


@pytest.mark.parametrize("policy", ["hold", "continue"])
def test_a_lost_leader_is_replaced_by_its_plan_and_the_policy_decides_the_rest(policy):
    sc, run = fly(faulted(loss(2, 4.0), membership=f'lost_leader = "{policy}"', settle_s=6.0))
    (c,) = run.changes
    assert (c["kind"], c["agent_id"], c["policy"]) == ("lost", 2, policy)
    assert c["unanchored"] == []
    assert run.feasible and run.steps_run == run.n_steps  # every survivor within δ
    s = run.series
    traj = make_plan(sc, T_S).trajectory
    goal = np.einsum("nl,al->na", sc.formation.H, traj.leader_reference(T_S)[:, 0, :])
    speed = np.linalg.norm(np.diff(s.pos_desired_m, axis=0), axis=2).max(axis=1) / sc.dt_s
    if policy == "hold":  # at rest along the path, short of the goal
        after = int(round((c["t_s"] + sc.membership.hold_stop_s) / sc.dt_s)) + 1
        assert speed[after:].max() < 1e-9
        assert np.linalg.norm(s.pos_desired_m[-1] - goal, axis=1).min() > 1.0
    else:  # on to the goal
        np.testing.assert_allclose(s.pos_desired_m[-1], goal, atol=1e-9)


# --- the engine: both backends, a cut and its rejoin ----------------------------------------


def test_both_vehicle_backends_fly_the_same_faults():
    text = faulted(loss(6, 4.0), cut(2, 6.0, 0.5))
    _, a = fly(text, backend="numba")
    _, b = fly(text, backend="numpy")
    assert a.changes == b.changes and len(a.changes) == 3
    np.testing.assert_allclose(a.series.pos_est_m, b.series.pos_est_m, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.series.pos_true_m, b.series.pos_true_m, rtol=0, atol=1e-9)


def test_after_a_two_second_cut_the_estimate_recovers_within_two_seconds():
    sc, run = fly(faulted(cut(6, 4.0, 2.0)))
    lost, back = run.changes
    assert (lost["kind"], back["kind"]) == ("lost", "rejoined")
    assert lost["step"] == 400 + sc.membership.loss_timeout_steps - 1
    assert back["step"] == 601  # heard at 6.00 s, its first measurement in at 6.01 s
    s = run.series
    err = s.estimation_error_m[:, 5]
    pre = np.sqrt(np.mean(err[(s.t_s > 1.0) & (s.t_s < 4.0)] ** 2))
    window = (s.t_s >= back["t_s"]) & (s.t_s < back["t_s"] + 2.0)
    late = (s.t_s >= back["t_s"] + 0.1) & (s.t_s < back["t_s"] + 2.0)
    assert np.sqrt(np.mean(err[late] ** 2)) < 2 * pre
    assert err[window][-100:].max() < 4 * pre
    # its rows are back in the graph it had
    assert back["reselected"] == {"5": [[4, 7, 8], [4, 6, 7]], "8": [[7, 3, 5], [7, 3, 6]]}


def test_a_cut_shorter_than_the_timeout_loses_nobody():
    sc, run = fly(faulted(cut(6, 4.0, 0.1)))
    assert run.changes == []


# --- the scenario's keys ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "faults, membership, message",
    [
        (['kind = "crash"\nagent = 6\nt_s = 4.0'], "", "faults[0].kind"),
        ([loss(9, 4.0)], "", "faults[0].agent"),
        ([loss(6, 0.0)], "", "faults[0].t_s"),
        ([loss(6, 0.004)], "", "at least one step"),
        ([loss(6, 4.0) + "\nduration_s = 1.0"], "", "applies to kind"),
        (['kind = "link_cut"\nagent = 6\nt_s = 4.0'], "", "duration_s"),
        ([cut(6, 4.0, 2.0), cut(6, 5.0, 1.0)], "", "overlaps"),
        ([loss(6, 4.0), cut(6, 5.0, 1.0)], "", "overlaps"),
        ([], "loss_timeout_steps = 0", "membership.loss_timeout_steps"),
        ([], 'lost_leader = "promote"', "membership.lost_leader"),
        ([], "hold_stop_s = 0", "membership.hold_stop_s"),
        ([], "nope = 1", "membership.nope"),
    ],
)
def test_faults_and_membership_errors_name_the_key(faults, membership, message):
    with pytest.raises(ScenarioError, match=re.escape(message)):
        parse_scenario(faulted(*faults, membership=membership), "<test>")


def test_faults_with_latency_are_refused():
    text = faulted(loss(6, 4.0)) + "\n[latency]\none_way_ms = 20.0\n"
    with pytest.raises(ScenarioError, match="not modelled"):
        parse_scenario(text, "<test>")


def test_real_time_refuses_planned_faults():
    from gcs.errors import MqsError
    from gcs.sitl import refuse_for_clock

    sc = parse_scenario(faulted(loss(6, 4.0)), "<test>")
    refuse_for_clock(sc, "lockstep")
    with pytest.raises(MqsError, match="SIGKILL or SIGSTOP"):
        refuse_for_clock(sc, "realtime")


# --- the wire -------------------------------------------------------------------------------


def test_mq_neighbours_round_trips_through_pymavlink():
    m = mav.MAVLink(None, srcSystem=250, srcComponent=190)
    for nb in (Neighbours(6, 4_240_000, Neighbours.IN, (4, 7, 8)),
               Neighbours(3, 10, Neighbours.OUT, tuple(range(4, 36)))):  # fmt: skip
        data = codec.encode_neighbours(nb).pack(m)
        (msg,) = mav.MAVLink(None).parse_buffer(bytes(data))
        assert codec.decode_neighbours(msg) == nb


def test_mqs_neighbours_refuses_a_count_that_does_not_match_its_ids():
    msg = mav.MAVLink_mqs_neighbours_message(1, 6, 1, 0, 2, [4, 7, 8] + [0] * 29)
    with pytest.raises(WireError, match="count"):
        codec.decode_neighbours(msg)
    with pytest.raises(WireError, match="distinct"):
        Neighbours(6, 0, Neighbours.IN, (4, 6))
    with pytest.raises(WireError, match="at most 32"):
        Neighbours(1, 0, Neighbours.OUT, tuple(range(2, 40)))


# --- the lockstep SITL flies the same faults --------------------------------------------------


class _Collect:
    def __init__(self) -> None:
        self.est: list[np.ndarray] = []
        self.truth: list[np.ndarray] = []

    def on_step(self, data) -> None:
        self.est.append(data.fusion.estimate)
        self.truth.append(data.truth)


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_lockstep_sitl_flies_planned_faults_as_the_engine_and_its_log_replays(tmp_path):
    """A follower dies, a leader's radio is cut for two seconds and it is taken back, another
    follower's radio drops for less than the timeout: the SITL (processes killing themselves,
    the fusion center dropping a cut vehicle's datagrams) equals the engine to 1e-9, with the
    same losses, re-selections and rejoins; the leader's estimate is back within two seconds;
    and the log replays bit for bit."""
    from gcs.logbook.replay import replay
    from gcs.sitl.launcher import launch_sitl
    from mavwire.codec import to_wire_precision

    text = faulted(loss(6, 4.0), cut(2, 5.0, 2.0), cut(7, 8.0, 0.1))
    sc = parse_scenario(text, "<test>")
    seen = _Collect()
    run = run_mission(sc, make_plan(sc, T_S).trajectory, observers=[seen])
    assert [(c["kind"], c["agent_id"]) for c in run.changes] == [
        ("lost", 6), ("lost", 2), ("rejoined", 2)
    ]  # fmt: skip
    log = tmp_path / "faults.mcap"
    out = launch_sitl(sc, T_S, key=None, timeout_s=300, loss_timeout_s=1.0, log_path=log)
    got = out.summary["run"]
    est, truth = np.array(seen.est), np.array(seen.truth)
    assert out.estimates.shape == est.shape
    assert np.abs(out.estimates - est).max() <= 1e-9 * np.abs(est).max()
    live = ~np.isnan(out.truth)
    want = to_wire_precision(truth)
    assert np.abs(out.truth[live] - want[live]).max() <= 1e-9 * np.abs(truth).max()
    assert got["changes"] == run.changes and got["lost"] == [2, 6]
    assert got["feasible"] == run.feasible
    # the leader's own estimate in the SITL, against its truth: back within 2 s of its rejoin
    back = run.changes[-1]
    t = np.arange(len(est)) * sc.dt_s
    err = np.linalg.norm(out.estimates[:, :, 0, 1] - out.truth[:, 1, 0, :], axis=1)
    pre = np.sqrt(np.mean(err[(t > 1.0) & (t < 5.0)] ** 2))
    late = (t >= back["t_s"] + 0.1) & (t < back["t_s"] + 2.0)
    assert np.sqrt(np.mean(err[late] ** 2)) < 2 * pre
    rep = replay(log)
    assert rep.steps_compared == len(est) and rep.bit_exact, (rep.first_diff_step, rep.max_abs_diff)
    # the leader's loss held the formation: the log's view draws the held plan, as flown
    from gcs.viz.from_log import inputs_from_log

    series = inputs_from_log(log).series
    assert np.array_equal(series.pos_desired_m, run.series.pos_desired_m)
    assert np.array_equal(series.certificate_m, run.series.certificate_m)


def test_the_fixed_graph_gives_a_vehicle_taken_back_its_start_set():
    sc, run = fly(faulted(cut(6, 4.0, 1.0), membership="reselect = false"))
    lost, back = run.changes
    assert (lost["kind"], back["kind"]) == ("lost", "rejoined")
    assert back["reselected"] == {"5": [[4, 7], [4, 6, 7]], "8": [[7, 3], [7, 3, 6]]}


def test_a_vehicle_lost_twice_is_out_of_the_checks_only_while_it_is_lost():
    from gcs.safety import SafetyMonitor

    m = SafetyMonitor(3, 0.5, 750.0, 0.2, 2.0)
    m.note_change("lost", 2, 1.0)
    m.note_change("rejoined", 2, 2.0)
    m.note_change("lost", 2, 3.0)
    m.note_change("lost", 2, 3.5)  # already lost: the earlier time stands
    out = m.lost_mask(np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0]))
    assert out[:, 2].tolist() == [False, True, True, False, False, True, True]
    assert not out[:, :2].any()


def test_a_vehicle_that_dies_too_late_to_be_declared_lost_is_still_lost():
    sc, run = fly(faulted(loss(6, T_S - 0.05)))  # 5 steps before the end: never declared
    assert run.changes == [] and run.lost == [6]
