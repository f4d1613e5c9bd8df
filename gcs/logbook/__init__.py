"""The MCAP logbook: every frame in and out of the fusion center, estimates, plan, truth, metadata.

Modules: `topics` (topic names), `encoding` (JSON payloads, exact arrays, JSON schemas),
`foxglove` (Foxglove well-known schemas), `runinfo` (run metadata), `writer` (the crash-safe
`Logbook`), `offload` (`LogbookProcess`: the same API, written by a child process),
`mavdecode` (raw frame → fields), `reader` (`open_log`), `recover` (salvage a truncated log),
`runlog` (`RunLog`: what both engines write a run through), `engine_observer` (the in-process
engine's frames), `replay` (`replay`), `inspect` (`inspect_log`), `cli` (`mqs log ...`,
`mqs replay`, `mqs inspect`).
"""

from gcs.logbook.offload import LogbookProcess
from gcs.logbook.reader import LogReader, open_log
from gcs.logbook.recover import RecoverReport, recover
from gcs.logbook.runlog import RunLog
from gcs.logbook.writer import Logbook, default_log_path

__all__ = [
    "LogReader",
    "Logbook",
    "LogbookProcess",
    "RecoverReport",
    "RunLog",
    "default_log_path",
    "open_log",
    "recover",
]
