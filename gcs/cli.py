"""The `mqs` command line: a thin layer that parses arguments and calls library functions.

Each subcommand lives in its own module and registers itself on the parser; a command handler
returns the process exit status (`gcs.command` runs it: one-line errors, signals).
"""

from __future__ import annotations

from gcs.threads import one_blas_thread

one_blas_thread()  # before numpy is first imported (gcs/threads.py says why)

import argparse  # noqa: E402
import sys  # noqa: E402
from collections.abc import Sequence  # noqa: E402

from gcs import __version__  # noqa: E402
from gcs.command import OneLineParser, run_command  # noqa: E402


def _cmd_scenario_show(args: argparse.Namespace) -> int:
    from gcs.scenario import default_scenario_text

    sys.stdout.write(default_scenario_text())
    return 0


def _cmd_scenario_check(args: argparse.Namespace) -> int:
    from gcs.errors import PlanningError, ScenarioError
    from gcs.planning.plan import plan_path
    from gcs.scenario import load_scenario

    sc = load_scenario(args.file)
    try:  # reachable: a start or goal the planner refuses is not a valid scenario
        path = plan_path(sc)
    except PlanningError as exc:
        raise ScenarioError(f"{sc.source}: [planning]: {exc}") from None
    print(
        f"{sc.source}: valid — {sc.n_agents} agents (3 leaders), "
        f"{len(sc.graph.edges)} relative measurements, {len(sc.obstacles)} obstacles, "
        f"Δt = {sc.dt_s:g} s, seed {sc.seed}; A* path of {len(path.waypoints_m)} waypoints, "
        f"{path.length_m:.1f} m"
    )
    if args.explain:
        from gcs.scenario_explain import explain

        print()
        print(explain(sc))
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
    from gcs.sweep import cli as sweep_cli
    from gcs.viz import cli as viz_cli

    cli_mission.register(sub)
    sitl_cli.register(sub)
    viz_cli.register(sub)
    log_cli.register(sub)
    sweep_cli.register(sub)
    scenario = sub.add_parser("scenario", help="inspect scenario files")
    scenario_sub = scenario.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    show = scenario_sub.add_parser("show", help="print the embedded default scenario (TOML)")
    show.set_defaults(handler=_cmd_scenario_show)
    check = scenario_sub.add_parser(
        "check", help="validate a scenario file, plan its path, and summarise it"
    )
    check.add_argument("file", metavar="FILE", help="scenario TOML file")
    check.add_argument("--explain", action="store_true",
                       help="print every value it resolves to, defaults marked")  # fmt: skip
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
    """`mqs ARGV`: the exit status."""
    return run_command(argv, build_parser)


if __name__ == "__main__":
    sys.exit(main())
