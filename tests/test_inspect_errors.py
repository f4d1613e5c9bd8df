"""Bad files for `mqs replay` and `mqs inspect`: one line on stderr, exit status 2."""

from __future__ import annotations

import argparse
import sys

import pytest
from mcap.writer import Writer

from gcs.errors import MqsError
from gcs.logbook import cli as logbook_cli
from gcs.logbook.runlog import RunLog
from gcs.logbook.topics import Direction


def run_cli(argv: list[str]) -> int:
    """What `gcs.cli.main` does with a registered handler (until the lead wires it in)."""
    try:
        from gcs.cli import build_parser

        parser = build_parser()
        if "inspect" not in parser._subparsers._group_actions[0].choices:
            raise ImportError
    except ImportError:
        parser = argparse.ArgumentParser(prog="mqs")
        logbook_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except MqsError as exc:
        print(f"mqs {args.command}: error: {exc}", file=sys.stderr)
        return 2


def _bad_files(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("not a log at all\n")
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="some-other-tool 1.0")
        w.finish()
    good = tmp_path / "good.mcap"
    with RunLog(good, decode=()) as log:
        for k in range(200):
            log.datagram(Direction.IN, 1, bytes(range(200)) * 3, k * 10_000_000)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    return {
        "missing": (tmp_path / "nope.mcap", "does not exist"),
        "empty": (empty, "is empty"),
        "not mcap": (text, "not an MCAP file"),
        "other tool": (other, "not written by mqs"),
        "truncated": (truncated, "truncated"),
    }


@pytest.mark.parametrize("command", ["inspect", "replay"])
def test_bad_files_give_one_line_and_exit_2(tmp_path, capsys, command):
    for label, (path, words) in _bad_files(tmp_path).items():
        code = run_cli([command, str(path)])
        err = capsys.readouterr().err
        assert code == 2, label
        assert err.count("\n") == 1 and words in err and str(path) in err, (label, err)
        assert err.startswith(f"mqs {command}: error: ")


def test_replay_of_a_log_without_run_metadata_says_what_is_missing(tmp_path, capsys):
    path = tmp_path / "bare.mcap"
    with RunLog(path, decode=()) as log:
        log.datagram(Direction.IN, 1, b"\xfd", 0)
    assert run_cli(["replay", str(path)]) == 2
    err = capsys.readouterr().err
    assert "cannot be replayed" in err and "mqs.plan" in err and err.count("\n") == 1
    # inspect still reads it
    assert run_cli(["inspect", str(path)]) == 0
    assert "sysid" in capsys.readouterr().out


def test_bad_estimator_key_is_a_one_line_error(tmp_path, capsys):
    path = tmp_path / "bare.mcap"
    with RunLog(path, decode=()) as log:
        log.datagram(Direction.IN, 1, b"\xfd", 0)
    assert run_cli(["replay", str(path), "--estimator", "gain=2"]) == 2
    err = capsys.readouterr().err
    assert "'gain' is unknown" in err and "form" in err
