"""Benchmark: what the run log costs the in-process engine (`mqs run --engine fast`), N = 8.

Each repeat flies the default scenario's mission (T = 64 s by default, 6401 steps) unlogged
(the baseline: `run_mission`, record=False, as `bench/bench_engine.py` flies it) and then
logged through `run_logged` in each configuration, interleaved: the writer in a child process
(`offload`, what `mqs run --engine fast` does: the engine's process frames and decodes its
datagrams, the child writes) with every frame decoded (the default) or raw frames only
(`--no-decoded-log`), the same with the framing left to the child ("framed by the writer"),
and the writer in the engine's own process. Figures: wall time of the whole logged run
(including waiting for the writer to finish the file) against the baseline of the same
repeat, the engine process's CPU seconds and the writer child's (also per step). On 2 cores
the engine and the child run side by side, so the wall time is the slower of the two.
`--compression` adds in-process rows per mcap compression (write speed vs size).

Run: .venv/bin/python bench/bench_engine_log.py [--T 64] [--repeats 3] [--compression]
     [--only default]  (the baseline and the default configuration only, e.g. with --T 640)
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=float, default=64.0, help="mission total time (s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compression", action="store_true", help="add in-process rows per codec")
    ap.add_argument("--only", choices=["default"], help="the baseline and the default only")
    args = ap.parse_args()
    from mcap.writer import CompressionType

    from gcs.engine import run_mission
    from gcs.logbook.engine_observer import run_logged
    from gcs.planning.plan import plan_for_time, plan_path
    from gcs.scenario import load_scenario

    sc = load_scenario(None)
    path = plan_path(sc)
    run_mission(sc, plan_for_time(path, sc, 1.0).trajectory, record=False)  # numba warm-up
    traj = plan_for_time(path, sc, args.T).trajectory
    tmp = Path(tempfile.mkdtemp(prefix="bench_engine_log_"))
    configs: list[tuple[str, dict | None]] = [
        ("no log (baseline)", None),
        ("log, offload, decoded (the default)", {"offload": True, "decode": None}),
        ("log, offload, raw only", {"offload": True, "decode": ()}),
        ("log, offload, decoded, framed by the writer", {"offload": True, "frame_here": ()}),
        ("log, in-process, decoded", {"offload": False, "decode": None}),
        ("log, in-process, raw only", {"offload": False, "decode": ()}),
    ]
    if args.only == "default":
        configs = configs[:2]
    if args.compression:
        for comp in (CompressionType.LZ4, CompressionType.NONE):
            kw = {"offload": False, "decode": None, "logbook": {"compression": comp}}
            configs.append((f"log, in-process, decoded, {comp.name.lower()}", kw))
    print(f"load average at start: {os.getloadavg()[0]:.2f} (2 cores); T = {args.T:g} s, "
          f"N = {sc.n_agents}, {args.repeats} repeats")  # fmt: skip
    results: dict[str, list[tuple[float, float, float, int]]] = {c[0]: [] for c in configs}
    for r in range(args.repeats):
        for c, (label, kw) in enumerate(configs):
            c0, ch0, w0 = time.process_time(), _children_cpu_s(), time.perf_counter()
            size = 0
            if kw is None:
                res = run_mission(sc, traj, record=False)
            else:
                log = tmp / f"{r}-{c}.mcap"
                res = run_logged(sc, traj, log, record=False, **kw)
                size = log.stat().st_size
                log.unlink()
            wall = time.perf_counter() - w0
            cpu, child = time.process_time() - c0, _children_cpu_s() - ch0
            if res.steps_run != res.n_steps:
                raise SystemExit(f"{label}: the mission stopped early: {res.first_violation}")
            results[label].append((wall, cpu, child, size))
            print(f"  repeat {r + 1}: {label:<44} {wall:7.2f} s", flush=True)
    steps = res.n_steps
    base = results[configs[0][0]]

    def rng(xs, fmt):
        return f"{min(xs):{fmt}}–{max(xs):{fmt}}"

    print(f"\n{'configuration':<44} {'wall s':>12} {'x baseline':>12} {'µs/step':>14} "
          f"{'engine cpu s':>13} {'writer cpu s':>13} {'writer µs/step':>15} "
          f"{'log MB':>7}")  # fmt: skip
    for label, _kw in configs:
        rows = results[label]
        ratios = [w / b[0] for (w, *_), b in zip(rows, base, strict=True)]
        print(f"{label:<44} {rng([x[0] for x in rows], '.2f'):>12} {rng(ratios, '.1f'):>12} "
              f"{rng([x[0] / steps * 1e6 for x in rows], '.0f'):>14} "
              f"{rng([x[1] for x in rows], '.2f'):>13} {rng([x[2] for x in rows], '.2f'):>13} "
              f"{rng([x[2] / steps * 1e6 for x in rows], '.0f'):>15} "
              f"{rows[0][3] / 1e6:7.1f}")  # fmt: skip
    print(f"\nload average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
