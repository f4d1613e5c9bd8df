"""`mqs log ...` subcommands over the logbook library (the lead wires `register` into gcs.cli).

Handlers return the exit status; bad input raises `LogError`, which the CLI's main prints as
one line with exit status 2.
"""

from __future__ import annotations

import argparse

from gcs.logbook.recover import recover


def _cmd_recover(args: argparse.Namespace) -> int:
    report = recover(args.input, args.output)
    print(
        f"mqs log recover: kept {report.messages_kept} messages in {report.chunks_kept} chunks "
        f"({report.bytes_read} bytes of {args.input}) -> {args.output}; {report.reason}"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add `log` (with `recover IN OUT`) to the `mqs` subcommands; returns the `log` parser."""
    log = subparsers.add_parser("log", help="work with MCAP run logs (recover)")
    log_sub = log.add_subparsers(dest="log_command", metavar="LOG_COMMAND", required=True)
    rec = log_sub.add_parser(
        "recover",
        help="salvage a truncated log (e.g. after a crash) into a valid MCAP file",
        description="Copy every complete chunk of IN into the new file OUT, with a summary.",
    )
    rec.add_argument("input", metavar="IN", help="the truncated .mcap log")
    rec.add_argument("output", metavar="OUT", help="the new .mcap file (must not exist)")
    rec.set_defaults(handler=_cmd_recover)
    return log
