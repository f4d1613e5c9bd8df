"""The console script starts, and its version is the package metadata's."""

import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

from gcs.cli import main

SCRIPT = Path(sys.executable).with_name("mqs")


def test_console_script_version_matches_metadata():
    out = subprocess.run(
        [str(SCRIPT), "--version"], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout.strip() == f"mqs {version('mqs')}"


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "run" in capsys.readouterr().out


def test_every_subcommand_has_help(capsys):
    from gcs.cli import build_parser

    parser = build_parser()
    sub_actions = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    assert sub_actions, "mqs has no subcommands"
    for name in sub_actions[0].choices:
        with pytest.raises(SystemExit) as exc:
            main([*name.split(), "--help"])
        assert exc.value.code == 0, name


def test_the_progress_line_is_for_a_terminal_and_says_time_speed_and_eta():
    """#23 item 6: a SITL flight was silent for a minute; the line gives sim time, × real
    time and ETA on a terminal, and nothing on a pipe or a file."""
    import io

    from gcs.cli_mission import Progress

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty, pipe = Tty(), io.StringIO()
    for stream in (tty, pipe):
        p = Progress(stream, dt_s=0.01)
        p.steps(0, 5001)
        p.steps(5001, 5001)
    assert pipe.getvalue() == ""
    assert tty.getvalue().endswith("\n") and "flying: 100 %" in tty.getvalue()
    line = Progress(tty, dt_s=0.01).line(1850, 5001, wall_s=4.0, flown=1600)
    assert line.startswith("flying:  36 % (t = 18.5 / 50.0 s, 4.0× real time, ETA 8 s)")
