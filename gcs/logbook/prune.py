"""`mqs log prune`: the log folder kept to its newest runs. Every run writes one MCAP log
(~57 MB for the default SITL run, ~235 MB for a 200 s in-process run), so `logs/` grows
without bound unless pruned.

Only run logs are touched: ``*.mcap`` files directly in the folder, with the ``.rrd``
recording of the same name beside them (what `mqs view` writes); nothing else, and nothing in
a subfolder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gcs.errors import LogError


@dataclass(frozen=True)
class LogFolder:
    """The run logs of one folder, newest first, and their bytes."""

    logs: list[Path]
    total_bytes: int


def scan_folder(folder: str | Path) -> LogFolder:
    """The ``*.mcap`` logs directly in ``folder``, newest first (by modification time)."""
    d = Path(folder)
    if not d.is_dir():
        raise LogError(f"log folder {d}: not a folder")
    logs = sorted(d.glob("*.mcap"), key=lambda p: (p.stat().st_mtime, p.name), reverse=True)
    return LogFolder(logs, sum(p.stat().st_size for p in logs))


def prune(folder: str | Path, keep: int, *, dry_run: bool = False) -> tuple[list[Path], int]:
    """Remove all but the ``keep`` newest run logs of ``folder`` (and each one's ``.rrd``):
    (the files removed, or that would be with ``dry_run``; the bytes they held)."""
    if keep < 0:
        raise LogError(f"--keep {keep}: must be a whole number >= 0")
    gone: list[Path] = []
    freed = 0
    for log in scan_folder(folder).logs[keep:]:
        for p in (log, log.with_suffix(".rrd")):
            if p.is_file():
                freed += p.stat().st_size
                gone.append(p)
                if not dry_run:
                    p.unlink()
    return gone, freed


def size_text(n_bytes: int) -> str:
    """A byte count as a person reads it (kB, MB, GB: powers of 1000)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.1f} {unit}"
    return f"{n_bytes} B"


def log_line(path: str | Path) -> str:
    """`log: PATH (size; the folder's runs and bytes, and how to prune them)`: the line a run
    ends with."""
    p = Path(path)
    size = size_text(p.stat().st_size) if p.is_file() else "not written"
    folder = scan_folder(p.parent)
    return (
        f"log: {p} ({size}; {p.parent} holds {len(folder.logs)} run logs, "
        f"{size_text(folder.total_bytes)}: mqs log prune --keep N)"
    )
