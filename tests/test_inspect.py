"""inspect_log on a hand-built log: every number is known by construction."""

from __future__ import annotations

import shutil

import pytest

from gcs.logbook.inspect import frame_headers, inspect_log, message_name, report_json
from gcs.logbook.recover import recover
from gcs.logbook.runinfo import RunInfo
from gcs.logbook.runlog import RunLog
from gcs.logbook.topics import Direction
from mavwire.generated import mqs as mav

DT_NS = 10_000_000
WALL0_NS = 1_700_000_000_000_000_000


def _frames(link: mav.MAVLink, msgs, skip_seq: int = 0) -> bytes:
    out = []
    link.seq = (link.seq + skip_seq) % 256  # frames lost before this datagram
    for m in msgs:
        out.append(m.pack(link))
        link.seq = (link.seq + 1) % 256
    return b"".join(out)


def build_log(path, *, steps: int = 7, close: bool = True) -> RunLog:
    """Two vehicles over `steps` steps of 10 ms. Vehicle 1 is silent at steps 3 and 4; one
    frame of vehicle 2 at step 5 is lost (its sequence number jumps by 2). Each datagram in
    arrives 2 ms (wall) after the fusion center's previous datagram to that vehicle."""
    log = RunLog(path, decode=(), wall_clock_ns=lambda: WALL0_NS)
    log.start(
        RunInfo("hand-built", "seed = 1\n", 1, ("test",), "sitl", "sha256:0123"),
        dt_s=0.01,
        total_time_s=0.06,
        settle_s=0.0,
        n_steps=steps,
    )
    v = {i: mav.MAVLink(None, srcSystem=i, srcComponent=1) for i in (1, 2)}
    gcs = mav.MAVLink(None, srcSystem=250, srcComponent=190)
    for k in range(steps):
        t = k * DT_NS
        wall = WALL0_NS + k * 5 * DT_NS  # 50 ms of wall per step: 0.2× real time
        for i in (1, 2):
            if i == 1 and k in (3, 4):
                continue
            lpn = mav.MAVLink_local_position_ned_message(k * 10, 1, 2, 3, 0, 0, 0)
            ack = mav.MAVLink_mqs_tick_ack_message(k * 10_000, k)
            skip = 1 if (i == 2 and k == 5) else 0
            data = _frames(v[i], [lpn, ack], skip_seq=skip)
            log.datagram(Direction.IN, i, data, t, wall + 2_000_000 if k else wall)
        for i in (1, 2):
            tick = mav.MAVLink_mqs_tick_message((k + 1) * 10_000, k + 1, 10_000, i)
            log.datagram(Direction.OUT, i, _frames(gcs, [tick]), t, wall + 3 * DT_NS)
    log.link_stats((steps - 1) * DT_NS, {1: {"received": 10, "bad_signature": 3, "unsigned": 1},
                                         2: {"received": 14, "replayed": 2,
                                             "duplicate": 4}})  # fmt: skip
    if close:
        result = {
            "steps_run": steps,
            "feasible": False,
            "safety": {"max_tracking_error_m": [0.1, 0.7], "min_separation_m": 1.5},
            "first_violation": {
                "condition": "tracking_error",
                "agent_id": 2,
                "t_s": 0.04,
                "value": 0.7,
                "limit": 0.5,
                "detail": "",
            },  # fmt: skip
        }
        log.close(result)
    return log


def test_numbers_of_a_hand_built_log(tmp_path):
    path = tmp_path / "hand.mcap"
    build_log(path)
    r = inspect_log(path)
    assert r.status == "complete" and not r.recovered
    assert (r.engine, r.scenario_name, r.seed, r.dt_s) == ("sitl", "hand-built", 1, 0.01)
    assert r.to_dict()["seed"] == 1  # a number in --json, as in the scenario (#23 item 11)
    assert r.steps == 7
    assert (r.sim_start_s, r.sim_end_s) == (0.0, 0.06)
    v1, v2 = r.vehicles
    assert (v1.sysid, v1.datagrams_in, v1.datagrams_out) == (1, 5, 7)
    assert (v2.sysid, v2.datagrams_in, v2.datagrams_out) == (2, 7, 7)
    assert (v1.frames_in, v1.frames_out, v2.frames_in) == (10, 7, 14)
    assert v1.rate_in_hz == pytest.approx(5 / 0.07) and v2.rate_in_hz == pytest.approx(100.0)
    assert (v1.missing_steps, v1.gaps, v1.max_gap_s) == (2, 1, pytest.approx(0.03))
    assert (v2.missing_steps, v2.gaps, v2.max_gap_s) == (0, 0, pytest.approx(0.01))
    assert (v1.drops, v2.drops) == (0, 1)
    # vehicle 2: in at step k (k ≥ 1) at wall0 + 50k + 2 ms, previous out at wall0 + 50(k−1) + 30
    assert v2.latency_mean_ms == pytest.approx(22.0) and v2.latency_max_ms == pytest.approx(22.0)
    by_name = {(m.direction, m.name): m for m in r.messages}
    assert by_name[("in", "LOCAL_POSITION_NED")].count == 12
    assert by_name[("in", "MQS_TICK_ACK")].count == 12
    assert by_name[("out", "MQS_TICK")].count == 14
    assert by_name[("out", "MQS_TICK")].rate_hz == pytest.approx(200.0)
    assert by_name[("in", "LOCAL_POSITION_NED")].vehicles == 2
    assert r.signing_rejections == {"bad_signature": 3, "unsigned": 1, "replayed": 2,
                                    "duplicate": 4, "bad_crc": 0, "malformed": 0}  # fmt: skip
    assert v1.link["bad_signature"] == 3
    assert r.first_violation["condition"] == "tracking_error" and r.feasible is False
    assert r.safety["max_tracking_error_m"] == [0.1, 0.7]
    assert r.wall_span_s == pytest.approx(0.33)  # step 0 in … step 6 out (300 + 30 ms)
    assert '"drops": 1' in report_json(r)


def test_frame_headers_name_every_frame():
    link = mav.MAVLink(None, srcSystem=7, srcComponent=1)
    data = _frames(link, [mav.MAVLink_heartbeat_message(2, 0, 0, 0, 0, 3),
                          mav.MAVLink_mqs_tick_ack_message(0, 0)])  # fmt: skip
    heads = frame_headers(data)
    assert [message_name(h[0]) for h in heads] == ["HEARTBEAT", "MQS_TICK_ACK"]
    assert [(h[1], h[2], h[3]) for h in heads] == [(7, 1, 0), (7, 1, 1)]
    assert frame_headers(b"garbage") == []


def test_inspect_works_on_a_recovered_log(tmp_path):
    path = tmp_path / "crashed.mcap"
    log = build_log(path, steps=40, close=False)
    log.flush()
    log._sink.flush()  # the open chunk reaches the file, as the flush thread would do
    cut = tmp_path / "cut.mcap"
    shutil.copy(path, cut)  # the file as a crash leaves it: no summary, no footer
    log.close()
    out = tmp_path / "recovered.mcap"
    rep = recover(cut, out)
    assert rep.messages_kept > 0
    r = inspect_log(out)
    assert r.recovered and r.status.startswith("unknown")
    assert r.vehicles[1].datagrams_in == 40 and r.vehicles[1].drops == 1
    assert r.safety is None
