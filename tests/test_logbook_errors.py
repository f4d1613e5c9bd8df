"""Every bad input gets a typed, one-line LogError naming the file/field and what is valid."""

from __future__ import annotations

import argparse

import pytest
from mcap.writer import Writer

from gcs.errors import LogError, MqsError
from gcs.logbook import Logbook, open_log, recover
from gcs.logbook.cli import register
from gcs.logbook.topics import Direction


@pytest.fixture()
def good_log(tmp_path):
    path = tmp_path / "good.mcap"
    with Logbook(path) as lb:
        for k in range(200):
            lb.frame(Direction.OUT, 2, "HEARTBEAT", bytes([k % 256]) * 20, {"k": k}, k * 1000)
    return path


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_log_error_is_a_user_error():
    assert issubclass(LogError, MqsError) and issubclass(LogError, ValueError)


@pytest.mark.parametrize("fn", [open_log, lambda p: recover(p, p.parent / "out.mcap")])
def test_bad_files_are_named_with_their_fault(tmp_path, good_log, fn):
    other = tmp_path / "other.mcap"
    w = Writer(str(other))
    w.start(profile="", library="some-other-tool/1.0")
    cid = w.register_channel("/x", "json", 0)
    w.add_message(cid, 0, b"{}", 0)
    w.finish()
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "text.mcap").write_text("this is not a log\n")
    (tmp_path / "dir.mcap").mkdir()
    cases = {
        tmp_path / "missing.mcap": "does not exist",
        tmp_path / "empty.mcap": "is empty",
        tmp_path / "text.mcap": "is not an MCAP file",
        tmp_path / "dir.mcap": "is a directory",
        other: "was not written by mqs",
    }
    for path, why in cases.items():
        with pytest.raises(LogError) as exc:
            fn(path)
        msg = _one_line(exc)
        assert str(path) in msg and why in msg, msg


def test_truncated_log_is_refused_by_the_reader_with_the_fix(tmp_path, good_log):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good_log.read_bytes()[:-100])
    with pytest.raises(LogError) as exc:
        open_log(cut)
    msg = _one_line(exc)
    assert "truncated" in msg and "mqs log recover" in msg


def test_recover_refuses_header_only_and_existing_output(tmp_path, good_log):
    header_only = tmp_path / "h.mcap"
    lb = Logbook(tmp_path / "live.mcap", background_flush=False)
    header_only.write_bytes((tmp_path / "live.mcap").read_bytes())  # like a 1 MiB-chunk crash
    lb.close()
    with pytest.raises(LogError, match="nothing to salvage"):
        recover(header_only, tmp_path / "o.mcap")
    assert not (tmp_path / "o.mcap").exists()  # no half-written output is left behind
    with pytest.raises(LogError, match="is the input"):
        recover(good_log, good_log.parent / "good.mcap")
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"keep me")
    with pytest.raises(LogError, match="already exists"):
        recover(good_log, existing)
    assert existing.read_bytes() == b"keep me"


def test_writer_rejects_bad_arguments_by_name(tmp_path):
    with pytest.raises(LogError, match="does not exist"):
        Logbook(tmp_path / "no" / "such" / "dir.mcap")
    with pytest.raises(LogError, match="is a directory"):
        Logbook(tmp_path)
    with pytest.raises(LogError, match="chunk_size"):
        Logbook(tmp_path / "c.mcap", chunk_size=10)
    with pytest.raises(LogError, match="flush_interval_s"):
        Logbook(tmp_path / "f.mcap", flush_interval_s=0)
    with Logbook(tmp_path / "w.mcap") as lb:
        bad_frames = [
            (("in", 1, "HEARTBEAT", b"x", {}, 0), "direction"),
            ((Direction.IN, 256, "HEARTBEAT", b"x", {}, 0), "sysid 256"),
            ((Direction.IN, 1, "heartbeat", b"x", {}, 0), "msg_name 'heartbeat'"),
            ((Direction.IN, 1, "HEARTBEAT", "x", {}, 0), "must be bytes"),
            ((Direction.IN, 1, "HEARTBEAT", b"x", {}, -5), "t_sim_ns -5 is negative"),
            ((Direction.IN, 1, "HEARTBEAT", b"x", {}, 0.5), "t_sim_ns 0.5"),
        ]
        for args, why in bad_frames:
            with pytest.raises(LogError, match=why):
                lb.frame(*args)
        with pytest.raises(LogError, match="topic 'fc'"):
            lb.json("fc", "x", {}, 0)
        with pytest.raises(LogError, match="cannot be logged as JSON"):
            lb.json("/fc/x", "x", {"a": object()}, 0)
        with pytest.raises(LogError, match="key 1"):
            lb.metadata("m", {1: "a"})
        with pytest.raises(LogError, match="agent_id 0"):
            lb.truth(0, 0, {})
    with pytest.raises(LogError, match="is closed"):
        lb.json("/safety", "s", {}, 0)
    with open_log(tmp_path / "w.mcap") as log:  # the rejected calls wrote nothing
        assert log.statistics().message_count == 0


def test_cli_recover_prints_what_it_kept_and_raises_on_bad_input(tmp_path, good_log, capsys):
    parser = argparse.ArgumentParser(prog="mqs")
    register(parser.add_subparsers(dest="command"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good_log.read_bytes()[: len(good_log.read_bytes()) * 2 // 3])
    out = tmp_path / "fixed.mcap"
    args = parser.parse_args(["log", "recover", str(cut), str(out)])
    assert args.handler(args) == 0
    with open_log(out) as log:
        kept = log.statistics().message_count
    assert 0 < kept < 400
    assert f"kept {kept} messages" in capsys.readouterr().out
    args = parser.parse_args(["log", "recover", str(tmp_path / "nope.mcap"), str(out) + "2"])
    with pytest.raises(LogError, match="does not exist"):
        args.handler(args)
