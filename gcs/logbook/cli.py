"""`mqs log ...`, `mqs replay` and `mqs inspect` over the logbook library (the lead wires
`register` into gcs.cli; it adds all three).

Handlers return the exit status; bad input raises `LogError`, which the CLI's main prints as
one line with exit status 2.
"""

from __future__ import annotations

import argparse

from gcs import json_out
from gcs.command import positive
from gcs.logbook.recover import recover


def _cmd_recover(args: argparse.Namespace) -> int:
    report = recover(args.input, args.output)
    print(
        f"mqs log recover: kept {report.messages_kept} messages in {report.chunks_kept} chunks "
        f"({report.bytes_read} bytes of {args.input}) -> {args.output}; {report.reason}"
    )
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from gcs.logbook.replay import replay

    speed = 1.0 if args.realtime and args.speed is None else args.speed
    rep = replay(args.log, filter_settings=args.estimator or None, out_path=args.out, speed=speed)
    if args.json:
        print(json_out.dumps(rep.to_dict()))
    else:
        what = "bit for bit" if rep.bit_exact else "NOT bit for bit"
        first = (
            ""
            if rep.first_diff_step is None
            else f", first difference at step {rep.first_diff_step}"
        )
        print(
            f"mqs replay: {rep.steps} steps ({rep.datagrams} datagrams, {rep.frames} frames, "
            f"{rep.rejected_frames} rejected) in {rep.wall_time_s:.2f} s "
            f"({rep.speed_vs_real_time:.0f}× real time)"
        )
        print(
            f"estimates vs the log: {rep.steps_compared} steps compared, largest difference "
            f"{rep.max_abs_diff:.17g} ({what}{first})"
        )
        if rep.out_path:
            print(f"new log: {rep.out_path}")
    # a plain replay must reproduce the log; a what-if replay is expected to differ
    return 0 if rep.bit_exact or args.estimator else 1


def _cmd_inspect(args: argparse.Namespace) -> int:
    from gcs.logbook.inspect import format_report, inspect_log, report_json

    rep = inspect_log(args.log)
    print(report_json(rep) if args.json else format_report(rep))
    return 0


def register_replay(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """`mqs replay LOG [--estimator KEY=VALUE ...] [--out FILE] [--realtime | --speed X]`."""
    p = subparsers.add_parser(
        "replay",
        help="re-run a log's measurements through the filter; exact check or what-if",
        description=(
            "Feed the logged measurement frames through the same parser and filter and compare "
            "with the logged estimates (exit 1 unless bit for bit). With --estimator, re-run "
            "with other filter settings and write a new log (exit 0: a what-if run is not "
            "expected to match)."
        ),
    )
    p.add_argument("log", metavar="LOG", help="an mqs .mcap run log")
    p.add_argument(
        "--estimator",
        action="append",
        metavar="KEY=VALUE",
        help="filter setting to change, e.g. form=steady (repeatable)",
    )
    p.add_argument("--out", metavar="FILE", help="write the replayed run to this new log")
    p.add_argument("--realtime", action="store_true", help="play back at real time (--speed 1)")
    p.add_argument("--speed", type=positive, metavar="X", help="play back at X × real time")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(handler=_cmd_replay)
    return p


def register_inspect(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """`mqs inspect LOG [--json]`."""
    p = subparsers.add_parser(
        "inspect",
        help="counts, rates, gaps, drops, latency, rejections and safety of a log",
    )
    p.add_argument("log", metavar="LOG", help="an mqs .mcap run log (a recovered one too)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(handler=_cmd_inspect)
    return p


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add `log` (with `recover IN OUT`), `replay` and `inspect` to the `mqs` subcommands;
    returns the `log` parser."""
    register_replay(subparsers)
    register_inspect(subparsers)
    log = subparsers.add_parser("log", help="work with MCAP run logs (recover, prune)")
    log_sub = log.add_subparsers(dest="log_command", metavar="LOG_COMMAND", required=True)
    rec = log_sub.add_parser(
        "recover",
        help="salvage a truncated log (e.g. after a crash) into a valid MCAP file",
        description="Copy every complete chunk of IN into the new file OUT, with a summary.",
    )
    rec.add_argument("input", metavar="IN", help="the truncated .mcap log")
    rec.add_argument("output", metavar="OUT", help="the new .mcap file (must not exist)")
    rec.set_defaults(handler=_cmd_recover)
    pr = log_sub.add_parser(
        "prune",
        help="remove all but the newest N run logs of a folder (and their .rrd recordings)",
    )
    pr.add_argument("--keep", type=int, required=True, metavar="N", help="run logs to keep")
    pr.add_argument("--dir", default="logs", metavar="FOLDER", help="the folder (default logs)")
    pr.add_argument("--dry-run", action="store_true", help="say what would go, remove nothing")
    pr.set_defaults(handler=_cmd_prune)
    return log


def _cmd_prune(args: argparse.Namespace) -> int:
    from gcs.logbook.prune import prune, size_text

    gone, freed = prune(args.dir, args.keep, dry_run=args.dry_run)
    verb = "would remove" if args.dry_run else "removed"
    for p in gone:
        print(f"{verb} {p}")
    print(f"{verb} {len(gone)} files, {size_text(freed)}; kept the newest {args.keep} run logs")
    return 0
