"""Foxglove (#22): every run's log carries the SDK's typed messages, equal to what the run
logged elsewhere; the live server sends the same to a WebSocket client; the shipped layout
plots what the log holds."""

from __future__ import annotations

import json
import os
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from engine_scenarios import edited_default, short_scenario
from foxglove import messages as fm
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from gcs.errors import MqsError
from gcs.foxglove.layout import LAYOUT_FILE, PLOTS, layout_json
from gcs.foxglove.live import FoxgloveLive
from gcs.foxglove.scene import METRICS_SCHEMA, agent_label, body_quaternions, foxglove_scene
from gcs.logbook import open_log, topics
from gcs.logbook.encoding import decode_array
from gcs.logbook.engine_observer import run_logged
from gcs.logbook.runlog import decode_stride
from gcs.planning.obstacles import Box, Cylinder
from gcs.planning.plan import plan_for_time, plan_path
from gcs.viz.cli import certificate_series
from vehicle_sim.attitude import rotation_columns

T_S = 8.0
TYPES = {
    topics.FOXGLOVE_AGENTS: fm.SceneUpdate,
    topics.FOXGLOVE_ESTIMATE: fm.SceneUpdate,
    topics.FOXGLOVE_DESIRED: fm.SceneUpdate,
    topics.FOXGLOVE_OBSTACLES: fm.SceneUpdate,
    topics.FOXGLOVE_PLAN: fm.SceneUpdate,
    topics.FOXGLOVE_TF: fm.FrameTransforms,
    topics.FOXGLOVE_POSES_TRUE: fm.PosesInFrame,
    topics.FOXGLOVE_POSES_ESTIMATE: fm.PosesInFrame,
}
GOAL = (25.0, 0.0, 10.0)  # short of the default's ridge: its obstacles stay in the scene


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """A short in-process run with the default scenario's boxes and cylinders, logged."""
    sc = short_scenario(obstacles=True, goal_m=GOAL)
    traj = plan_for_time(plan_path(sc), sc, T_S).trajectory
    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    run_logged(sc, traj, path, offload=True)
    return sc, traj, path


def _decoded(path: Path, topic: str) -> list[tuple[int, object]]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(m.log_time, d) for _s, _c, m, d in reader.iter_decoded_messages(topics=[topic])]


def _records(path: Path, topic: str) -> dict[int, dict]:
    with open_log(path) as log:
        return {m.t_sim_ns: m.obj for m in log.json(topic)}


def _read(msg):
    """An SDK message read back as protobuf decodes it, through its own schema."""
    schema = msg.get_schema()
    decoder = DecoderFactory().decoder_for(
        "protobuf", Schema(id=1, name=schema.name, encoding=schema.encoding, data=schema.data)
    )
    return decoder(msg.encode())


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def test_every_foxglove_channel_has_the_sdks_schema_and_decodes_with_it(logged):
    _sc, _traj, path = logged
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    fox = {c.topic: c for c in summary.channels.values() if c.topic.startswith("/foxglove/")}
    assert set(fox) == set(TYPES) | {topics.FOXGLOVE_METRICS}
    for topic, cls in TYPES.items():
        schema, want = summary.schemas[fox[topic].schema_id], cls.get_schema()
        assert (schema.name, schema.encoding, schema.data) == (want.name, want.encoding, want.data)
        assert fox[topic].message_encoding == "protobuf"
        assert _decoded(path, topic), topic  # and every message decodes with that schema
    metrics = fox[topics.FOXGLOVE_METRICS]
    assert metrics.message_encoding == "json"
    assert summary.schemas[metrics.schema_id].name == METRICS_SCHEMA["title"]


def test_the_drawn_swarm_is_the_runs_truth_estimate_and_desired_positions(logged):
    sc, _traj, path = logged
    n, dt_ns = sc.n_agents, round(sc.dt_s * 1e9)
    stride = decode_stride(sc.dt_s)
    truth = _records(path, topics.TRUTH_SWARM)
    est = _records(path, topics.ESTIMATE)
    desired = _records(path, topics.DESIRED)
    poses = _decoded(path, topics.FOXGLOVE_POSES_TRUE)
    # ≤ 30 Hz of sim time: every `stride`-th step, each of them
    assert [t for t, _ in poses] == [t for t in sorted(truth) if (t // dt_ns) % stride == 0]
    assert stride * sc.dt_s >= 1 / 30 - 1e-12
    for t, msg in poses:
        pos = decode_array(truth[t]["derivs"])[:, 0, :]
        assert msg.frame_id == "world" and msg.timestamp.ToNanoseconds() == t
        assert np.array_equal([_xyz(p.position) for p in msg.poses], pos)
    for t, msg in _decoded(path, topics.FOXGLOVE_POSES_ESTIMATE):
        assert np.array_equal(
            [_xyz(p.position) for p in msg.poses], decode_array(est[t]["x"])[:, 0, :].T
        )
    for t, msg in _decoded(path, topics.FOXGLOVE_ESTIMATE)[::10]:
        var = decode_array(est[t]["p_diag"])[:, 0, :].T
        sizes = [_xyz(e.spheres[0].size) for e in msg.entities]
        assert np.allclose(sizes, 4 * np.sqrt(var), rtol=1e-15, atol=0)  # 2σ each side
    for t, msg in _decoded(path, topics.FOXGLOVE_DESIRED)[::10]:
        (entity,) = msg.entities
        want = decode_array(desired[t]["pos_m"])
        assert np.array_equal([_xyz(s.pose.position) for s in entity.spheres], want)
        assert {s.size.x for s in entity.spheres} == {2 * sc.safety.delta_m}
        assert np.array_equal([_xyz(p) for p in entity.lines[0].points], want[:3])
    t, msg = _decoded(path, topics.FOXGLOVE_AGENTS)[-1]
    assert [e.id for e in msg.entities] == [f"agent{i + 1}" for i in range(n)]
    assert [e.texts[0].text for e in msg.entities] == ["L1", "L2", "L3"] + [
        f"F{i + 1}" for i in range(3, n)
    ]
    colours = {(e.spheres[0].color.r, e.spheres[0].color.b) for e in msg.entities}
    assert len(colours) == 2  # leaders and followers told apart
    assert msg.deletions[0].type == fm.SceneEntityDeletionType.All.value


def test_the_body_frames_carry_the_true_attitude(logged):
    _sc, _traj, path = logged
    truth = _records(path, topics.TRUTH_SWARM)
    for t, msg in _decoded(path, topics.FOXGLOVE_TF)[::25]:
        ned, *agents = msg.transforms
        assert (ned.parent_frame_id, ned.child_frame_id) == ("world", "ned")
        r_ned = Rotation.from_quat(
            [ned.rotation.x, ned.rotation.y, ned.rotation.z, ned.rotation.w]
        ).as_matrix()
        assert np.allclose(r_ned, [[0, 1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-15)
        euler = decode_array(truth[t]["euler_rad"])
        pos = decode_array(truth[t]["derivs"])[:, 0, :]
        for i, tf in enumerate(agents):
            assert tf.child_frame_id == f"agent{i + 1}" and _xyz(tf.translation) == pos[i].tolist()
            q = tf.rotation
            got = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
            s, c = np.sin(euler[i]), np.cos(euler[i])
            cols = rotation_columns(s[0], c[0], s[1], c[1], s[2], c[2])
            assert np.allclose(got, np.array(cols).T, atol=1e-12)


def test_body_quaternions_are_the_papers_3_2_1_rotation():
    rng = np.random.default_rng(22)
    euler = rng.uniform([-1.2, -1.2, -np.pi], [1.2, 1.2, np.pi], size=(200, 3))
    euler[7] = np.nan  # unknown: identity
    quats = [_read(q) for q in body_quaternions(euler, len(euler))]
    assert (quats[7].x, quats[7].w) == (0.0, 1.0)
    for i in (0, 1, 50, 199):
        s, c = np.sin(euler[i]), np.cos(euler[i])
        want = np.array(rotation_columns(s[0], c[0], s[1], c[1], s[2], c[2])).T
        q = quats[i]
        assert np.allclose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), want, atol=1e-13)


def test_the_static_scene_is_the_scenarios_obstacles_and_plan(logged):
    sc, traj, path = logged
    ((t0, scene),) = _decoded(path, topics.FOXGLOVE_OBSTACLES)
    (entity,) = scene.entities
    boxes = [o for o in sc.obstacles if isinstance(o, Box)]
    cylinders = [o for o in sc.obstacles if isinstance(o, Cylinder)]
    assert t0 == 0 and boxes and cylinders
    assert [_xyz(c.size) for c in entity.cubes] == [
        (np.array(b.max_m) - np.array(b.min_m)).tolist() for b in boxes
    ]
    assert [_xyz(c.size) for c in entity.cylinders] == [
        [2 * c.radius_m, 2 * c.radius_m, c.z_max_m - c.z_min_m] for c in cylinders
    ]
    assert sorted(t.text for t in entity.texts) == sorted(o.name for o in sc.obstacles)
    ((_, plan),) = _decoded(path, topics.FOXGLOVE_PLAN)
    (entity,) = plan.entities
    paths = traj.leader_paths_m()
    for i, line in enumerate(entity.lines):
        assert np.array_equal([_xyz(p) for p in line.points], paths[:, i])
    assert np.array_equal([_xyz(s.pose.position) for s in entity.spheres], traj.waypoints_m)
    assert [t.text for t in entity.texts] == [f"Γ{j + 1}" for j in range(len(traj.waypoints_m))]


def test_the_metrics_are_the_safety_records_and_the_certificate(logged):
    sc, traj, path = logged
    metrics = _records(path, topics.FOXGLOVE_METRICS)
    safety = _records(path, topics.SAFETY_STEP)
    truth, est = _records(path, topics.TRUTH_SWARM), _records(path, topics.ESTIMATE)
    assert len(metrics) == len(_decoded(path, topics.FOXGLOVE_POSES_TRUE))
    scene = foxglove_scene(sc, traj)
    times = np.array(sorted(metrics))
    cert = certificate_series(traj, scene.d_min_m)(times * 1e-9)
    for t, want_cert in zip(times, cert, strict=True):
        m = metrics[t]
        assert m["tracking_error_m"] == decode_array(safety[t]["tracking_error_m"]).tolist()
        assert m["min_separation_m"] == decode_array(safety[t]["min_separation_m"])[0]
        pos = decode_array(truth[t]["derivs"])[:, 0, :]
        err = np.linalg.norm(decode_array(est[t]["x"])[:, 0, :].T - pos, axis=1)
        assert m["estimation_error_m"] == err.tolist()
        # from the leaders' desired positions by eq. (2), the trajectory's own Q to round-off
        assert m["certificate_m"] == pytest.approx(want_cert, rel=1e-9)
        assert (m["delta_m"], m["omega_max_rad_s"]) == (
            sc.safety.delta_m,
            sc.safety.omega_max_rad_s,
        )
        assert m["certificate_limit_m"] == 2 * (sc.safety.delta_m + sc.safety.vehicle_radius_m)
        assert set(m) == set(METRICS_SCHEMA["properties"])


def test_the_shipped_layout_is_the_sdks_and_shows_what_the_log_holds(logged):
    _sc, _traj, path = logged
    assert LAYOUT_FILE.read_text() == layout_json()  # regenerate: see gcs/foxglove/layout.py
    layout = json.loads(LAYOUT_FILE.read_text())
    text = json.dumps(layout)
    with open(path, "rb") as f:
        logged_topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    panel_topics = set(re.findall(r'"(/foxglove/[a-z/]+)"', text))
    assert panel_topics and panel_topics <= logged_topics
    fields = re.findall(r'"/foxglove/metrics\.([a-z_]+)"', text)
    assert sorted(fields) == sorted(f for _title, series in PLOTS for f, _l, _c in series)
    record = next(iter(_records(path, topics.FOXGLOVE_METRICS).values()))
    assert all(record[f] is not None for f in fields)


def test_the_live_server_sends_at_most_its_rate_of_wall_time():
    sc = short_scenario()
    traj = plan_for_time(plan_path(sc), sc, T_S).trajectory
    now = [0.0]
    n = sc.n_agents
    with FoxgloveLive(foxglove_scene(sc, traj), port=0, rate_hz=30.0, clock=lambda: now[0]) as fx:
        for k in range(300):  # 3 s of this clock at 100 steps a second
            now[0] = k * 0.01
            fx.add(
                step=k,
                t_s=k * 0.01,
                pos_true_m=np.zeros((n, 3)),
                desired_m=np.zeros((n, 3)),
                pos_est_m=np.zeros((n, 3)),
                rotor_speed_rad_s=np.ones((n, 4)),
                euler_rad=np.zeros((n, 3)),
                pos_var_m2=np.ones((n, 3)),
            )
        # a step every 4th (0.04 s ≥ 1/30 s): 75 of 300, never two within 1/30 s
        assert fx.steps_sent == 75
    with pytest.raises(Exception, match="closed"):
        fx.add(
            step=0,
            t_s=0.0,
            pos_true_m=np.zeros((n, 3)),
            desired_m=np.zeros((n, 3)),
            pos_est_m=np.zeros((n, 3)),
            rotor_speed_rad_s=np.ones((n, 4)),
            euler_rad=np.zeros((n, 3)),
            pos_var_m2=np.ones((n, 3)),
        )


def test_a_port_in_use_is_one_line_naming_the_option():
    sc = short_scenario()
    scene = foxglove_scene(sc, plan_for_time(plan_path(sc), sc, T_S).trajectory)
    with FoxgloveLive(scene, port=0) as first:
        with pytest.raises(MqsError, match=rf"127.0.0.1:{first.port} .*--foxglove-port"):
            FoxgloveLive(scene, port=first.port)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _receive_poses(url: str, deadline: float, want: int = 3) -> tuple[list, object]:
    """Connect to a Foxglove server as the app does, subscribe to every channel, and return
    `want` decoded `/foxglove/poses/true` messages and the obstacles' scene."""
    from websockets.sync.client import connect

    factory, decoders, channels = DecoderFactory(), {}, {}
    poses, obstacles = [], None
    with connect(
        url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=10
    ) as ws:
        while time.monotonic() < deadline and (len(poses) < want or obstacles is None):
            try:
                frame = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    new = [c for c in op["channels"] if c["id"] not in channels]
                    for c in new:
                        channels[c["id"]] = c
                    ws.send(
                        json.dumps(
                            {
                                "op": "subscribe",
                                "subscriptions": [
                                    {"id": c["id"], "channelId": c["id"]} for c in new
                                ],
                            }
                        )
                    )
                continue
            opcode, sub = struct.unpack_from("<BI", frame)
            if opcode != 1:
                continue
            ch = channels[sub]
            if ch["encoding"] != "protobuf":
                continue
            if sub not in decoders:
                import base64

                schema = Schema(
                    id=sub,
                    name=ch["schemaName"],
                    encoding=ch["schemaEncoding"],
                    data=base64.b64decode(ch["schema"]),
                )
                decoders[sub] = factory.decoder_for("protobuf", schema)
            msg = decoders[sub](frame[13:])
            if ch["topic"] == topics.FOXGLOVE_POSES_TRUE:
                poses.append(msg)
            elif ch["topic"] == topics.FOXGLOVE_OBSTACLES:
                obstacles = msg
    return poses, obstacles


def _live_run(tmp_path: Path, engine: str, total_time_s: float) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(edited_default(obstacles=True, goal_m=GOAL))
    port = _free_port()
    cmd = [
        sys.executable,
        "-m",
        "gcs",
        "run",
        "--engine",
        engine,
        "--scenario",
        str(scenario),
        "--T",
        str(total_time_s),
        "--no-log",
        "--foxglove",
        "--foxglove-port",
        str(port),
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 120
        url = None
        while url is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            if found := re.search(r"Foxglove: (ws://\S+)", line):
                url = found.group(1)
        assert url == f"ws://127.0.0.1:{port}", "the run never said where it serves"
        poses, obstacles = _receive_poses(url, deadline)
        assert len(poses) >= 3
        n = short_scenario().n_agents
        for msg in poses:
            pos = np.array([_xyz(p.position) for p in msg.poses])
            assert pos.shape == (n, 3) and np.all(np.abs(pos[:, 2] - GOAL[2]) < 3.0)
        assert len(obstacles.entities[0].cubes) + len(obstacles.entities[0].cylinders) == 5
        assert proc.wait(timeout=180) in (0, 1)  # flown to the end: safe or not, no crash
        assert "Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait(timeout=10)
        proc.stderr.close()


def test_a_websocket_client_receives_the_swarm_live_from_the_fast_engine(tmp_path):
    # long enough (~10 s of wall) for a client to connect after the address is printed
    _live_run(tmp_path, "fast", 150.0)


@pytest.mark.slow
def test_a_websocket_client_receives_the_swarm_live_from_the_sitl(tmp_path):
    _live_run(tmp_path, "sitl", 20.0)


def test_agent_labels_tell_roles_apart():
    assert [agent_label(i) for i in range(5)] == ["L1", "L2", "L3", "F4", "F5"]
