"""Running one `mqs` command: parse, call its handler, and turn what went wrong into one line
and an exit status. The full CLI (`gcs.cli`) and a launcher's forked vehicle (which needs only
`gcs.sitl.cli`'s parser) run commands through here.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence

from gcs.errors import MqsError, Terminated, raise_terminated
from gcs.limits import MAX_TOTAL_TIME_S
from gcs.sitl.lifeline import watch_from_env

Handler = Callable[[argparse.Namespace], int]
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for a writer whose reader left


class OneLineParser(argparse.ArgumentParser):
    """argparse with usage errors as one line (`mqs run: error: …; see mqs run --help`) and
    exit status 2; subcommand parsers inherit the class."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def user_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [MqsError]
    for module, name in (
        ("estimator.errors", "EstimatorError"),
        ("vehicle_sim.errors", "VehicleError"),
        ("mavwire.errors", "WireError"),
    ):
        try:
            mod = __import__(module, fromlist=[name])
            errors.append(getattr(mod, name))
        except (ImportError, AttributeError):
            continue
    return tuple(errors)


def run_command(
    argv: Sequence[str] | None, build_parser: Callable[[], argparse.ArgumentParser]
) -> int:
    """Parse ``argv`` with ``build_parser()`` and run its command's handler: the exit status.
    Errors meant for the user are one line on stderr (status 2, or the error's own);
    Ctrl-C is 130, SIGTERM 143, a closed output pipe 141."""
    watch_from_env()  # a child of `mqs run`: end with it, however it ends
    on_main = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, raise_terminated) if on_main else None
    try:
        return _dispatch(build_parser(), argv)
    except Terminated:  # before the command started (its own handler prints why)
        return Terminated.exit_status
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def _dispatch(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    args, extra = parser.parse_known_args(argv)
    if extra:  # named by the subcommand that did not take them, not by `mqs`
        prog = " ".join(["mqs", *(w for w in (getattr(args, "command", None),) if w)])
        parser.exit(
            2, f"{prog}: error: unrecognized arguments: {' '.join(extra)} (see {prog} --help)\n"
        )
    handler: Handler | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 0
    try:
        status = handler(args)
        sys.stdout.flush()  # inside the try: a closed pipe shows here, not at exit
        return status
    except BrokenPipeError:
        # The reader went away (`mqs inspect LOG | head`): stop writing, no traceback.
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return EXIT_BROKEN_PIPE
    except user_errors() as exc:
        print(f"mqs {args.command}: error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_status", 2)
    except KeyboardInterrupt:
        print(f"mqs {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"mqs {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return Terminated.exit_status


# --- argparse types: the command line's numbers, checked once ----------------------------------


def number_arg(text: str, ok: Callable[[float], bool], what: str) -> float:
    """argparse type helper: a finite number for which ``ok`` holds (``what`` says which)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or not ok(value):
        raise argparse.ArgumentTypeError(f"expected a finite number {what}, got {text!r}")
    return value


def positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    return number_arg(text, lambda v: v > 0, "> 0")


def probability(text: str) -> float:
    """argparse type: a probability strictly between 0 and 1."""
    return number_arg(text, lambda v: 0 < v < 1, "strictly between 0 and 1")


def whole_number(text: str, low: int, high: int) -> int:
    """argparse type helper: a whole number in low..high."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(f"expected a whole number in {low}..{high}, got {text!r}")
    return value


def runs_count(text: str) -> int:
    """argparse type: a whole number of runs, 1 to 100 000."""
    return whole_number(text, 1, 100_000)


def step_count(text: str) -> int:
    """argparse type: a whole number of steps, 1 to 1 000 000."""
    return whole_number(text, 1, 1_000_000)


def non_negative(text: str) -> float:
    """argparse type: a finite number >= 0."""
    return number_arg(text, lambda v: v >= 0, ">= 0")


def mission_time(text: str) -> float:
    """argparse type: a duration of sim time, s: > 0 and at most `MAX_TOTAL_TIME_S`."""
    return number_arg(
        text,
        lambda v: 0 < v <= MAX_TOTAL_TIME_S,
        f"> 0 and <= {MAX_TOTAL_TIME_S:g} s (one day of sim time: a run keeps every step)",
    )
