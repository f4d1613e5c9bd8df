"""Benchmark of the visualisation: live-view overhead on a lockstep run, 640 s log conversion
(synthetic series, and a real logged run's MCAP → VizInputs → .rrd), and the report's figures.
Plain script; prints a table; ratios are against baselines run in the same process.

    .venv/bin/python bench/bench_viz.py [--quick]

Target (issue #8): live viewing slows a lockstep run by at most 20 % (ratio ≤ 1.20). The
end-to-end ratio is noisy on a shared machine; the second figure replays a real run's steps
into LiveView alone and adds its cost per step to the engine's.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr

from gcs.engine import RunSeries, run_mission
from gcs.planning.trajectory import build_leader_trajectory
from gcs.scenario import load_scenario
from gcs.viz import entities as ent
from gcs.viz.cli import certificate_series
from gcs.viz.figures import write_figure_set
from gcs.viz.inputs import VizInputs, scene_from_scenario
from gcs.viz.live import LiveMode, LiveView, open_live_stream
from gcs.viz.rerun_view import new_stream, save_recording


def short_mission(total_time_s: float):
    sc = load_scenario(None)
    start = np.asarray(sc.planning.start_m, dtype=float)
    wp = np.array([start, start + [0.5 * total_time_s, 0.4 * total_time_s, 0.0]])
    traj = build_leader_trajectory(wp, total_time_s, np.asarray(sc.ref_xy_m)[:3])
    return sc, wp, traj


def time_run(sc, traj, observers) -> float:
    t0 = time.perf_counter()
    run_mission(sc, traj, observers=observers, record=True)
    return time.perf_counter() - t0


def bench_live(total_time_s: float, repeats: int, tmp: Path) -> list[tuple[str, float, float]]:
    sc, wp, traj = short_mission(total_time_s)
    scene = scene_from_scenario(sc, wp, total_time_s)
    d_min = scene.d_min_m
    time_run(sc, traj, [])  # warm-up: imports, JIT, caches
    base, live = [], []
    for r in range(repeats):  # interleaved, so machine load hits both alike
        base.append(time_run(sc, traj, []))
        rec, _ = open_live_stream(LiveMode.FILE, rrd_path=tmp / f"live{r}.rrd")
        view = LiveView(
            rec,
            scene,
            certificate_fn=certificate_series(traj, d_min),
            leader_paths_m=traj.leader_paths_m(),
        )
        t0 = time.perf_counter()
        result = run_mission(sc, traj, observers=[view], record=True)
        view.close()
        if view.steps_seen != result.steps_run:
            raise RuntimeError(f"LiveView saw {view.steps_seen} of {result.steps_run} steps")
        rec.disconnect()
        live.append(time.perf_counter() - t0)
    steps = int(round(total_time_s / sc.dt_s)) + 1
    b, lv = float(np.median(base)), float(np.median(live))
    return [
        (f"lockstep run, {steps} steps, no viewer (baseline, median)", b, 1.0),
        ("same run + LiveView (file sink, flush every 0.25 s, median)", lv, lv / b),
    ]


class _Collect:
    def __init__(self) -> None:
        self.steps: list = []

    def on_step(self, data) -> None:
        self.steps.append(data)


def bench_live_isolated(total_time_s: float, tmp: Path) -> list[tuple[str, float, float]]:
    """LiveView's own cost per step, replaying a real run's StepData (no engine in the loop),
    against the engine's cost per step measured on the same run."""
    sc, wp, traj = short_mission(total_time_s)
    scene = scene_from_scenario(sc, wp, total_time_s)
    collect = _Collect()
    time_run(sc, traj, [])  # warm-up
    t0 = time.perf_counter()
    run_mission(sc, traj, observers=[collect], record=True)
    engine = (time.perf_counter() - t0) / len(collect.steps)
    best = np.inf
    for r in range(3):
        rec, _ = open_live_stream(LiveMode.FILE, rrd_path=tmp / f"iso{r}.rrd")
        view = LiveView(rec, scene, certificate_fn=certificate_series(traj, scene.d_min_m))
        t0 = time.perf_counter()
        for data in collect.steps:
            view.on_step(data)
        view.close()
        best = min(best, (time.perf_counter() - t0) / len(collect.steps))
        rec.disconnect()
    return [
        ("engine, per step (collecting observer)", engine, 1.0),
        ("LiveView alone, per step (replayed StepData, best of 3)", best, 1.0 + best / engine),
    ]


def synthetic_inputs(duration_s: float, n: int, dt_s: float = 0.01) -> VizInputs:
    sc = load_scenario(None)
    k = int(round(duration_s / dt_s)) + 1
    rng = np.random.default_rng(0)
    s = RunSeries.allocate(k, n)
    s.t_s[:] = np.arange(k) * dt_s
    s.pos_desired_m[:] = np.cumsum(rng.standard_normal((k, n, 3)) * 0.01, axis=0)
    s.pos_true_m[:] = s.pos_desired_m + 0.05 * rng.standard_normal((k, n, 3))
    s.pos_est_m[:] = s.pos_true_m + 0.05 * rng.standard_normal((k, n, 3))
    s.rotor_speed_rad_s[:] = 620 + rng.standard_normal((k, n, 4))
    s.euler_rad[:] = 0.01 * rng.standard_normal((k, n, 3))
    s.tracking_error_m[:] = np.linalg.norm(s.pos_true_m - s.pos_desired_m, axis=2)
    s.estimation_error_m[:] = np.linalg.norm(s.pos_est_m - s.pos_true_m, axis=2)
    s.min_separation_m[:] = 1.8
    s.certificate_m[:] = 1.84
    scene = scene_from_scenario(sc, np.array([[0, 0, 10.0], [100, 0, 10.0]]), duration_s)
    return VizInputs(scene, s, pos_std_m=np.full((k, n, 3), 0.06))


def bench_convert(duration_s: float, tmp: Path) -> list[tuple[str, float, float]]:
    inputs = synthetic_inputs(duration_s, 8)
    k = inputs.n_steps
    t0 = time.perf_counter()
    save_recording(inputs, tmp / "conv.rrd")
    conv = time.perf_counter() - t0
    # Baseline: one rr.log per step for a single per-agent scalar series, scaled to all of
    # them (4 groups × 8 agents + 2), the way a naive converter would do it.
    rec = new_stream()
    rec.save(tmp / "perstep.rrd")
    m = min(k, 5000)
    t0 = time.perf_counter()
    for i in range(m):
        rec.set_time(ent.STEP, sequence=i)
        rec.log("plots/x", rr.Scalars(float(inputs.series.tracking_error_m[i, 0])))
    rec.flush()
    rec.disconnect()
    per_step = (time.perf_counter() - t0) * (k / m) * (4 * 8 + 2)
    size_mb = (tmp / "conv.rrd").stat().st_size / 1e6
    return [
        (f"per-step rr.log, scalar series only (est., {k} rows)", per_step, 1.0),
        (f"save_recording, {duration_s:g} s N = 8 ({size_mb:.0f} MB .rrd)", conv, conv / per_step),
    ]


def bench_log_convert(duration_s: float, tmp: Path) -> list[tuple[str, float, float]]:
    """`mqs view LOG` on a real N = 8 log of `duration_s` (the in-process engine's run log, raw
    frames only as `mqs run` writes it), against saving the same run's recording from memory."""
    from gcs.logbook.engine_observer import run_logged
    from gcs.planning.plan import plan_for_time, plan_path
    from gcs.viz.from_log import inputs_from_log
    from gcs.viz.inputs import PositionSigmaRecorder, inputs_from_run

    sc = load_scenario(None)  # the default scenario's A* path, as `mqs run --T` flies it
    path = plan_path(sc)
    traj = plan_for_time(path, sc, duration_s).trajectory
    sigma = PositionSigmaRecorder()
    log = tmp / "long.mcap"
    t0 = time.perf_counter()
    run = run_logged(sc, traj, log, waypoints_m=path.waypoints_m, decode=(), observers=[sigma])
    fly = time.perf_counter() - t0
    t0 = time.perf_counter()
    save_recording(inputs_from_run(run, sc, path, pos_std_m=sigma.pos_std_m), tmp / "mem.rrd")
    mem = time.perf_counter() - t0
    t0 = time.perf_counter()
    inputs = inputs_from_log(log)
    read = time.perf_counter() - t0
    t0 = time.perf_counter()
    save_recording(inputs, tmp / "log.rrd")
    conv = read + time.perf_counter() - t0
    mb = log.stat().st_size / 1e6
    return [
        (f"fly + log {duration_s:g} s N = 8 ({inputs.n_steps} steps, {mb:.0f} MB)", fly, 0.0),
        ("save_recording of that run from memory (baseline)", mem, 1.0),
        ("inputs_from_log alone (read + monitor_block)", read, read / mem),
        ("mqs view LOG: inputs_from_log + save_recording", conv, conv / mem),
    ]


def bench_figures(duration_s: float, tmp: Path) -> list[tuple[str, float, float]]:
    inputs = synthetic_inputs(duration_s, 8)
    t0 = time.perf_counter()
    write_figure_set(inputs, tmp / "figs")
    return [(f"write_figure_set, {duration_s:g} s N = 8 (8 PNG)", time.perf_counter() - t0, 0.0)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (smoke test)")
    args = ap.parse_args()
    run_s, repeats, long_s = (3.0, 3, 60.0) if args.quick else (10.0, 5, 640.0)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = bench_live(run_s, repeats, tmp) + bench_live_isolated(run_s, tmp)
        rows += bench_convert(long_s, tmp)
        rows += bench_log_convert(long_s, tmp)
        rows += bench_figures(long_s, tmp)
    print(f"{'case':<62} {'seconds':>11} {'ratio':>7}")
    for name, sec, ratio in rows:
        line = f"{name:<62} {sec:11.6f}"
        print(f"{line} {ratio:7.3f}" if ratio else line)
    for label, ratio in (("end to end", rows[1][2]), ("engine + LiveView cost", rows[3][2])):
        verdict = "meets" if ratio <= 1.2 else "MISSES"
        print(f"live-view slow-down, {label}: {ratio:.3f} ({verdict} the ≤ 1.20 target)")


if __name__ == "__main__":
    main()
