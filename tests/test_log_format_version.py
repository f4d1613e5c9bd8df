"""The log's format version is read back: `mqs replay`, `inspect`, `view` and `report` refuse a
log whose version this mqs does not read (newer, missing, unparseable) with one line naming the
file, its version and the versions it reads, exit status 2; a current log still passes."""

from __future__ import annotations

import subprocess
import sys

import pytest
from engine_scenarios import short_scenario
from mcap.reader import make_reader
from mcap.writer import Writer

from gcs.cli import main
from gcs.logbook import open_log
from gcs.logbook.engine_observer import run_logged
from gcs.logbook.reader import READABLE_FORMAT_VERSIONS
from gcs.logbook.topics import FORMAT_VERSION
from gcs.logbook.writer import IDENTITY_METADATA
from gcs.planning.plan import plan_for_time, plan_path

T_S = 2.0
COMMANDS = ("replay", "inspect", "view", "report")


def _argv(command: str, log, tmp_path) -> list[str]:
    if command == "view":
        return ["view", str(log), "--rrd", str(tmp_path / f"{log.stem}.rrd")]
    if command == "report":
        return ["report", str(log), "--out", str(tmp_path / f"report-{log.stem}")]
    return [command, str(log)]


def _with_format(src, dst, version: str | None) -> None:
    """Copy the log `src` to `dst` through mcap's public reader and writer, its format version
    set to `version` (None: the key dropped)."""
    with open(src, "rb") as f, open(dst, "xb") as out:
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        assert summary is not None
        writer = Writer(out, chunk_size=16 * 1024)
        writer.start(header.profile, header.library)
        schemas = {
            sid: writer.register_schema(s.name, s.encoding, s.data)
            for sid, s in summary.schemas.items()
        }
        channels = {
            cid: writer.register_channel(
                c.topic, c.message_encoding, schemas.get(c.schema_id, 0), dict(c.metadata)
            )
            for cid, c in summary.channels.items()
        }
        for rec in reader.iter_metadata():
            data = dict(rec.metadata)
            if rec.name == IDENTITY_METADATA:
                data.pop("format")
                if version is not None:
                    data["format"] = version
            writer.add_metadata(rec.name, data)
        for a in reader.iter_attachments():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            writer.add_message(
                channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence
            )
        writer.finish()


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A current log of a short in-process run, and copies of it at other format versions."""
    sc = short_scenario()
    path_plan = plan_path(sc)
    traj = plan_for_time(path_plan, sc, T_S).trajectory
    folder = tmp_path_factory.mktemp("format")
    current = folder / "current.mcap"
    run_logged(sc, traj, current, waypoints_m=path_plan.waypoints_m)
    others = {}
    for name, version in (("newer", str(FORMAT_VERSION + 1)), ("missing", None), ("junk", "1.x")):
        others[name] = folder / f"{name}.mcap"
        _with_format(current, others[name], version)
    return current, others


def test_the_writer_writes_the_version_the_reader_reads(logs):
    current, _others = logs
    assert FORMAT_VERSION in READABLE_FORMAT_VERSIONS
    with open_log(current) as log:
        assert log.format_version == FORMAT_VERSION
        assert log.metadata()[IDENTITY_METADATA]["format"] == str(FORMAT_VERSION)


@pytest.mark.parametrize("command", COMMANDS)
def test_a_log_of_another_version_is_one_line_and_exit_2(logs, command, tmp_path, capsys):
    _current, others = logs
    shown = {
        "newer": f"has format version '{FORMAT_VERSION + 1}';",
        "missing": "has no format version (no 'format' in its 'mqs.log' metadata);",
        "junk": "has format version '1.x';",
    }
    for name, log in others.items():
        assert main(_argv(command, log, tmp_path)) == 2
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1, err
        assert err.startswith(f"mqs {command}: error: log {log} {shown[name]}"), err
        readable = " or ".join(map(str, READABLE_FORMAT_VERSIONS))
        assert err.endswith(f"; this mqs reads format version {readable}\n"), err


def test_the_refusal_as_a_user_sees_it(logs, tmp_path):
    """The real command line: exit status 2, one line on stderr, no traceback."""
    _current, others = logs
    proc = subprocess.run(
        [sys.executable, "-m", "gcs", "inspect", str(others["newer"])],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == "", proc
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert f"has format version '{FORMAT_VERSION + 1}'" in proc.stderr


@pytest.mark.parametrize("command", COMMANDS)
def test_a_current_log_still_passes(logs, command, tmp_path, capsys):
    current, _others = logs
    status = main(_argv(command, current, tmp_path))
    out, err = capsys.readouterr()
    if command == "report":  # 1: the 2 s run is not feasible, its report is written all the same
        assert status in (0, 1) and "summary:" in out, err
    else:
        assert status == 0, err
