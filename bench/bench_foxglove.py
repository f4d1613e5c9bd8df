"""Benchmark: what Foxglove costs a run (#22), as ratios against baselines run in the same command.

1. Live: the lockstep SITL at N = 8 (`mqs run --no-log`, default scenario, T = 50 s) with and
   without `--foxglove` (no client connected: the server encodes and sends to nobody, which is
   what a run pays whether or not the app is open), alternated; wall time.
2. Log: the in-process engine logged (`run_logged`, the writer in a child process, as
   `mqs run --engine fast`) with the Foxglove scene and without it (`RunLog.scene` skipped,
   which leaves the writer drawing nothing), alternated, beside the unlogged run; wall time
   and the writer child's CPU seconds.

Run: .venv/bin/python bench/bench_foxglove.py [--T 50] [--repeats 3] [--skip-sitl]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _sitl(total_time_s: float, foxglove: bool) -> float:
    cmd = [sys.executable, "-m", "gcs", "run", "--T", str(total_time_s), "--no-log", "--json"]
    if foxglove:
        cmd += ["--foxglove", "--foxglove-port", "0"]
    t0 = time.perf_counter()
    subprocess.run(
        cmd, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=900
    )
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=float, default=50.0, help="mission total time (s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-sitl", action="store_true", help="the log rows only")
    args = ap.parse_args()
    if not args.skip_sitl:
        _sitl(5.0, False)  # warm the compiled caches
        rows: dict[bool, list[float]] = {False: [], True: []}
        for _ in range(args.repeats):
            for fox in (False, True):
                rows[fox].append(_sitl(args.T, fox))
        base, fox = statistics.median(rows[False]), statistics.median(rows[True])
        print(
            f"lockstep SITL N=8 T={args.T:g} s --no-log: without {base:.2f} s, with --foxglove "
            f"{fox:.2f} s (median of {args.repeats}): ratio {fox / base:.3f}"
        )
        print(
            f"  runs without: {[round(x, 2) for x in rows[False]]}, with: "
            f"{[round(x, 2) for x in rows[True]]}"
        )

    from gcs.engine import run_mission
    from gcs.logbook.engine_observer import run_logged
    from gcs.logbook.runlog import RunLog
    from gcs.planning.plan import plan_for_time, plan_path
    from gcs.scenario import load_scenario

    sc = load_scenario(None)
    path = plan_path(sc)
    run_mission(sc, plan_for_time(path, sc, 1.0).trajectory, record=False)  # numba warm-up
    traj = plan_for_time(path, sc, args.T).trajectory
    tmp = Path(tempfile.mkdtemp(prefix="bench_foxglove_"))
    scene = RunLog.scene
    out: dict[str, list[tuple[float, float]]] = {"no log": [], "log": [], "log + Foxglove": []}
    for r in range(args.repeats):
        t0 = time.perf_counter()
        run_mission(sc, traj, record=False)
        out["no log"].append((time.perf_counter() - t0, 0.0))
        for name in ("log", "log + Foxglove"):
            RunLog.scene = scene if name == "log + Foxglove" else (lambda self, s: None)
            c0, t0 = _children_cpu_s(), time.perf_counter()
            run_logged(sc, traj, tmp / f"{r}-{len(name)}.mcap", offload=True, record=False)
            out[name].append((time.perf_counter() - t0, _children_cpu_s() - c0))
    RunLog.scene = scene
    base = statistics.median(w for w, _ in out["no log"])
    for name, runs in out.items():
        wall = statistics.median(w for w, _ in runs)
        cpu = statistics.median(c for _, c in runs)
        print(
            f"in-process N=8 T={args.T:g} s, {name:15s}: wall {wall:6.2f} s ({wall / base:5.2f}× "
            f"the unlogged run), writer CPU {cpu:5.2f} s"
        )


if __name__ == "__main__":
    main()
