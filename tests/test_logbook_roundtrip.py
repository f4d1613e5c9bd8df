"""Logbook write → read: count-for-count, bit-exact frames and arrays, official-reader summary."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mav

from gcs.errors import LogError
from gcs.logbook import Logbook, default_log_path, open_log, recover
from gcs.logbook.encoding import decode_array, encode_array
from gcs.logbook.runinfo import RunInfo, key_fingerprint
from gcs.logbook.topics import Direction, decoded_topic, raw_topic

DT_NS = 10_000_000


def _frames(rng: np.random.Generator, k_steps: int):
    """Real MAVLink 2 frames of three types from/to four vehicles: (dir, sysid, name, raw, msg)."""
    out = []
    links = {s: mav.MAVLink(None, srcSystem=s, srcComponent=1) for s in range(1, 5)}
    gcs_link = mav.MAVLink(None, srcSystem=250, srcComponent=190)
    for k in range(k_steps):
        for s in range(1, 5):
            v = rng.standard_normal(6).astype(np.float32).tolist()
            msg = links[s].local_position_ned_encode(k * 10, *v)
            out.append((Direction.IN, s, "LOCAL_POSITION_NED", bytes(msg.pack(links[s])), msg, k))
            hb = links[s].heartbeat_encode(2, 3, 0, 0, 4)
            if k % 10 == 0:
                out.append((Direction.IN, s, "HEARTBEAT", bytes(hb.pack(links[s])), hb, k))
            sp = gcs_link.set_position_target_local_ned_encode(
                k * 10, s, 1, 1, 0b110111111000, *v, 0, 0, 0, 0, 0
            )
            out.append(
                (Direction.OUT, s, "SET_POSITION_TARGET_LOCAL_NED", bytes(sp.pack(gcs_link)), sp, k)
            )
    return out


def _write(path, frames, rng):
    estimates = []
    with Logbook(path) as lb:
        for d, s, name, raw, msg, k in frames:
            lb.frame(d, s, name, raw, msg.to_dict(), k * DT_NS)
        for k in range(frames[-1][-1] + 1):
            x = rng.standard_normal((3, 4, 8))
            p = rng.random(96)
            lb.estimate(k, k * DT_NS, x, p)
            estimates.append((x, p))
    return estimates


def test_every_frame_is_logged_exactly_once_bit_exact(tmp_path):
    rng = np.random.default_rng(7)
    frames = _frames(rng, 60)
    path = tmp_path / "run.mcap"
    estimates = _write(path, frames, rng)
    with open_log(path) as log:
        got = list(log.frames())
        assert list(log.frames(log_time_order=False)) == got  # sim time never decreases
        stats = log.statistics()
        est = list(log.json("/fc/estimate"))
        dec = list(log.json(decoded_topic(Direction.OUT, 3, "SET_POSITION_TARGET_LOCAL_NED")))
        meta = log.metadata()
    assert len(got) == len(frames)
    # Log-time order, and within a step the order written: the same sequence of frames back.
    assert [(g.direction, g.sysid, g.msg_name, g.raw) for g in got] == [
        (d, s, n, r) for d, s, n, r, _, _ in frames
    ]
    assert [g.t_sim_ns for g in got] == [k * DT_NS for *_, k in frames]
    # Per-channel sequences count 0, 1, 2, ... with no gap: nothing lost, nothing doubled.
    by_topic: dict[str, list[int]] = {}
    for g in got:
        by_topic.setdefault(raw_topic(g.direction, g.sysid, g.msg_name), []).append(g.sequence)
    assert all(seq == list(range(len(seq))) for seq in by_topic.values())
    # Every estimate comes back bit for bit.
    assert len(est) == len(estimates)
    for rec, (x, p) in zip(est, estimates, strict=True):
        assert np.array_equal(decode_array(rec.obj["x"]), x)
        assert np.array_equal(decode_array(rec.obj["p_diag"]), p)
    # Decoded JSON carries the frame's field values (float32 on the wire).
    sent = [m for d, s, n, _, m, _ in frames if d is Direction.OUT and s == 3]
    assert [r.obj["x"] for r in dec] == [m.x for m in sent]
    assert stats.message_count == 2 * len(frames) + len(estimates)
    assert meta["mqs.end"]["status"] == "complete"


def test_summary_statistics_match_official_reader_count(tmp_path):
    rng = np.random.default_rng(11)
    frames = _frames(rng, 40)
    path = tmp_path / "run.mcap"
    _write(path, frames, rng)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counted: dict[int, int] = {}
        times = []
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            counted[channel.id] = counted.get(channel.id, 0) + 1
            times.append(message.log_time)
        assert summary is not None and summary.statistics is not None
        st = summary.statistics
        assert dict(st.channel_message_counts) == counted
        assert st.message_count == sum(counted.values())
        assert st.chunk_count == len(summary.chunk_indexes) > 1
        assert (st.message_start_time, st.message_end_time) == (min(times), max(times))
        assert st.channel_count == len(summary.channels)
        for cid, ch in summary.channels.items():
            expected = len([1 for d, s, n, *_ in frames if raw_topic(d, s, n) == ch.topic])
            if ch.topic.startswith("/mavlink/"):
                assert counted[cid] == expected
                assert ch.message_encoding == "mavlink2" and ch.schema_id == 0
            else:
                schema = summary.schemas[ch.schema_id]
                assert schema.encoding == "jsonschema"
                assert json.loads(schema.data)["type"] == "object"


def test_decoded_schema_describes_fields(tmp_path):
    link = mav.MAVLink(None, srcSystem=2, srcComponent=1)
    msg = link.local_position_ned_encode(5, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    path = tmp_path / "s.mcap"
    with Logbook(path) as lb:
        lb.frame(Direction.IN, 2, "LOCAL_POSITION_NED", msg.pack(link), msg.to_dict(), 0)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    (schema,) = summary.schemas.values()
    doc = json.loads(schema.data)
    assert schema.name == "mavlink.LOCAL_POSITION_NED"
    assert doc["properties"]["time_boot_ms"] == {"type": "integer"}
    assert doc["properties"]["x"]["type"] == ["number", "null"]
    assert set(doc["properties"]) == set(msg.to_dict())


def test_arrays_round_trip_exactly_including_nonfinite():
    rng = np.random.default_rng(3)
    big = rng.standard_normal((3, 4, 8)) * 10.0 ** rng.integers(-300, 300, (3, 4, 8))
    big[0, 0, 0], big[1, 2, 3], big[2, 3, 7] = np.nan, np.inf, -0.0
    small = np.array([0.1, 1 / 3, 5e-324, 1.7976931348623157e308])
    for a in (big, small, np.array([np.nan, 1.0])):
        enc = json.loads(json.dumps(encode_array(a), allow_nan=False))
        back = decode_array(enc)
        assert back.shape == a.shape
        assert back.tobytes() == a.astype(np.float64).tobytes()
    assert "data" in encode_array(small) and "b64" in encode_array(big)


def test_run_metadata_keeps_fingerprint_never_the_key(tmp_path):
    key = bytes(range(32))
    info = RunInfo(
        "default", "[scenario]\nseed = 4\n", 4, ("mqs", "run"), "fast", key_fingerprint(key)
    )
    path = tmp_path / "m.mcap"
    with Logbook(path) as lb:
        lb.run_info(info)
    with open_log(path) as log:
        meta = log.metadata()["mqs.run"]
        att = log.attachments()
    assert meta["seed"] == "4" and meta["argv"] == "mqs run"
    assert meta["signing_key_fingerprint"] == key_fingerprint(key) != key.hex()
    assert att["scenario.toml"] == info.scenario_text.encode()
    assert key not in path.read_bytes() and key.hex().encode() not in path.read_bytes()


def test_exception_inside_block_still_leaves_a_valid_log(tmp_path):
    path = tmp_path / "x.mcap"
    with pytest.raises(RuntimeError, match="engine died"), Logbook(path) as lb:
        lb.json("/safety", "mqs.Safety", {"min_dist_m": 1.5}, 0)
        raise RuntimeError("engine died")
    with open_log(path) as log:
        assert [m.obj for m in log.json("/safety")] == [{"min_dist_m": 1.5}]
        end = log.metadata()["mqs.end"]
    assert end["status"] == "aborted" and "engine died" in end["error"]


def test_never_overwrites_and_default_names_are_unique(tmp_path):
    path = tmp_path / "a.mcap"
    with Logbook(path):
        pass
    before = path.read_bytes()
    with pytest.raises(LogError, match="already exists"):
        Logbook(path)
    assert path.read_bytes() == before
    from datetime import UTC, datetime

    now = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    p1 = default_log_path(tmp_path / "logs", "my scenario", now)
    # Reserved (created empty) at once, so two runs started in the same second, each still
    # before its writer opens the file, never get the same name.
    p2 = default_log_path(tmp_path / "logs", "my scenario", now)
    assert p1.name == "my_scenario-20260102T030405Z.mcap" and p2 != p1
    assert p1.stat().st_size == 0 and p2.stat().st_size == 0
    with Logbook(p2):  # the writer takes its reserved, empty file
        pass
    assert p2.stat().st_size > 0
    with pytest.raises(LogError, match="already exists"):  # but never a written one
        Logbook(p2)


def test_default_log_path_refuses_a_file_as_the_folder(tmp_path):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("keep me")
    with pytest.raises(LogError, match="notes.txt"):
        default_log_path(a_file, "default")
    assert a_file.read_text() == "keep me"


def test_open_chunk_reaches_disk_after_flush_interval(tmp_path):
    """With a fake wall clock: once the interval passes, a copy of the open file holds it all."""
    now = [1000.0]
    path = tmp_path / "live.mcap"
    lb = Logbook(path, flush_interval_s=1.0, wall_clock=lambda: now[0], background_flush=False)
    try:
        for k in range(50):
            lb.json("/safety", "mqs.Safety", {"k": k}, k * DT_NS)
        snap = tmp_path / "snap0.mcap"
        shutil.copy(path, snap)
        with pytest.raises(LogError, match="nothing to salvage"):
            recover(snap, tmp_path / "r0.mcap")  # still in the open chunk: not on disk yet
        now[0] += 1.0
        lb.json("/safety", "mqs.Safety", {"k": 50}, 50 * DT_NS)  # this write triggers the flush
        shutil.copy(path, tmp_path / "snap1.mcap")
        report = recover(tmp_path / "snap1.mcap", tmp_path / "r1.mcap")
        assert report.messages_kept == 51
    finally:
        lb.close()


def test_background_thread_flushes_a_caller_that_went_quiet(tmp_path):
    path = tmp_path / "quiet.mcap"
    with Logbook(path, flush_interval_s=0.2) as lb:
        for k in range(20):
            lb.json("/safety", "mqs.Safety", {"k": k}, k * DT_NS)
        deadline = 40  # poll up to 2 s; the flush is due after 0.2 s
        kept = 0
        for _ in range(deadline):
            import time

            time.sleep(0.05)
            shutil.copy(path, tmp_path / "snap.mcap")
            try:
                kept = recover(tmp_path / "snap.mcap", tmp_path / "r.mcap").messages_kept
                break
            except LogError:
                (tmp_path / "r.mcap").unlink(missing_ok=True)
        assert kept == 20


def test_nonfinite_fields_become_null_and_finite_ones_stay(tmp_path):
    path = tmp_path / "nan.mcap"
    rows = [{"a": 1.5, "q": [0.1, float("nan")]}, {"a": float("inf"), "q": [1.0, 2.0]}]
    rows.append({"a": 2.5, "q": [3.0, 4.0]})
    with Logbook(path) as lb:
        for k, row in enumerate(rows):
            lb.frame(Direction.IN, 1, "ODOMETRY", bytes([k]), row, k)
    with open_log(path) as log:
        got = [m.obj for m in log.json("/decoded/in/1/ODOMETRY")]
    assert got == [
        {"a": 1.5, "q": [0.1, None]},
        {"a": None, "q": [1.0, 2.0]},
        {"a": 2.5, "q": [3.0, 4.0]},
    ]


def test_an_sdk_message_is_logged_with_the_sdks_own_schema_and_bytes(tmp_path):
    from foxglove import messages as fm
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "fox.mcap"
    pose = fm.Pose(position=fm.Vector3(x=1.5, y=-2.0, z=10.25), orientation=fm.Quaternion(w=1.0))
    msg = fm.PosesInFrame(timestamp=fm.Timestamp(sec=1, nsec=5), frame_id="world", poses=[pose])
    with Logbook(path) as lb:
        lb.message("/foxglove/poses/true", msg, 1_000_000_005)
        with pytest.raises(LogError, match="topic 'poses'"):
            lb.message("poses", msg, 0)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        ((schema, channel, raw, decoded),) = list(reader.iter_decoded_messages())
    want = fm.PosesInFrame.get_schema()
    assert (schema.name, schema.encoding, schema.data) == (want.name, want.encoding, want.data)
    assert channel.message_encoding == "protobuf" and raw.data == msg.encode()
    assert raw.log_time == 1_000_000_005 and decoded.frame_id == "world"
    p = decoded.poses[0].position
    assert (p.x, p.y, p.z) == (1.5, -2.0, 10.25)


def test_flat_records_are_written_as_the_json_encoder_writes_them():
    from gcs.logbook.encoding import JsonPayloads, flat_arrays_json

    rng = np.random.default_rng(8)
    for list_max in (16, 4):
        enc = JsonPayloads(list_max)
        for _ in range(50):
            obj = {"step": int(rng.integers(0, 10**6)), "t_s": float(rng.random() * 600)}
            for name in ("x", "p_diag", "min_separation_m"):
                shape = tuple(int(s) for s in rng.integers(0, 5, int(rng.integers(0, 4))))
                a = np.asarray(rng.standard_normal(shape) * 10.0 ** float(rng.integers(-20, 20)))
                if a.size and rng.random() < 0.4:
                    a.flat[int(rng.integers(0, a.size))] = rng.choice([np.nan, np.inf, -0.0])
                obj[name] = a
            assert flat_arrays_json(obj, list_max) == enc.dumps(obj)
    # anything else is left to the encoder
    for other in ({"a": [1.0]}, {"a": np.float64(1.0)}, {"a": float("nan")}, {"a": True},
                  {"a b": 1}, {"a": np.zeros(3, dtype=np.float32)}):  # fmt: skip
        assert flat_arrays_json(other) is None
