"""Replay: the logged estimates come back bit for bit; what-if settings give a new, close log."""

from __future__ import annotations

import numpy as np
import pytest
from engine_scenarios import edited_default, short_scenario

from gcs.logbook import open_log, topics
from gcs.logbook.encoding import decode_array
from gcs.logbook.engine_observer import run_logged
from gcs.logbook.replay import ReplayError, parse_filter_settings, replay
from gcs.planning.plan import plan_for_time, plan_path


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    sc = short_scenario()
    traj = plan_for_time(plan_path(sc), sc, 4.0).trajectory
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    run_logged(sc, traj, path, settle_s=0.5, decode=())
    return path


def _estimates(path):
    with open_log(path) as log:
        return np.stack([decode_array(r.obj["x"]) for r in log.json(topics.ESTIMATE)])


def test_replay_reproduces_the_logged_estimates_bit_for_bit(log_path):
    rep = replay(log_path)
    n_steps = int(round(4.5 / 0.01)) + 1
    assert rep.steps == rep.steps_compared == n_steps
    assert rep.max_abs_diff == 0.0
    assert rep.bit_exact and rep.first_diff_step is None
    assert rep.rejected_frames == 0
    assert rep.out_path is None


def test_replay_notices_a_different_filter_and_writes_a_new_log(log_path, tmp_path):
    out = tmp_path / "whatif.mcap"
    rep = replay(log_path, filter_settings=["form=steady"], out_path=out)
    assert rep.filter_settings["form"] == "steady"
    assert not rep.bit_exact and rep.first_diff_step == 0
    # the steady gain starts from the converged covariance: different, but close estimates
    assert 0.0 < rep.max_abs_diff < 0.5
    new, old = _estimates(out), _estimates(log_path)
    assert new.shape == old.shape and not np.array_equal(new, old)
    assert np.max(np.abs(new[-100:, :, 0] - old[-100:, :, 0])) < 0.05
    # the new log carries its settings: replaying it reproduces its own estimates exactly
    again = replay(out)
    assert again.bit_exact and again.max_abs_diff == 0.0
    with open_log(out) as log:
        assert log.metadata()["mqs.run"]["engine"] == "replay"


def test_playback_follows_its_own_clock(log_path):
    now = [0.0]

    def sleep(s):
        now[0] += s

    rep = replay(log_path, speed=10.0, clock=lambda: now[0], sleep=sleep)
    # the last step starts at (steps − 1)·Δt of sim time, i.e. a tenth of that in wall time
    assert now[0] == pytest.approx((rep.steps - 1) * 0.01 / 10.0, rel=1e-9)


def test_bad_estimator_settings_are_named():
    with pytest.raises(ReplayError, match="'gain'.*valid keys"):
        parse_filter_settings(["gain=3"])
    with pytest.raises(ReplayError, match="KEY=VALUE"):
        parse_filter_settings(["steady"])
    with pytest.raises(ReplayError, match="joseph='maybe' must be true or false"):
        parse_filter_settings(["joseph=maybe"])
    assert parse_filter_settings(["joseph=true", "process_sigma=0.2"]) == {
        "joseph": True,
        "process_sigma": 0.2,
    }


def test_unknown_form_is_refused(log_path):
    with pytest.raises(ValueError, match="form 'magic'"):
        replay(log_path, filter_settings=["form=magic"], out_path=log_path.with_name("m.mcap"))
    assert not log_path.with_name("m.mcap").exists()


def _absurd_relative(sysid: int, t_us: int) -> bytes:
    """A well-formed MQS_RELATIVE_STATE whose position is beyond the codec's limits."""
    from gcs.scenario import parse_scenario
    from mavwire.generated import mqs as mav

    nbr = parse_scenario(edited_default(), "x").graph.in_neighbours[sysid - 1][0] + 1
    link = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
    msg = mav.MAVLink_mqs_relative_state_message(t_us, nbr, 0b1111, [2e6, 0, 0], [0] * 3,
                                                  [0] * 3, [0] * 3)  # fmt: skip
    return bytes(msg.pack(link))


def _damaged_copy(src, dst):
    """The log again, with some measurement frames damaged the ways a link damages them."""
    from gcs.logbook.runlog import RunLog

    with open_log(src) as log:
        meta = log.metadata()
        scenario = log.attachments()["scenario.toml"]
        wanted = [t for t in log.topics() if t.startswith("/mavlink/in/")]
        msgs = list(log._iter(wanted + [topics.ESTIMATE], False))
    with RunLog(dst, decode=()) as out:
        for name, rec in meta.items():
            if name in ("mqs.run", "mqs.plan"):
                out._push(("m", name, rec))
        out._push(("t", "scenario.toml", "application/toml", scenario, 0))
        for i, (_s, channel, msg) in enumerate(msgs):
            if channel.topic == topics.ESTIMATE:
                continue
            data = bytearray(msg.data)
            sysid = int(channel.topic.rsplit("/", 1)[1])
            if i % 37 == 5:
                data[14] ^= 0x40  # a flipped payload bit: bad CRC, the frame is dropped
            elif i % 37 == 11:
                data = bytearray(b"\x00garbage") + data  # not a clean run of frames
            elif i % 37 == 17:
                data = data[: len(data) // 2]  # cut short
            elif i % 37 == 23 and sysid > 3:
                data = bytearray(_absurd_relative(sysid, msg.log_time // 1000)) + data
            elif i % 37 == 29:
                data = data + data  # every frame twice: the later one wins
            elif i % 37 == 31:  # an empty UDP datagram from that sender first (#23 item 9)
                out.datagram(topics.Direction.IN, sysid, b"", msg.log_time, msg.publish_time)
            out.datagram(topics.Direction.IN, sysid, bytes(data), msg.log_time, msg.publish_time)


def test_fast_and_exact_parsers_give_identical_estimates(log_path, tmp_path):
    damaged = tmp_path / "damaged.mcap"
    _damaged_copy(log_path, damaged)
    runs = {}
    for exact in (False, True):
        seen = []
        rep = replay(damaged, exact_parser=exact, on_step=lambda st, seen=seen: seen.append(st))
        runs[exact] = (rep, np.stack([st.estimate for st in seen]))
    (fast, est_fast), (exact, est_exact) = runs[False], runs[True]
    assert np.array_equal(est_fast, est_exact)
    assert fast.steps == exact.steps and fast.datagrams == exact.datagrams
    assert fast.rejected_frames == exact.rejected_frames > 0  # the absurd frames
    # the damage reached the filter: the estimates are no longer the logged run's
    assert not np.array_equal(est_fast, _estimates(log_path))
    # and on the undamaged log both paths are the logged run, bit for bit
    assert replay(log_path, exact_parser=True).bit_exact


def test_cli_replay_and_inspect_report_on_a_real_log(log_path, tmp_path, capsys):
    import argparse
    import json

    from gcs.logbook import cli as logbook_cli

    parser = argparse.ArgumentParser(prog="mqs")
    logbook_cli.register(parser.add_subparsers(dest="command"))

    def run(*argv):
        args = parser.parse_args(list(argv))
        return args.handler(args)

    assert run("replay", str(log_path)) == 0
    out = capsys.readouterr().out
    assert "largest difference 0 (bit for bit)" in out
    assert run("replay", str(log_path), "--json") == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["max_abs_diff"] == 0.0 and rep["bit_exact"] is True
    new = tmp_path / "steady.mcap"
    assert run("replay", str(log_path), "--estimator", "form=steady", "--out", str(new)) == 0
    assert "NOT bit for bit" in capsys.readouterr().out and new.exists()
    assert run("inspect", str(log_path), "--json") == 0
    ins = json.loads(capsys.readouterr().out)
    assert [v["datagrams_in"] for v in ins["vehicles"]] == [rep["steps"]] * 8
    with open_log(log_path) as log:
        safety = next(iter(log.json(topics.SAFETY))).obj
    # (a 4 s mission is fast enough to break the rotor limit: inspect reports what was logged)
    assert ins["first_violation"] == safety["first_violation"] and ins["status"] == "complete"


def test_decoding_in_a_worker_process_gives_the_same_replay(log_path, tmp_path):
    here = replay(log_path, workers=False)
    there = replay(log_path, workers=True)
    assert there.bit_exact and there.max_abs_diff == 0.0
    for name in ("steps", "steps_compared", "datagrams", "frames", "rejected_frames"):
        assert getattr(there, name) == getattr(here, name), name
    damaged = tmp_path / "damaged.mcap"
    _damaged_copy(log_path, damaged)
    est = {}
    for w in (False, True):
        seen = []
        replay(damaged, workers=w, on_step=lambda st, seen=seen: seen.append(st.estimate))
        est[w] = np.stack(seen)
    assert np.array_equal(est[False], est[True])


def test_the_chunk_index_gives_the_records_a_full_scan_gives(tmp_path):
    """`raw_messages` picks chunks through the summary's chunk index; a linear scan of the
    whole file (no index) finds the very same records in the same order."""
    from mcap.reader import NonSeekingReader

    sc = short_scenario()
    traj = plan_for_time(plan_path(sc), sc, 2.0).trajectory
    path = tmp_path / "decoded.mcap"
    run_logged(sc, traj, path)  # every frame decoded too: ~5 messages a datagram
    with open_log(path) as log:
        wanted = [t for t in log.topics() if t.startswith("/mavlink/in/")]
        indexed = list(log.raw_messages(wanted))
    with open(path, "rb") as f:
        scanned = [
            (c.topic, m.log_time, m.publish_time, m.data)
            for _s, c, m in NonSeekingReader(f).iter_messages(wanted, log_time_order=False)
        ]
    assert indexed == scanned and len(indexed) == 8 * 201
