"""Lockstep SITL speed of this checkout against another checkout and against the machine's
floor (`bench_sitl_floor.py`: the bare UDP round trip), in one command, alternating, so that
the machine's load falls on all three alike. Prints each run and the medians: × real time of
each checkout, the floor's × real time, and each checkout's ratio to the floor.

Run: ``.venv/bin/python bench/compare_sitl.py --against ../old-checkout [--agents 8,32]
[--rounds 5] [--T 8]``. Each checkout is run with its own directory first on PYTHONPATH, with
this checkout's interpreter.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _x_real(out: str, mode: str, n: int) -> float:
    """The "x real" column of bench_sitl's row for (mode, n), or of the floor's row for n."""
    for line in out.splitlines():
        cols = line.split()
        if mode == "floor" and len(cols) >= 3 and cols[0] == str(n):
            return float(cols[2])
        if len(cols) > 5 and cols[0] == mode and cols[1] == str(n):
            return float(cols[5])
    raise RuntimeError(f"no row for {mode} N = {n} in:\n{out}")


def _run(checkout: Path, args: list[str], timeout_s: float) -> str:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    got = subprocess.run(
        [sys.executable, *args], cwd=checkout, env=env, capture_output=True, text=True,
        timeout=timeout_s,
    )  # fmt: skip
    if got.returncode != 0:
        raise RuntimeError(f"{args} in {checkout} failed:\n{got.stdout}\n{got.stderr}")
    return got.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", type=Path, required=True, help="the other checkout")
    ap.add_argument("--agents", default="8", help="comma-separated N (default 8)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds (default 5)")
    ap.add_argument("--T", type=float, default=8.0, help="mission time per run, s (default 8)")
    a = ap.parse_args()
    other = a.against.resolve()
    for n in [int(v) for v in a.agents.split(",")]:
        runs: dict[str, list[float]] = {"floor": [], "this": [], "other": []}
        for r in range(a.rounds):
            flo = _run(HERE, ["bench/bench_sitl_floor.py", "--agents", str(n)], 300)
            runs["floor"].append(_x_real(flo, "floor", n))
            order = [("this", HERE), ("other", other)]
            for name, where in order if r % 2 == 0 else order[::-1]:
                out = _run(
                    where, ["bench/bench_sitl.py", "--T", str(a.T), "--cases", f"lockstep:{n}"],
                    900,
                )  # fmt: skip
                runs[name].append(_x_real(out, "lockstep", n))
            load = os.getloadavg()[0]
            print(
                f"N = {n} round {r + 1}: floor {runs['floor'][-1]:.1f}x, this "
                f"{runs['this'][-1]:.2f}x, other {runs['other'][-1]:.2f}x (load {load:.1f})",
                flush=True,
            )
        med = {k: statistics.median(v) for k, v in runs.items()}
        print(
            f"N = {n} medians of {a.rounds}: floor {med['floor']:.1f}x; this {med['this']:.2f}x "
            f"({med['this'] / med['floor']:.3f} of the floor); other {med['other']:.2f}x "
            f"({med['other'] / med['floor']:.3f} of the floor); this/other "
            f"{med['this'] / med['other']:.3f}"
        )


if __name__ == "__main__":
    main()
