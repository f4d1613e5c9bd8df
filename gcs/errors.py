"""Errors the ground station raises for bad input; the CLI turns each into one line and exit 2
(`exit_status`: a `RunStopped` is 4, the run could not finish)."""

import os
import signal
import sys
from types import FrameType


class MqsError(Exception):
    """Base of every user-facing error of the ground station (bad scenario, bad file, bad value)."""

    exit_status = 2


class ScenarioError(MqsError, ValueError):
    """A scenario file or value is invalid; the message names the file, key and value."""


class LogError(MqsError, ValueError):
    """An MCAP log cannot be written, read or recovered; the message names the file and why."""


class PlanningError(MqsError, ValueError):
    """No admissible plan: start or goal blocked, no grid path, or a degenerate trajectory."""


class RunStopped(MqsError):
    """The input was fine but the run could not finish (vehicles that never connected)."""

    exit_status = 4  # gcs.safety.EXIT_STOPPED


class Terminated(BaseException):
    """SIGTERM asked this process to stop (raised by the handler `gcs.command.run_command`
    installs), so that `finally` blocks and context managers run: logs close, temporary files
    go, children are torn down. A BaseException like KeyboardInterrupt: `except Exception` must
    not swallow it. The CLI exits with `exit_status`, what a shell reports for a process killed
    by SIGTERM."""

    exit_status = 143  # 128 + SIGTERM


def raise_terminated(signum: int, frame: FrameType | None) -> None:
    """A signal handler: raise :class:`Terminated` in the main thread, unless the signal came
    inside llvmlite: numba's compiled-code cache is read and written through llvmlite's ctypes
    callbacks, where an exception is printed, dropped, and the process would not stop. Then
    the signal is taken again 20 ms later (on SIGALRM), until it lands outside (llvmlite's
    Python code is thin: a compile spends most of its time in numba's, where raising is
    fine)."""
    if _inside_llvmlite(frame):
        # a timer signal, not a thread: starting a thread inside a handler can deadlock on
        # threading's own lock when the handler interrupted the main thread holding it
        signal.signal(signal.SIGALRM, lambda _alarm, later: raise_terminated(signum, later))
        signal.setitimer(signal.ITIMER_REAL, 0.02)
        return
    raise Terminated(f"stopped by signal {signum}")


def _inside_llvmlite(frame: FrameType | None) -> bool:
    llvmlite = sys.modules.get("llvmlite")
    if llvmlite is None or not llvmlite.__file__:
        return False
    root = os.path.dirname(llvmlite.__file__) + os.sep
    while frame is not None:
        if frame.f_code.co_filename.startswith(root):
            return True
        frame = frame.f_back
    return False
