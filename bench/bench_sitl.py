"""Multi-process SITL throughput on loopback: steps/s, × real time, frames/s through the fusion
center, per-step latency percentiles and CPU per process (ms per step, mid-flight).

Baseline (same process, same scenario): the in-process engine (`gcs.engine.run_mission`);
the "× engine" column is SITL wall time over the engine's. Default rows: lockstep at N = 8
(the default swarm), real time at speed-up 5 for N = 8 and for 4 vehicles (3 leaders + 1
follower); other sizes are lattice swarms from `mqs scenario generate --agents N`. Every
case flies a short straight path (no obstacles, goal 30 m east): a step's cost does not depend
on the path. Signed like `mqs run` (``--no-signing`` to compare). To compare against another
checkout, run this script from each (the children import from the working directory). Run:
``.venv/bin/python bench/bench_sitl.py [--T S] [--cases lockstep:8,lockstep:32] [--repeat 3]``.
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
from gcs.scenario import Scenario, load_scenario, parse_scenario  # noqa: E402
from gcs.scenario_generate import generate_scenario_text  # noqa: E402
from gcs.sitl.launcher import launch_sitl  # noqa: E402
from mavwire.signing import SigningKey  # noqa: E402

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
SIGNING_KEY: SigningKey | None = None  # set in main()


def shortened(text: str) -> str:
    """A scenario's text with its obstacles dropped and its goal 30 m east of its start: the
    throughput of a step does not depend on the path, and a short mission keeps runs short."""
    if "[[obstacles]]" in text:
        text = text[: text.index("[[obstacles]]")] + text[text.index("[tstar]") :]
    start = re.search(r"(?m)^start_m = \[([^\]]*)\]", text)
    x, y, z = (float(v) for v in start.group(1).split(","))
    return re.sub(r"(?m)^goal_m = .*$", f"goal_m = [{x + 30.0}, {y}, {z}]", text)


def scenario(n: int) -> Scenario:
    """N = 8: the default swarm; N = 4: its leaders and agent 4; else a generated lattice
    swarm (`mqs scenario generate --agents N`). All on a short straight path."""
    if n == 8:
        text = edited_default()
    elif n == 4:
        text = edited_default()
        a, b = text.index("[[agents]]\nid = 5"), text.index("# Who measures whom")
        text = text[:a] + text[b:]
    else:
        text = shortened(generate_scenario_text(n))
    return parse_scenario(text, f"<{n} vehicles>")


class CpuSampler:
    """CPU seconds (user + system) of the pids the launcher names, sampled every 20 ms until
    they exit, as a time series per pid (so a window inside the flight can be cut out)."""

    def __init__(self) -> None:
        self.pids: list[int] = []
        self.series: dict[int, list[tuple[float, float]]] = {}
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
                except OSError:
                    continue
                cpu_s = (int(f[11]) + int(f[12])) * TICK_S
                self.series.setdefault(pid, []).append((time.monotonic(), cpu_s))
            time.sleep(0.02)

    def stop(self) -> None:
        self.done.set()
        self.thread.join(timeout=1.0)

    def window_cpu_s(self, pid: int, t_a: float, t_b: float) -> float:
        """CPU seconds the process used between monotonic times t_a and t_b."""
        pts = self.series.get(pid, [])

        def at(t: float) -> float:
            before = [c for ts, c in pts if ts <= t]
            return before[-1] if before else (pts[0][1] if pts else float("nan"))

        return at(t_b) - at(t_a)

    def flight_cpu_ms_per_step(self, loop_s: float, n_steps: int) -> tuple[float, list[float]]:
        """CPU ms per step of the fusion center and of each vehicle, over the middle 80 % of
        the flight: the flight ends when the fusion center exits (its evaluation afterwards
        takes well under 10 % of the loop), so start-up and teardown are left out."""
        fc_pts = self.series.get(self.pids[0], [])
        t_end = fc_pts[-1][0] if fc_pts else time.monotonic()
        t_a, t_b = t_end - 0.9 * loop_s, t_end - 0.1 * loop_s
        steps = 0.8 * n_steps
        per = [1e3 * self.window_cpu_s(p, t_a, t_b) / steps for p in self.pids]
        return per[0], per[1:]


def row(sc: Scenario, t_s: float, clock: str, speedup: float, engine_wall_s: float) -> dict:
    cpu = CpuSampler()
    out = launch_sitl(
        sc,
        t_s,
        key=SIGNING_KEY,
        timeout_s=600,
        progress=cpu.progress,
        clock=clock,
        speedup=speedup,
    )
    cpu.stop()
    run = out.summary["run"]
    loop_s = run["wall_time_s"]
    fc_ms, veh_ms = cpu.flight_cpu_ms_per_step(loop_s, run["n_steps"])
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
        "fc_ms": fc_ms,
        "veh_ms": sum(veh_ms) / len(veh_ms),
        "veh_max_ms": max(veh_ms),
        "cores": (fc_ms + sum(veh_ms)) * run["n_steps"] / 1e3 / loop_s,
        "track_m": max(run["safety"]["max_tracking_error_m"]),
    }


def parse_case(text: str) -> tuple[int, str, float]:
    """'lockstep:8' or 'realtime:8:5' → (N, clock, speed-up)."""
    parts = text.split(":")
    if parts[0] == "lockstep" and len(parts) == 2:
        return int(parts[1]), "lockstep", 1.0
    if parts[0] == "realtime" and len(parts) == 3:
        return int(parts[1]), "realtime", float(parts[2])
    raise argparse.ArgumentTypeError(
        f"case {text!r}; valid: lockstep:N or realtime:N:SPEEDUP (N = 4, 8 or a lattice size)"
    )


def main() -> None:
    global SIGNING_KEY
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--T", type=float, default=8.0, help="mission time per run, s (default 8)")
    ap.add_argument(
        "--cases",
        type=lambda t: [parse_case(c) for c in t.split(",")],
        default=[(8, "lockstep", 1.0), (8, "realtime", 5.0), (4, "realtime", 5.0)],
        help="comma-separated lockstep:N / realtime:N:SPEEDUP (default "
        "lockstep:8,realtime:8:5,realtime:4:5)",
    )
    ap.add_argument("--scenario", type=Path, help="fly this scenario file (its N) in every case")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each case (default 1)")
    ap.add_argument("--no-signing", action="store_true", help="unsigned frames (default signed)")
    args = ap.parse_args()
    SIGNING_KEY = None if args.no_signing else SigningKey.generate()
    rows = []
    loads = [os.getloadavg()[0]]
    engine_s: dict[int, float] = {}
    for _ in range(args.repeat):
        for n, clock, speedup in args.cases:
            sc = load_scenario(args.scenario) if args.scenario else scenario(n)
            traj = plan_for_time(plan_path(sc), sc, args.T).trajectory
            if n not in engine_s:
                run_mission(sc, traj)  # loads numba's cached kernels: not part of the baseline
                t0 = time.perf_counter()
                run_mission(sc, traj)
                engine_s[n] = time.perf_counter() - t0
            rows.append(row(sc, args.T, clock, speedup, engine_s[n]))
            loads.append(os.getloadavg()[0])
    signed = "unsigned" if SIGNING_KEY is None else "signed"
    print(
        f"SITL on loopback, {signed}, T = {args.T:g} s per run, load average "
        f"{min(loads):.1f}..{max(loads):.1f} (2 cores shared)"
    )
    head = (
        f"{'mode':<14}{'N':>3}{'steps':>7}{'loop s':>8}{'steps/s':>9}{'x real':>8}"
        f"{'x engine':>10}{'frames/s':>10}{'dgram/s':>9}{'p50 ms':>8}{'p90 ms':>8}{'p99 ms':>8}"
        f"{'FC ms':>7}{'veh ms':>7}{'max':>6}{'cores':>6}{'track m':>9}"
    )
    print(head)
    for r in rows:
        print(
            f"{r['mode']:<14}{r['N']:>3}{r['steps']:>7}{r['loop_s']:>8.2f}{r['steps_s']:>9.0f}"
            f"{r['x_real']:>8.2f}{r['x_engine']:>10.1f}{r['frames_in_s']:>10.0f}"
            f"{r['dgrams_in_s']:>9.0f}{r['p50']:>8.2f}{r['p90']:>8.2f}{r['p99']:>8.2f}"
            f"{r['fc_ms']:>7.2f}{r['veh_ms']:>7.2f}{r['veh_max_ms']:>6.2f}{r['cores']:>6.2f}"
            f"{r['track_m']:>9.3f}"
        )
    print("FC ms / veh ms / max: CPU ms per step of the fusion center, of a vehicle (mean) and")
    print("of the busiest vehicle, over the middle 80 % of the flight; cores: all of them per")
    print("wall second. x engine: SITL loop wall over the in-process engine's (same scenario).")
    print("track m: largest true tracking error. Real-time p50..p99: wall time per filtered")
    print("step (the loop paces itself on the clock).")


if __name__ == "__main__":
    main()
