"""Opt-in profiling of a SITL process: ``MQS_PROFILE_DIR=DIR`` makes each vehicle and the
fusion center run under cProfile and write ``DIR/<name>.prof`` when it ends (read it with
``python -m pstats``). Off (no cost) when the variable is unset.

cProfile times wall clock by default, which in lockstep charges a process for the time it
waits for the others (and for being preempted inside ``sendto`` by the receiver it woke);
``MQS_PROFILE_CLOCK=cpu`` times this process's CPU seconds instead (what each function costs
the machine)."""

from __future__ import annotations

import cProfile
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

ENV_VAR = "MQS_PROFILE_DIR"
CLOCK_VAR = "MQS_PROFILE_CLOCK"
T = TypeVar("T")


def profiled(name: str, fn: Callable[[], T]) -> T:
    """Run ``fn()``; under cProfile into ``$MQS_PROFILE_DIR/<name>.prof`` if that is set."""
    out_dir = os.environ.get(ENV_VAR)
    if not out_dir:
        return fn()
    clock = os.environ.get(CLOCK_VAR, "wall")
    if clock not in ("wall", "cpu"):
        raise ValueError(f"{CLOCK_VAR}={clock!r}; valid: wall, cpu")
    prof = cProfile.Profile(time.process_time) if clock == "cpu" else cProfile.Profile()
    try:
        return prof.runcall(fn)
    finally:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        prof.dump_stats(str(Path(out_dir) / f"{name}.prof"))
