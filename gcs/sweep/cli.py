"""`mqs sweep SPEC`: a campaign of scenario overrides × seeds (docs/cli.md, "Campaigns")."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from gcs import json_out
from gcs.command import whole_number


def _workers(text: str) -> int:
    return whole_number(text, 1, 1024)


def cmd_sweep(args: argparse.Namespace) -> int:
    from gcs.sweep.runner import run_campaign
    from gcs.sweep.spec import load_spec

    campaign = load_spec(args.spec)
    out = Path(args.out) if args.out else Path("logs") / f"sweep-{Path(args.spec).stem}.csv"
    tty = sys.stderr.isatty()
    last = [0.0]

    def progress(done: int, total: int, failed: int, eta_s: float | None) -> None:
        if args.json:
            return
        now = time.monotonic()
        if done < total and now - last[0] < (0.2 if tty else 5.0):
            return
        last[0] = now
        eta = "" if eta_s is None else f", ETA {eta_s:.0f} s"
        line = f"sweep: {done}/{total} tasks done, {failed} failed{eta}"
        print(("\r" if tty else "") + line, end="\n" if (done == total or not tty) else "",
              file=sys.stderr, flush=True)  # fmt: skip

    where = f"the Dask cluster at {args.scheduler}" if args.scheduler else "local processes"
    if not args.json:
        n = len(campaign.tasks())
        print(f"sweep: {n} tasks ({campaign.n_seeds} seeds × {n // campaign.n_seeds} grid "
              f"points) on {where}; results to {out}", file=sys.stderr)  # fmt: skip
    report = run_campaign(
        campaign, out, workers=args.workers, scheduler=args.scheduler, progress=progress
    )
    figures: list[Path] = []
    if not args.no_figures:
        from gcs.scenario import parse_scenario
        from gcs.sweep.figures import write_figures

        base = parse_scenario(campaign.scenario_text, campaign.scenario_source)
        fig_dir = out.with_name(out.stem + "-figures")
        figures = write_figures(campaign, out, fig_dir, base.safety.delta_m)
    if args.json:
        print(json_out.dumps(report.to_dict() | {"figures": [str(f) for f in figures]}))
    else:
        print(
            f"sweep: {report.ran} tasks run ({report.skipped} done before, {report.failed} with "
            f"an error) in {report.wall_s:.1f} s; results: {report.out_path}"
        )
        if figures:
            print(f"figures: {figures[0].parent} ({', '.join(f.name for f in figures)})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="a campaign: scenario overrides × seeds, on local cores or a Dask cluster"
    )
    p.add_argument("spec", metavar="SPEC", help="the campaign's TOML file (docs/cli.md)")
    p.add_argument("--out", metavar="FILE.csv",
                   help="results, one row per task, resumed if it exists "
                        "(default logs/sweep-<SPEC name>.csv)")  # fmt: skip
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_workers, metavar="N",
                       help="local worker processes (default: one per core)")  # fmt: skip
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on the Dask distributed cluster at ADDRESS "
                            "(e.g. tcp://10.0.0.5:8786; pip install 'mqs[cluster]')")  # fmt: skip
    p.add_argument(
        "--no-figures",
        action="store_true",
        help="no figures at the end (default: beside the results, in FILE-figures/)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(handler=cmd_sweep)
