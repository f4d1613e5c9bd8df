"""Benchmark: what the run log and a live Rerun view cost a lockstep SITL run, N = 8.

Each configuration flies the same mission as 1 + 8 processes (unsigned, lockstep), in turns,
`--repeats` times: no log and no view (the baseline), the run log of raw datagrams only
(`--no-decoded-log`), the log with every frame decoded (the default), the log plus a live view
written to an .rrd
(`--rrd`, the stream the viewer would get), and the log plus `--serve` with no client
connected; first, the CPU one live-view block costs. Figures: the fusion center's lockstep
wall time (its loop, without process start), its median step, and the CPU seconds of the
fusion-center process and of its children (the log's writer), each against the baseline of
the same repeat. Target: a live view slows the run
by at most 20 %; the log costs the fusion center under 20 % of its step.

Run: .venv/bin/python bench/bench_sitl_view.py [--T 15] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import tempfile
from pathlib import Path


def short_scenario():
    """The default scenario on a 30 m straight path without obstacles (as the SITL tests)."""
    from gcs.scenario import default_scenario_text, parse_scenario

    text = default_scenario_text()
    text = text[: text.index("[[obstacles]]")] + text[text.index("[tstar]") :]
    text = re.sub(r"(?m)^goal_m = .*$", "goal_m = [30.0, 0.0, 10.0]", text)
    return parse_scenario(text, "<bench scenario>")


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def block_cost_ms(sc, total_time_s: float, blocks: int = 40, steps: int = 25) -> float:
    """CPU ms of one LiveView block (`steps` steps of N agents) written to an .rrd: what the
    fusion center pays per flush of its live view."""
    import time

    import numpy as np

    from gcs.planning.plan import plan_for_time, plan_path
    from gcs.viz.cli import certificate_series
    from gcs.viz.inputs import scene_from_scenario
    from gcs.viz.live import LiveMode, LiveView, open_live_stream

    path = plan_path(sc)
    traj = plan_for_time(path, sc, total_time_s).trajectory
    scene = scene_from_scenario(sc, path.waypoints_m, total_time_s)
    rec, _ = open_live_stream(LiveMode.FILE, rrd_path=Path(tempfile.mkdtemp()) / "cost.rrd")
    view = LiveView(rec, scene, certificate_fn=certificate_series(traj, scene.d_min_m),
                    leader_paths_m=traj.leader_paths_m(), block_steps=steps,
                    flush_interval_s=1e9)  # fmt: skip
    n = sc.n_agents
    z3, w = np.zeros((n, 3)), np.full((n, 4), 600.0)
    c0 = time.process_time()
    for k in range(blocks * steps):
        view.add(step=k, t_s=k * sc.dt_s, pos_true_m=z3 + k * 1e-3, desired_m=z3, pos_est_m=z3,
                 rotor_speed_rad_s=w, euler_rad=np.full((n, 3), np.nan),
                 pos_var_m2=z3 + 0.01)  # fmt: skip
    view.close()
    rec.disconnect()
    return (time.process_time() - c0) / blocks * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=float, default=15.0, help="mission total time (s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--block-cost-only", action="store_true", help="skip the SITL runs")
    ap.add_argument("--log-only", action="store_true", help="only the baseline and log rows")
    args = ap.parse_args()
    from gcs.sitl.launcher import launch_sitl

    sc = short_scenario()
    tmp = Path(tempfile.mkdtemp(prefix="bench_sitl_view_"))
    configs = [
        ("no log, no view (baseline)", False, []),
        ("log (raw datagrams)", True, ["--no-decoded-log"]),
        ("log, every frame decoded", True, []),
        ("log + live view to .rrd", True, ["--rrd", "RRD"]),
        ("log + --serve, no client", True, ["--serve", "--grpc-port", "PORT", "--web-port", "WEB"]),
    ]
    if args.log_only:
        configs = configs[:3]
    print(f"load average at start: {os.getloadavg()[0]:.2f} (2 cores); T = {args.T:g} s, "
          f"{int(round(args.T / sc.dt_s)) + 1} steps, N = {sc.n_agents}")  # fmt: skip
    costs = [block_cost_ms(sc, args.T) for _ in range(3)]
    print(f"a live-view block of 25 steps to an .rrd: {min(costs):.1f}–{max(costs):.1f} ms CPU "
          "(the fusion center sends one twice a second)")  # fmt: skip
    if args.block_cost_only:
        return
    results: dict[str, list[tuple[float, float, float, float]]] = {c[0]: [] for c in configs}
    for r in range(args.repeats):
        for c, (label, logged, fc_args) in enumerate(configs):
            fc_args = [
                str(tmp / f"{r}-{len(results[label])}.rrd")
                if a == "RRD"
                else str(free_tcp_port())
                if a in ("PORT", "WEB")
                else a
                for a in fc_args
            ]
            log = tmp / f"config{c}-{r}.mcap" if logged else None
            env_browser = os.environ.get("BROWSER")
            os.environ["BROWSER"] = "true"  # --serve must not open a browser here
            try:
                out = launch_sitl(sc, args.T, key=None, log_path=log, fc_args=fc_args,
                                  timeout_s=900)  # fmt: skip
            finally:
                if env_browser is None:
                    os.environ.pop("BROWSER", None)
                else:
                    os.environ["BROWSER"] = env_browser
            s = out.summary
            results[label].append(
                (
                    s["run"]["wall_time_s"],
                    s["step_latency_ms"]["p50"],
                    s["cpu_s"]["fusion_center"],
                    s["cpu_s"]["children"],
                )
            )
            size = f", log {log.stat().st_size / 1e6:.1f} MB" if log is not None else ""
            print(f"  repeat {r + 1}: {label:<30} {s['run']['wall_time_s']:7.2f} s{size}",
                  flush=True)  # fmt: skip
    base = results[configs[0][0]]
    print(f"\n{'configuration':<30} {'lockstep wall s':>16} {'x baseline':>12} "
          f"{'p50 step ms':>12} {'FC cpu s':>9} {'x base':>8} {'writer cpu s':>13}")  # fmt: skip
    for label, *_ in configs:
        rows = results[label]
        ratios = [w / b[0] for (w, *_), b in zip(rows, base, strict=True)]
        cpu_ratios = [c / b[2] for (_w, _p, c, _ch), b in zip(rows, base, strict=True)]

        def rng(xs, fmt):
            return f"{min(xs):{fmt}}–{max(xs):{fmt}}"

        print(f"{label:<30} {rng([x[0] for x in rows], '.2f'):>16} {rng(ratios, '.2f'):>12} "
              f"{rng([x[1] for x in rows], '.2f'):>12} {rng([x[2] for x in rows], '.1f'):>9} "
              f"{rng(cpu_ratios, '.2f'):>8} {rng([x[3] for x in rows], '.1f'):>13}")  # fmt: skip
    print(f"\nload average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
