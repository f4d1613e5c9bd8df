"""A campaign's cost and scaling: the same tasks serially in this process, on a local pool of
2 processes and on a Dask LocalCluster of 2 workers, in one run.

Default: the embedded scenario, 50 seeds × 20 values of T (45 … 54.5 s): 1 000 tasks. Per
mode: wall time, tasks/s, scaling efficiency (the serial wall over the mode's wall × workers)
and the overhead per task (the mode's wall × workers − the tasks' own wall, over the tasks),
as a fraction of a task's mean wall time.

Run: .venv/bin/python bench/bench_sweep.py [--seeds 50] [--values 20]
"""

from __future__ import annotations

from gcs.threads import one_blas_thread

one_blas_thread()  # as the mqs command does; the workers inherit it (gcs/threads.py)

import argparse  # noqa: E402
import os  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from gcs.sweep.runner import run_campaign  # noqa: E402
from gcs.sweep.spec import load_spec  # noqa: E402
from gcs.sweep.tasks import run_task  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--values", type=int, default=20)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "spec.toml"
        ts = ", ".join(f"{45.0 + 0.5 * i:g}" for i in range(args.values))
        spec.write_text(f"seeds = {args.seeds}\n[grid]\ntotal_time_s = [{ts}]\n")
        campaign = load_spec(spec)
        tasks = campaign.tasks()
        n = len(tasks)
        print(f"{n} tasks on {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
        t0 = time.perf_counter()
        own = sum(run_task(campaign, t)["wall_s"] for t in tasks)
        serial = time.perf_counter() - t0
        print(f"serial, this process: {serial:.1f} s, {n / serial:.2f} tasks/s, "
              f"a task {own / n * 1e3:.0f} ms", flush=True)  # fmt: skip
        rows = [("local pool, 2 processes", dict(workers=2))]
        try:
            from distributed import LocalCluster
        except ImportError:
            LocalCluster = None  # noqa: N806
        for name, kw in rows + ([("Dask LocalCluster, 2 workers", None)] if LocalCluster else []):
            out = Path(tmp) / f"{len(name)}.csv"
            if kw is None:
                with LocalCluster(
                    n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
                ) as cluster:
                    t0 = time.perf_counter()
                    run_campaign(campaign, out, scheduler=cluster.scheduler_address)
                    wall = time.perf_counter() - t0
            else:
                t0 = time.perf_counter()
                run_campaign(campaign, out, **kw)
                wall = time.perf_counter() - t0
            import csv

            with out.open(newline="") as fh:
                task_wall = sum(float(r["wall_s"]) for r in csv.DictReader(fh))
            overhead = (wall * 2 - task_wall) / n
            print(f"{name}: {wall:.1f} s, {n / wall:.2f} tasks/s, efficiency "
                  f"{serial / (wall * 2):.2f}, overhead a task {overhead * 1e3:.0f} ms = "
                  f"{overhead / (task_wall / n) * 100:.1f} % of a task "
                  f"(load {os.getloadavg()[0]:.1f})", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
