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
