"""How much latency the method tolerates: T*(latency), with and without compensation.

For each one-way latency L (ms) with jitter J = 20 % of L (each datagram L + U(−J, J), both
ways), on the default scenario:

- in-process engine (`[latency]`, whole steps drawn from the seed): T*(L) by the scenario's
  bisection, compensated (the fusion center filters late measurements at their own step,
  vehicles carry late answers to now) and not; max tracking and estimation errors at that T*;
- with `--sitl`: the lockstep SITL with the same `[latency]` at the compensated T*(L) (it
  equals the engine to 1e-9, so its figures are the engine's at that seed), and the real-time
  SITL at ×1 flown at the compensated T*(L), with the same
  latency injected on every radio link (`--link-faults latency=(L−J) s, jitter=2J s`, so that
  each datagram leaves L ± J later), on top of what the machine adds, compensated and not.

Every figure is a run of this command; the load average is printed with each row.

Run: .venv/bin/python bench/latency_table.py [--levels 0,10,20,50,100] [--sitl]
     [--tstar T0,T1,...]   (the compensated T* of each level, from an earlier run of this
                            command: the engine columns are then not searched again)
"""

from __future__ import annotations

import argparse
import os
import time

from gcs.engine import run_mission
from gcs.mission import plan_mission
from gcs.planning.plan import plan_for_time
from gcs.scenario import LatencySpec, Scenario, load_scenario, with_latency
from mavwire.faults import FaultSpec


def _scenario(base: Scenario, latency_ms: float, compensate: bool) -> Scenario:
    spec = LatencySpec(latency_ms, 0.2 * latency_ms, compensate)
    if not spec.active and compensate:
        return base
    return with_latency(base, spec)


def _engine(base: Scenario, latency_ms: float, compensate: bool) -> dict:
    sc = _scenario(base, latency_ms, compensate)
    t0 = time.perf_counter()
    plan = plan_mission(sc)
    search_s = time.perf_counter() - t0
    if plan.total_time_s is None:
        return {"tstar": None, "search_s": search_s}
    traj = plan_for_time(plan.path, sc, plan.total_time_s).trajectory
    run = run_mission(sc, traj)
    return {
        "tstar": plan.total_time_s,
        "track": max(run.safety["max_tracking_error_m"]),
        "est": max(run.max_estimation_error_m),
        "search_s": search_s,
    }


def _lockstep(base: Scenario, latency_ms: float, total_s: float) -> dict:
    """The lockstep SITL with the same [latency] (whole steps), compensated."""
    from gcs.sitl.launcher import launch_sitl

    sc = _scenario(base, latency_ms, True)
    run = launch_sitl(sc, total_s, key=None, timeout_s=600).summary["run"]
    return {
        "track": max(run["safety"]["max_tracking_error_m"]),
        "est": max(run["max_estimation_error_m"]),
        "safe": run["feasible"],
    }


def _sitl(base: Scenario, latency_ms: float, compensate: bool, total_s: float) -> dict:
    from gcs.sitl.launcher import launch_sitl

    # the SITL refuses [latency] (it would not model it): only `compensate` goes in
    sc = base if compensate else with_latency(base, LatencySpec(compensate=False))
    j = 0.2 * latency_ms
    faults = (
        FaultSpec(latency_s=(latency_ms - j) * 1e-3, jitter_s=2 * j * 1e-3, seed=1)
        if latency_ms > 0
        else None
    )
    out = launch_sitl(
        sc, total_s, key=None, clock="realtime", speedup=1.0, link_faults=faults, timeout_s=600
    )
    run = out.summary["run"]
    return {
        "track": max(run["safety"]["max_tracking_error_m"]),
        "est": max(run["max_estimation_error_m"]),
        "safe": run["feasible"],
        "clock_kept": out.summary["clock"]["kept"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", default="0,10,20,50,100", help="one-way latencies, ms")
    ap.add_argument("--sitl", action="store_true", help="also fly the real-time SITL at x1")
    ap.add_argument("--tstar", help="compensated T* per level, s (skips the engine searches)")
    args = ap.parse_args()
    levels = [float(x) for x in args.levels.split(",")]
    given = [float(x) for x in args.tstar.split(",")] if args.tstar else None
    if given is not None and len(given) != len(levels):
        ap.error(f"--tstar has {len(given)} values for {len(levels)} levels")
    base = load_scenario(None)
    print(
        "| L ± J (ms) | engine, compensated: T* (s), track max, est max (m) | engine, not "
        "compensated: T*, track, est | lockstep SITL with the same [latency] at the "
        "compensated T*: track / est | real-time SITL ×1 at the compensated T*, latency on "
        "its links: compensated track / est (safe) | not compensated | load |"
    )
    print("|---|---|---|---|---|---|---|")
    for n, lat in enumerate(levels):
        row = [f"{lat:g} ± {0.2 * lat:g}"]
        if given is None:
            comp = _engine(base, lat, True)
            for r in (comp, _engine(base, lat, False)):
                row.append(
                    "none found"
                    if r["tstar"] is None
                    else f"{r['tstar']:.3f}, {r['track']:.3f}, {r['est']:.3f} "
                    f"(search {r['search_s']:.0f} s)"
                )
        else:
            comp = {"tstar": given[n]}
            row += [f"T* = {given[n]:g} given", "not searched"]
        if args.sitl and comp["tstar"] is not None:
            ls = _lockstep(base, lat, comp["tstar"])
            row.append(
                f"{ls['track']:.3f} / {ls['est']:.3f} ({'safe' if ls['safe'] else 'unsafe'})"
            )
            for c in (True, False):
                s = _sitl(base, lat, c, comp["tstar"])
                kept = "" if s["clock_kept"] else ", clock not kept"
                row.append(
                    f"{s['track']:.3f} / {s['est']:.3f} ({'safe' if s['safe'] else 'unsafe'}{kept})"
                )
        else:
            row += ["not flown", "not flown", "not flown"]
        row.append(f"{os.getloadavg()[0]:.1f}")
        print("| " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
