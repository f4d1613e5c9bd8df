"""Multi-process SITL throughput on loopback: steps/s, × real time, frames/s through the fusion
center, per-step latency percentiles and CPU per process.

Baseline (same process, same scenario): the in-process engine (`gcs.engine.run_mission`);
the "× engine" column is SITL wall time over the engine's. Rows: lockstep at N = 8 (the
default swarm, a short straight path), and real time at speed-up 5 for N = 8 and for a
4-vehicle swarm (3 leaders + 1 follower). N = 32 is not run: the embedded scenario's formation
holds 8 agents, and a 32-agent one (its reference configuration and graph) is a scenario of
its own. Run: ``.venv/bin/python bench/bench_sitl.py [--T SECONDS]``.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from engine_scenarios import edited_default  # noqa: E402

from gcs.engine import run_mission  # noqa: E402
from gcs.planning.plan import plan_for_time, plan_path  # noqa: E402
from gcs.scenario import Scenario, parse_scenario  # noqa: E402
from gcs.sitl.launcher import launch_sitl  # noqa: E402

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def scenario(n: int) -> Scenario:
    text = edited_default()
    if n == 4:
        a, b = text.index("[[agents]]\nid = 5"), text.index("# Who measures whom")
        text = text[:a] + text[b:]
    return parse_scenario(text, f"<{n} vehicles>")


class CpuSampler:
    """CPU seconds (user + system) of the pids the launcher names, sampled until they exit."""

    def __init__(self) -> None:
        self.pids: list[int] = []
        self.cpu_s: dict[int, float] = {}
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def progress(self, msg: str) -> None:
        m = re.search(r"pids \[([0-9, ]+)\]", msg)
        if m:
            self.pids = [int(p) for p in m.group(1).split(",")]

    def _loop(self) -> None:
        while not self.done.is_set():
            for pid in self.pids:
                try:
                    with open(f"/proc/{pid}/stat") as fh:
                        f = fh.read().rsplit(")", 1)[1].split()
                    self.cpu_s[pid] = (int(f[11]) + int(f[12])) * TICK_S
                except OSError:
                    pass
            time.sleep(0.05)

    def stop(self) -> tuple[float, list[float]]:
        self.done.set()
        self.thread.join(timeout=1.0)
        cpu = [self.cpu_s.get(p, float("nan")) for p in self.pids]
        return cpu[0], cpu[1:]


def row(sc: Scenario, t_s: float, clock: str, speedup: float, engine_wall_s: float) -> dict:
    cpu = CpuSampler()
    out = launch_sitl(
        sc, t_s, key=None, timeout_s=600, progress=cpu.progress, clock=clock, speedup=speedup
    )
    fc_cpu, veh_cpu = cpu.stop()
    run = out.summary["run"]
    loop_s = run["wall_time_s"]
    links = out.summary["links"].values()
    lat = out.summary["step_latency_ms"]
    return {
        "mode": clock if clock == "lockstep" else f"realtime x{speedup:g}",
        "N": sc.n_agents,
        "steps": run["n_steps"],
        "loop_s": loop_s,
        "steps_s": run["n_steps"] / loop_s,
        "x_real": run["speed_vs_real_time"],
        "x_engine": loop_s / engine_wall_s,
        "frames_in_s": sum(ln["frames_in"] for ln in links) / loop_s,
        "dgrams_in_s": sum(ln["datagrams_in"] for ln in links) / loop_s,
        "p50": lat["p50"],
        "p90": lat["p90"],
        "p99": lat["p99"],
        "fc_cpu": fc_cpu,
        "veh_cpu": max(veh_cpu),
        "track_m": max(run["safety"]["max_tracking_error_m"]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--T", type=float, default=8.0, help="mission time per run, s (default 8)")
    args = ap.parse_args()
    rows = []
    for n, clock, speedup in ((8, "lockstep", 1.0), (8, "realtime", 5.0), (4, "realtime", 5.0)):
        sc = scenario(n)
        traj = plan_for_time(plan_path(sc), sc, args.T).trajectory
        t0 = time.perf_counter()
        run_mission(sc, traj)
        engine_s = time.perf_counter() - t0
        rows.append(row(sc, args.T, clock, speedup, engine_s))
    load = os.getloadavg()[0]
    print(f"SITL on loopback, T = {args.T:g} s per run, load average {load:.1f} (2 cores shared)")
    head = (
        f"{'mode':<14}{'N':>3}{'steps':>7}{'loop s':>8}{'steps/s':>9}{'x real':>8}"
        f"{'x engine':>10}{'frames/s':>10}{'dgram/s':>9}{'p50 ms':>8}{'p90 ms':>8}{'p99 ms':>8}"
        f"{'FC cpu s':>9}{'veh cpu s':>10}{'track m':>9}"
    )
    print(head)
    for r in rows:
        print(
            f"{r['mode']:<14}{r['N']:>3}{r['steps']:>7}{r['loop_s']:>8.2f}{r['steps_s']:>9.0f}"
            f"{r['x_real']:>8.2f}{r['x_engine']:>10.1f}{r['frames_in_s']:>10.0f}"
            f"{r['dgrams_in_s']:>9.0f}{r['p50']:>8.2f}{r['p90']:>8.2f}{r['p99']:>8.2f}"
            f"{r['fc_cpu']:>9.2f}{r['veh_cpu']:>10.2f}{r['track_m']:>9.3f}"
        )
    print("FC / veh cpu s: CPU seconds over the whole process life, start-up included (fusion")
    print("center; busiest vehicle). track m: largest true tracking error of the run.")
    print("Real-time p50..p99: wall time per filtered step (the loop paces itself on the clock).")


if __name__ == "__main__":
    main()
