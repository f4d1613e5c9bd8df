"""Benchmark: what logging costs the fusion center per step at N = 8, and read-back speed.

Baseline: the real fusion-center step (`gcs.fusion.FusionCenter.step`, default scenario,
T = 640 s) in a loop. Logged: the same loop plus what the engine logs per step: 32 MAVLink
frames (per vehicle LOCAL_POSITION_NED and ATT_POS_MOCAP in, SET_POSITION_TARGET_LOCAL_NED and
ODOMETRY out; pymavlink-encoded beforehand, raw + decoded) and the estimate record. Figures are
per-step wall times and ratios against the baseline measured in the same process.

Run: .venv/bin/python bench/bench_logbook.py [--steps 2000]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType
from pymavlink.dialects.v20 import common as mav

from gcs.fusion import FusionCenter
from gcs.logbook import Logbook, open_log
from gcs.logbook.offload import LogbookProcess
from gcs.logbook.topics import Direction
from gcs.planning.plan import make_plan
from gcs.scenario import load_scenario

DT_NS = 10_000_000
_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def make_frames(n_steps: int, n_agents: int, rng: np.random.Generator) -> list[list[tuple]]:
    """Per step, the frames crossing the fusion center: (direction, sysid, name, raw, fields)."""
    gcs_link = mav.MAVLink(None, srcSystem=250, srcComponent=190)
    links = [mav.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(n_agents)]
    steps = []
    for k in range(n_steps):
        frames = []
        for i, link in enumerate(links):
            v = rng.standard_normal(12).astype(np.float32).tolist()
            q = [1.0, 0.0, 0.0, 0.0]
            msgs = [
                (Direction.IN, link, link.local_position_ned_encode(k * 10, *v[:6])),
                (Direction.IN, link, link.att_pos_mocap_encode(k * 10_000, q, *v[:3])),
                (
                    Direction.OUT,
                    gcs_link,
                    gcs_link.set_position_target_local_ned_encode(
                        k * 10, i + 1, 1, 1, 0, *v[:9], 0.0, 0.0
                    ),
                ),
                (
                    Direction.OUT,
                    gcs_link,
                    gcs_link.odometry_encode(
                        k * 10_000, 1, 1, *v[:3], q, *v[3:9], [float("nan")] * 21, [0.0] * 21
                    ),
                ),
            ]
            for d, ln, m in msgs:
                frames.append((d, i + 1, m.get_type(), bytes(m.pack(ln)), m.to_dict()))
        steps.append(frames)
    return steps


def run_loop(fc: FusionCenter, ys, mask, frames, log, with_fields: bool = True) -> float:
    t0 = time.perf_counter()
    for k, (y, fr) in enumerate(zip(ys, frames, strict=True)):
        out = fc.step(k, y, mask)
        if log is not None:
            t = k * DT_NS
            for d, s, name, raw, fields in fr:
                log.frame(d, s, name, raw, fields if with_fields else None, t)
            log.estimate(k, t, out.estimate, out.p_diag)
    return time.perf_counter() - t0


def logging_time_in_paced_loop(fc, ys, mask, frames, log, period_s: float, with_fields: bool):
    """Seconds per step spent inside the logging calls when each step lasts `period_s` (the
    rest of the step is spent waiting, as the SITL fusion center waits on its sockets)."""
    spent = 0.0
    next_t = time.perf_counter()
    for k, (y, fr) in enumerate(zip(ys, frames, strict=True)):
        out = fc.step(k, y, mask)
        t = k * DT_NS
        t0 = time.perf_counter()
        for d, s, name, raw, fields in fr:
            log.frame(d, s, name, raw, fields if with_fields else None, t)
        log.estimate(k, t, out.estimate, out.p_diag)
        spent += time.perf_counter() - t0
        next_t += period_s
        pause = next_t - time.perf_counter()
        if pause > 0:
            time.sleep(pause)
    return spent / len(ys)


def main() -> None:
    if any(os.environ.get(v) != "1" for v in _BLAS_VARS):
        # One BLAS thread, set before numpy loads (hence the re-exec): on this shared 2-core
        # machine a multi-threaded BLAS made the fusion step ~100x slower under load.
        env = dict(os.environ, **dict.fromkeys(_BLAS_VARS, "1"))
        os.execve(sys.executable, [sys.executable, *sys.argv], env)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    steps = ap.parse_args().steps
    rng = np.random.default_rng(0)
    sc = load_scenario(None)
    plan = make_plan(sc, 640.0)
    n = sc.formation.n_agents
    frames = make_frames(steps, n, rng)
    per_step = len(frames[0])

    def fresh_fc() -> tuple[FusionCenter, list, np.ndarray]:
        try:
            fc = FusionCenter(sc, plan.trajectory, steps)
        except TypeError:  # an older FusionCenter without the precomputed plan
            fc = FusionCenter(sc, plan.trajectory)
        y0, mask = fc.empty_measurements()
        mask[:] = True
        ys = [y0 + 0.01 * rng.standard_normal(y0.shape) for _ in range(steps)]
        return fc, ys, mask

    tmp = Path(tempfile.mkdtemp(prefix="bench_logbook_"))
    rows = []
    fc, ys, mask = fresh_fc()
    run_loop(fc, ys[:50], mask, frames[:50], None)  # warm-up (steady-state gain, caches)
    fc, ys, mask = fresh_fc()
    base = run_loop(fc, ys, mask, frames, None) / steps
    rows.append(("fusion step, no logging (baseline)", base, 0.0, ""))
    for label, comp in (
        ("Logbook in-process, zstd", CompressionType.ZSTD),
        ("Logbook in-process, no compression", CompressionType.NONE),
    ):
        fc, ys, mask = fresh_fc()
        with Logbook(tmp / f"{comp.name}.mcap", compression=comp) as lb:
            t = run_loop(fc, ys, mask, frames, lb) / steps
        rows.append((label, t, t / base - 1.0, ""))
    for label, dialect in (
        ("LogbookProcess, caller sends fields", None),
        ("LogbookProcess, child decodes the frames", "pymavlink.dialects.v20.common"),
    ):
        fc, ys, mask = fresh_fc()
        lp = LogbookProcess(tmp / f"offload-{dialect}.mcap", decode_dialect=dialect)
        t = run_loop(fc, ys, mask, frames, lp, with_fields=dialect is None) / steps
        t_close0 = time.perf_counter()
        lp.close()
        drain = time.perf_counter() - t_close0
        rows.append((label, t, t / base - 1.0, f"child busy {drain:.2f} s after the loop"))
        total = t + drain / steps
        rows.append(("  same, incl. waiting for the child", total, total / base - 1.0, ""))

    paced = []
    for period_ms in (1.0, 2.0):
        for label, dialect in (
            ("caller sends fields", None),
            ("child decodes", "pymavlink.dialects.v20.common"),
        ):
            fc, ys, mask = fresh_fc()
            lp = LogbookProcess(tmp / f"paced-{period_ms}-{dialect}.mcap", decode_dialect=dialect)
            spent = logging_time_in_paced_loop(
                fc, ys, mask, frames, lp, period_ms * 1e-3, with_fields=dialect is None
            )
            lp.close()
            paced.append((f"LogbookProcess, {label}, step {period_ms:.0f} ms", spent, period_ms))
        fc, ys, mask = fresh_fc()
        with Logbook(tmp / f"paced-{period_ms}-inproc.mcap") as lb:
            spent = logging_time_in_paced_loop(fc, ys, mask, frames, lb, period_ms * 1e-3, True)
        paced.append((f"Logbook in-process, step {period_ms:.0f} ms", spent, period_ms))

    print(f"N = {n}, {steps} steps, {per_step} frames + 1 estimate per step\n")
    print(f"{'loop':<48} {'us/step':>9} {'added vs baseline':>18}  note")
    for label, t, ratio, note in rows:
        print(f"{label:<48} {t * 1e6:9.1f} {ratio * 100:17.1f}%  {note}")

    print("\npaced loop (each step padded to a fixed period by sleeping, as on the wire):")
    print(f"{'loop':<48} {'us/step in logging calls':>25} {'share of step':>14}")
    for label, spent, period_ms in paced:
        print(f"{label:<48} {spent * 1e6:25.1f} {spent / (period_ms * 1e-3) * 100:13.1f}%")

    path = tmp / "ZSTD.mcap"
    sim_s = steps * DT_NS * 1e-9
    with open_log(path) as log:
        total_msgs = log.statistics().message_count
        t0 = time.perf_counter()
        n_all = sum(1 for _ in log.frames())
        t_all = time.perf_counter() - t0
        t0 = time.perf_counter()
        n_in = sum(1 for _ in log.frames(direction=Direction.IN))
        t_in = time.perf_counter() - t0
        t0 = time.perf_counter()
        n_fo = sum(1 for _ in log.frames(direction=Direction.IN, log_time_order=False))
        t_fo = time.perf_counter() - t0
    print(
        f"\nread-back of {path.name} ({path.stat().st_size / 1e6:.1f} MB, {total_msgs} messages, "
        f"{sim_s:.0f} s of sim time)"
    )
    print(f"{'what':<48} {'frames':>9} {'s':>8} {'x real time':>12}")
    print(f"{'all raw frames, log-time order':<48} {n_all:9d} {t_all:8.3f} {sim_s / t_all:12.1f}")
    print(f"{'frames in (what replay reads)':<48} {n_in:9d} {t_in:8.3f} {sim_s / t_in:12.1f}")
    label = "frames in, file order (log_time_order=False)"
    print(f"{label:<48} {n_fo:9d} {t_fo:8.3f} {sim_s / t_fo:12.1f}")


if __name__ == "__main__":
    main()
