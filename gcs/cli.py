"""The `mqs` command line: a thin layer that parses arguments and calls library functions.

Each subcommand lives in its own module and registers itself through `COMMANDS`; a command
handler returns the process exit status. Errors meant for the user (bad files, bad values)
derive from one of `USER_ERRORS` and are printed as a single line with exit status 2.
"""

from __future__ import annotations

import os

# The filter's matrices are small (4N×4N): BLAS threads only contend for the two cores with the
# vehicle processes, and made a run ~4× slower here. Set before numpy is first imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402

from gcs import __version__  # noqa: E402
from gcs.errors import MqsError, Terminated, raise_terminated  # noqa: E402

Handler = Callable[[argparse.Namespace], int]
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for a writer whose reader left


class OneLineParser(argparse.ArgumentParser):
    """argparse with usage errors as one line (`mqs run: error: …; see mqs run --help`) and
    exit status 2; subcommand parsers inherit the class."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _user_errors() -> tuple[type[BaseException], ...]:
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


def _cmd_scenario_show(args: argparse.Namespace) -> int:
    from gcs.scenario import default_scenario_text

    sys.stdout.write(default_scenario_text())
    return 0


def _cmd_scenario_check(args: argparse.Namespace) -> int:
    from gcs.scenario import load_scenario

    sc = load_scenario(args.file)
    print(
        f"{sc.source}: valid — {sc.n_agents} agents (3 leaders), "
        f"{len(sc.graph.edges)} relative measurements, {len(sc.obstacles)} obstacles, "
        f"Δt = {sc.dt_s:g} s, seed {sc.seed}"
    )
    return 0


def _cmd_scenario_generate(args: argparse.Namespace) -> int:
    from gcs.scenario import parse_scenario
    from gcs.scenario_generate import generate_scenario_text

    text = generate_scenario_text(args.agents, args.spacing_m)
    parse_scenario(text, "<generated>")  # it must load, or the generator has a bug
    sys.stdout.write(text)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="mqs",
        description=(
            "Multi-quadcopter SITL over MAVLink: continuum-deformation coordination "
            "with cooperative localization."
        ),
    )
    parser.add_argument("--version", action="version", version=f"mqs {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from gcs import cli_mission
    from gcs.logbook import cli as log_cli
    from gcs.sitl import cli as sitl_cli
    from gcs.viz import cli as viz_cli

    cli_mission.register(sub)
    sitl_cli.register(sub)
    viz_cli.register(sub)
    log_cli.register(sub)
    scenario = sub.add_parser("scenario", help="inspect scenario files")
    scenario_sub = scenario.add_subparsers(dest="scenario_command", metavar="ACTION")
    scenario.set_defaults(handler=lambda _args: scenario.print_help() or 0)
    show = scenario_sub.add_parser("show", help="print the embedded default scenario (TOML)")
    show.set_defaults(handler=_cmd_scenario_show)
    check = scenario_sub.add_parser("check", help="validate a scenario file and summarise it")
    check.add_argument("file", metavar="FILE", help="scenario TOML file")
    check.set_defaults(handler=_cmd_scenario_check)
    gen = scenario_sub.add_parser(
        "generate", help="print a scenario with N agents on a lattice (scaling studies)"
    )
    gen.add_argument("--agents", type=int, required=True, metavar="N", help="4 … 4096 agents")
    gen.add_argument(
        "--spacing-m", type=float, default=2.0, metavar="M", help="lattice spacing (default 2)"
    )
    gen.set_defaults(handler=_cmd_scenario_generate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from gcs.sitl.lifeline import watch_from_env

    watch_from_env()  # a child of `mqs run`: end with it, however it ends
    on_main = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, raise_terminated) if on_main else None
    try:
        return _main(argv)
    except Terminated:  # before the command started (its own handler prints why)
        return Terminated.exit_status
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
    except _user_errors() as exc:
        print(f"mqs {args.command}: error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_status", 2)
    except KeyboardInterrupt:
        print(f"mqs {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"mqs {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return Terminated.exit_status


if __name__ == "__main__":
    sys.exit(main())
