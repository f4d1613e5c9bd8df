"""`mqs log prune --keep N` and the size line a run ends with (#23 item 15)."""

from __future__ import annotations

import os

import pytest

from gcs.cli import main
from gcs.logbook.prune import log_line, prune, scan_folder, size_text


def _logs(folder, n):
    paths = []
    for i in range(n):
        p = folder / f"default-2026122{i}T000000Z.mcap"
        p.write_bytes(b"x" * (1000 * (i + 1)))
        os.utime(p, (1_000_000 + i, 1_000_000 + i))  # oldest first
        paths.append(p)
    return paths


def test_prune_keeps_the_newest_and_their_recordings_only(tmp_path):
    logs = _logs(tmp_path, 4)
    logs[0].with_suffix(".rrd").write_bytes(b"r" * 500)
    (tmp_path / "notes.txt").write_text("mine")
    sub = tmp_path / "report"
    sub.mkdir()
    (sub / "old.mcap").write_bytes(b"x")  # in a subfolder: never touched
    gone, freed = prune(tmp_path, 2, dry_run=True)
    assert all(p.exists() for p in gone) and freed == 1000 + 500 + 2000
    gone, freed = prune(tmp_path, 2)
    assert sorted(gone) == sorted([logs[0], logs[0].with_suffix(".rrd"), logs[1]])
    assert freed == 3500 and not any(p.exists() for p in gone)
    assert scan_folder(tmp_path).logs == [logs[3], logs[2]]
    assert (tmp_path / "notes.txt").exists() and (sub / "old.mcap").exists()


def test_the_cli_prunes_and_says_what_it_freed(tmp_path, capsys):
    _logs(tmp_path, 3)
    assert main(["log", "prune", "--keep", "1", "--dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.strip().endswith("removed 2 files, 3.0 kB; kept the newest 1 run logs")
    assert len(scan_folder(tmp_path).logs) == 1


@pytest.mark.parametrize(
    "argv, what",
    [(["--keep", "-1"], "--keep -1"), (["--keep", "1", "--dir", "/no/such"], "/no/such")],
)
def test_bad_prune_arguments_are_one_line(capsys, argv, what):
    assert main(["log", "prune", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and what in err


def test_a_run_ends_with_its_log_size_and_the_folder_total(tmp_path):
    logs = _logs(tmp_path, 2)
    line = log_line(logs[1])
    assert (
        line
        == f"log: {logs[1]} (2.0 kB; {tmp_path} holds 2 run logs, 3.0 kB: mqs log prune --keep N)"
    )
    assert size_text(57_300_000) == "57.3 MB" and size_text(12) == "12 B"
