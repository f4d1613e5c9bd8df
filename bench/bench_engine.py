"""In-process engine speed (issue #5): missions flown against real time and a naive baseline.

Each row flies the default scenario (or a generated N-agent one) with the paper's filter at
Δt = 0.01 and prints wall time, the ratio to real time, and µs per step. Baselines run in the
same process: the same engine with the covariance recomputed every step (freeze_rtol = 0,
the plain time-varying Kalman filter), and the numpy reference backend (every vehicle through
`vehicle_sim.onboard`, as a vehicle process runs it) on a shorter mission, scaled per step.
Once the covariance is held, the engine flies whole blocks in one compiled call
(`gcs.compiled_loop`); the "per-step path" row has an observer attached, which keeps every
step in Python, as when a run is logged or viewed.
Then a full T* search of the default scenario. numba's compile happens in a warm-up run
before any timing (it is cached on disk; `bench/bench_vehicle.py` times a cold compile).

Run: ``python bench/bench_engine.py`` (``--quick`` for a 64 s mission instead of 640 s and no
N = 128 / T* rows).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from gcs.engine import run_mission  # noqa: E402
from gcs.planning.plan import plan_for_time, plan_path  # noqa: E402
from gcs.scenario import Scenario, load_scenario, parse_scenario  # noqa: E402
from gcs.scenario_generate import generate_scenario_text  # noqa: E402
from gcs.tstar import find_tstar  # noqa: E402


def _unfrozen(sc: Scenario) -> Scenario:
    return dataclasses.replace(sc, filter=dataclasses.replace(sc.filter, freeze_rtol=0.0))


class _Watcher:
    """An observer that looks at nothing: it keeps the engine on its per-step path."""

    def on_step(self, data: object) -> None:
        pass


def fly(
    sc: Scenario, total_time_s: float, backend: str = "numba", watched: bool = False
) -> tuple[float, int]:
    """Wall time (s) of one run of the mission loop, and its steps."""
    path = plan_path(sc)
    obs = [_Watcher()] if watched else []
    run_mission(sc, plan_for_time(path, sc, 1.0).trajectory, record=False, backend=backend)
    traj = plan_for_time(path, sc, total_time_s).trajectory
    res = run_mission(sc, traj, record=False, backend=backend, observers=obs)
    if res.steps_run != res.n_steps:
        raise SystemExit(f"the {total_time_s:g} s mission stopped early: {res.first_violation}")
    return res.wall_time_s, res.steps_run


def row(name: str, wall_s: float, steps: int, dt_s: float, base_us: float | None) -> float:
    us = wall_s / steps * 1e6
    sim_s = steps * dt_s
    vs = "" if base_us is None else f"{base_us / us:8.1f}×"
    print(f"{name:46s} {sim_s:7.0f} s {wall_s:8.2f} s {sim_s / wall_s:8.1f}× {us:9.1f} {vs}")
    return us


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="64 s missions, no N = 128 or T* rows")
    args = ap.parse_args()
    t8 = 64.0 if args.quick else 640.0
    sc = load_scenario(None)
    blas = os.environ["OPENBLAS_NUM_THREADS"]
    print(f"load average {os.getloadavg()[0]:.1f}; BLAS threads {blas}")
    print(f"{'run':46s} {'sim':>9s} {'wall':>10s} {'vs real':>9s} {'µs/step':>9s} {'vs base':>9s}")
    w, n = fly(_unfrozen(sc), t8)
    base = row("N = 8, covariance recomputed (baseline)", w, n, sc.dt_s, None)
    w, n = fly(sc, t8)
    row("N = 8, numba, held covariance, compiled loop", w, n, sc.dt_s, base)
    w, n = fly(sc, t8, watched=True)
    row("N = 8, numba, held covariance, per-step path", w, n, sc.dt_s, base)
    w, n = fly(sc, 30.0, backend="numpy")
    row("N = 8, numpy reference backend (30 s)", w, n, sc.dt_s, base)
    if args.quick:
        return
    big = parse_scenario(generate_scenario_text(128), "<generated N = 128>")
    w, n = fly(big, 150.0)
    row("N = 128 (generated), numba, held covariance", w, n, big.dt_s, None)
    t0 = time.perf_counter()
    ts = find_tstar(sc, plan_path(sc))
    wall = time.perf_counter() - t0
    print(
        f"T* search, default scenario: T* = {ts.t_star_s:g} s, {len(ts.candidates)} candidates "
        f"in {wall:.1f} s"
    )


if __name__ == "__main__":
    main()
