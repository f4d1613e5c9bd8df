"""RunLog + EngineLogObserver on a short in-process run: count for count, bit-exact, complete."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest
from engine_scenarios import short_scenario

from gcs.logbook import open_log, topics
from gcs.logbook.encoding import decode_array
from gcs.logbook.engine_observer import EngineLogObserver, run_logged
from gcs.logbook.inspect import frame_headers, message_name
from gcs.logbook.runlog import RunLog, decode_due, decode_stride
from gcs.logbook.topics import Direction
from gcs.planning.plan import plan_for_time, plan_path


class _Sent:
    """Records the datagrams of the codec path (`EngineLogObserver(batch=False)`): what the
    fusion center would have sent and received; everything else it is handed is dropped."""

    def __init__(self):
        self.sent: list[tuple[Direction, int, bytes, int]] = []

    def datagram(self, direction, sysid, data, t_sim_ns, t_wall_ns=None):
        self.sent.append((direction, sysid, data, t_sim_ns))

    def __getattr__(self, name):
        return lambda *a, **k: None


@pytest.fixture(
    scope="module",
    params=[(True, None), (True, ()), (False, None), (False, (Direction.IN,))],
    ids=["offload", "offload-framed-by-writer", "in-process", "in-process-in-framed-here"],
)
def logged_run(request, tmp_path_factory):
    """A short logged run (the writer in a child process or not; the datagrams framed in the
    engine's process or the writer's), with every datagram of the same run as the codec path
    frames it, one at a time, beside it."""
    offload, frame_here = request.param
    sc = short_scenario()
    path_plan = plan_path(sc)
    traj = plan_for_time(path_plan, sc, 8.0).trajectory
    ref = _Sent()
    path = tmp_path_factory.mktemp("runlog") / "run.mcap"
    result = run_logged(
        sc,
        traj,
        path,
        waypoints_m=path_plan.waypoints_m,
        argv=("test",),
        offload=offload,
        frame_here=frame_here,
        observers=[EngineLogObserver(ref, sc, batch=False)],
    )
    return sc, result, path, ref.sent


def test_every_datagram_is_in_the_log_exactly_once_bit_exact(logged_run):
    sc, result, path, sent = logged_run
    n = sc.n_agents
    # per step: one datagram in and one out per vehicle, plus the tick of step 0 to each
    assert len(sent) == result.steps_run * 2 * n + n
    with open_log(path) as log:
        logged = []
        for t in log.topics():
            key = topics.parse_datagram_topic(t)
            if key is None:
                continue
            for _s, _c, msg in log._iter([t]):
                logged.append((key[0], key[1], msg.data, msg.log_time))
        stats = log.statistics()
    assert collections.Counter(logged) == collections.Counter(sent)
    for d in (Direction.IN, Direction.OUT):
        for sysid in range(1, n + 1):
            want = sum(1 for s in sent if s[0] == d and s[1] == sysid)
            assert stats.channel_message_counts[topics.datagram_topic(d, sysid)] == want


def _decoded_steps(sc):
    """Whether a datagram of sim time t is decoded: every `decode_stride(Δt)`-th step."""
    cadence = (int(round(sc.dt_s * 1e9)), decode_stride(sc.dt_s))
    return lambda t_sim_ns: decode_due(cadence, t_sim_ns)


def test_decoded_topics_hold_every_frame_of_the_decoded_steps(logged_run):
    sc, result, path, sent = logged_run
    assert decode_stride(sc.dt_s) == 4  # Δt = 10 ms: 25 Hz, within DECODED_RATE_HZ
    due = _decoded_steps(sc)
    frames = collections.Counter()
    for d, sysid, data, t in sent:
        if not due(t):
            continue
        for msgid, _src, _comp, _seq in frame_headers(data):
            frames[topics.decoded_topic(d, sysid, message_name(msgid))] += 1
    with open_log(path) as log:
        counts = log.statistics().channel_message_counts
    decoded = {t: c for t, c in counts.items() if t.startswith(topics.DECODED_PREFIX)}
    assert decoded == dict(frames)
    # the vehicle's datagram is its measurement frames then the ack; ours ends with the tick
    leader_in = [s for s in sent if s[0] == Direction.IN and s[1] == 1][0]
    names = [message_name(h[0]) for h in frame_headers(leader_in[2])]
    assert names == ["LOCAL_POSITION_NED", "MQS_LEADER_HIGHER_ORDER", "MQS_TICK_ACK"]
    follower_in = [s for s in sent if s[0] == Direction.IN and s[1] == 4][0]
    names = [message_name(h[0]) for h in frame_headers(follower_in[2])]
    assert names == ["MQS_RELATIVE_STATE"] * len(sc.graph.in_neighbours[3]) + ["MQS_TICK_ACK"]


def test_estimates_are_logged_exactly_once_per_step(logged_run):
    sc, result, path, _sent = logged_run
    with open_log(path) as log:
        recs = list(log.json(topics.ESTIMATE))
        meta = log.metadata()
    assert [r.obj["step"] for r in recs] == list(range(result.steps_run))
    assert [r.t_sim_ns for r in recs] == [k * 10_000_000 for k in range(result.steps_run)]
    pos = np.stack([decode_array(r.obj["x"])[:, 0, :].T for r in recs])
    # the engine's own record of the estimated positions, bit for bit
    assert np.array_equal(pos, result.series.pos_est_m)
    assert meta["mqs.plan"]["total_time_s"] == repr(8.0)
    assert meta["mqs.run"]["engine"] == "fast"


def test_truth_result_and_plan_are_logged(logged_run):
    sc, result, path, _sent = logged_run
    with open_log(path) as log:
        truth = list(log.json(topics.TRUTH_SWARM))
        res = [r.obj for r in log.json(topics.RUN_RESULT)]
        safety = [r.obj for r in log.json(topics.SAFETY)]
        plan = [r.obj for r in log.json(topics.PLAN)]
    assert len(truth) == result.steps_run
    pos = np.stack([decode_array(r.obj["derivs"])[:, 0, :] for r in truth])
    assert np.array_equal(pos, result.series.pos_true_m)
    assert res[0]["steps_run"] == result.steps_run
    with open_log(path) as log:
        steps = [r.obj for r in log.json(topics.SAFETY_STEP)]
    track = np.stack([decode_array(r["tracking_error_m"]) for r in steps])
    np.testing.assert_allclose(track, result.series.tracking_error_m, rtol=1e-12, atol=0)
    sep = np.array([decode_array(r["min_separation_m"])[0] for r in steps])
    np.testing.assert_allclose(sep, result.series.min_separation_m, rtol=1e-12, atol=0)
    rotor = np.stack([decode_array(r["max_rotor_speed_rad_s"]) for r in steps])
    assert np.array_equal(rotor, result.series.rotor_speed_rad_s.max(axis=2))
    # JSON has no inf: the obstacle-free scenario's infinite clearance is logged as null
    want = {k: (None if v == float("inf") else v) for k, v in result.safety.items()}
    assert safety[0]["safety"] == json.loads(json.dumps(want))
    assert plan[0]["total_time_s"] == 8.0 and len(plan[0]["waypoints_m"]) >= 2


def test_bad_datagram_calls_name_the_field(tmp_path):
    from gcs.errors import LogError

    with RunLog(tmp_path / "x.mcap") as log:
        with pytest.raises(LogError, match="direction"):
            log.datagram("in", 1, b"\xfd", 0)
        with pytest.raises(LogError, match="sysid 300"):
            log.datagram(Direction.IN, 300, b"\xfd", 0)
        with pytest.raises(LogError, match="t_sim_ns -1"):
            log.datagram(Direction.IN, 1, b"\xfd", -1)
        with pytest.raises(LogError, match="must be bytes"):
            log.datagram(Direction.IN, 1, "text", 0)
    with pytest.raises(LogError, match="closed"):
        log.datagram(Direction.IN, 1, b"\xfd", 0)


def test_a_bad_bound_on_pending_batches_is_refused(tmp_path):
    from gcs.errors import LogError

    with pytest.raises(LogError, match="max_pending 0"):
        RunLog(tmp_path / "x.mcap", offload=True, max_pending=0)
    assert not (tmp_path / "x.mcap").exists()


def test_the_official_reader_reads_the_log_and_its_decoded_frames_fit_their_schemas(logged_run):
    from mcap.reader import make_reader
    from test_log_mavjson import _conforms

    sc, result, path, sent = logged_run
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counted: collections.Counter = collections.Counter()
        checked: set[str] = set()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            counted[channel.id] += 1
            if channel.topic.startswith(topics.DECODED_PREFIX) and counted[channel.id] <= 3:
                assert schema.encoding == topics.JSONSCHEMA_ENCODING
                assert _conforms(json.loads(message.data), json.loads(schema.data))
                checked.add(channel.topic)
    st = summary.statistics
    assert dict(st.channel_message_counts) == dict(counted)
    assert st.message_count == sum(counted.values())
    due = _decoded_steps(sc)
    n_frames = sum(len(frame_headers(d)) for _d, _s, d, t in sent if due(t))
    decoded = sum(c for cid, c in counted.items() if cid in summary.channels
                  and summary.channels[cid].topic.startswith(topics.DECODED_PREFIX))  # fmt: skip
    assert decoded == n_frames and len(checked) >= 2 * sc.n_agents


def test_where_the_frames_are_built_does_not_change_the_log(tmp_path):
    """Framed (and decoded) in the engine's process or by the writer child, raw frames only or
    decoded: the same messages on the same topics, in the same order, with the same log times."""
    sc = short_scenario()
    traj = plan_for_time(plan_path(sc), sc, 3.0).trajectory

    def messages(frame_here, decode, decode_here=None):
        path = tmp_path / f"{len(frame_here)}-{decode is None}-{decode_here}.mcap"
        run_logged(sc, traj, path, offload=True, frame_here=frame_here, decode=decode,
                   decode_here=decode_here)  # fmt: skip
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            return [
                (ch.topic, m.log_time, m.sequence, m.data)
                for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)
                if ch.topic != topics.RUN_RESULT  # its wall times differ
            ]

    for decode in (None, ("ODOMETRY", "MQS_TICK_ACK")):
        here = messages((Direction.IN, Direction.OUT), decode)
        assert messages((), decode) == here
        # framed here, the outbound frames decoded by the writer from their bytes
        assert messages((Direction.IN, Direction.OUT), decode, (Direction.IN,)) == here
        decoded = {t.split("/")[-1] for t, *_ in here if t.startswith(topics.DECODED_PREFIX)}
        assert decoded == (set(decode) if decode else decoded) and len(decoded) >= 2
