"""The README's two commands are the ones CI runs: they cannot drift apart."""

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_command(marker: str) -> str:
    lines = (ROOT / "README.md").read_text().splitlines()
    i = lines.index(f"<!-- mqs:{marker} -->")
    assert lines[i + 1].startswith("```"), f"no code fence after the {marker} marker"
    return lines[i + 2]


def _ci_extract(marker: str) -> str:
    script = (ROOT / ".ci" / "run").read_text()
    fn = script[script.index("extract() {") : script.index("test_cmd=")]
    out = subprocess.run(
        ["bash", "-c", f"{fn}\nextract {marker}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    )
    return out.stdout.strip()


def test_ci_runs_the_readme_test_command():
    cmd = _readme_command("test-command")
    assert "pytest" in cmd
    assert _ci_extract("test-command") == cmd
    assert 'bash -c "$test_cmd"' in (ROOT / ".ci" / "run").read_text()


def test_run_command_sets_up_and_runs_mqs_run():
    cmd = _readme_command("run-command")
    assert cmd.startswith("python3.11 -m venv .venv")
    assert cmd.endswith("mqs run")
    assert _ci_extract("run-command") == cmd


def test_ci_treats_no_tests_collected_as_failure():
    script = (ROOT / ".ci" / "run").read_text()
    assert '"$rc" -eq 5' in script
