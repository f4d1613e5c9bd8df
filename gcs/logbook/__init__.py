"""The MCAP logbook: every frame in and out of the fusion center, estimates, plan, truth, metadata.

Modules: `topics` (topic names), `encoding` (JSON payloads, exact arrays, JSON schemas),
`foxglove` (Foxglove well-known schemas), `runinfo` (run metadata), `writer` (the crash-safe
`Logbook`), `offload` (`LogbookProcess`: the same API, written by a child process),
`mavdecode` (raw frame → fields), `reader` (`open_log`), `recover` (salvage a truncated log),
`cli` (`mqs log ...`).
"""

from gcs.logbook.offload import LogbookProcess
from gcs.logbook.reader import LogReader, open_log
from gcs.logbook.recover import RecoverReport, recover
from gcs.logbook.writer import Logbook, default_log_path

__all__ = [
    "LogReader",
    "Logbook",
    "LogbookProcess",
    "RecoverReport",
    "default_log_path",
    "open_log",
    "recover",
]
