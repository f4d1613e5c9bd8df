"""Benchmark: what the run log costs the fusion center at N = 8, and how fast replay runs.

A. The fusion center's logging cost (the SITL path, where the datagrams exist anyway): the real
   `FusionCenter.step` (default scenario, T = 640 s) in a loop is the baseline; the logged loop
   adds, per step, what the SITL fusion center hands to `RunLog`: 8 datagrams in, 8 out (real
   frames, encoded beforehand by the codec) and the estimate. Writers: in-process, child
   process (offload), child process decoding every frame to JSON.
B. The in-process engine's observer (it encodes every frame itself): `run_mission` on the
   default scenario for a few seconds, with and without `EngineLogObserver`.
C. Replay of a 640 s, N = 8 log written by the in-process engine (default scenario, T = 640 s,
   64 001 steps): fast path, exact parser, and the bare filter loop over the same steps.
D. The in-process engine's framing of a step's datagrams: codec + pymavlink vs `frame_batch`.
Figures are wall and CPU (process) times; ratios against baselines measured in this process.

Run: .venv/bin/python bench/bench_replay.py [--steps 2000] [--replay-T 640] [--skip-replay]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def part_a(steps: int, tmp: Path) -> list[tuple]:
    import numpy as np

    from gcs.engine import StepData
    from gcs.fusion import FusionCenter
    from gcs.logbook.engine_observer import EngineLogObserver
    from gcs.logbook.runlog import RunLog
    from gcs.logbook.topics import Direction
    from gcs.planning.plan import make_plan
    from gcs.scenario import load_scenario

    sc = load_scenario(None)
    plan = make_plan(sc, 640.0)
    rng = np.random.default_rng(0)
    n = sc.n_agents
    fc = FusionCenter(sc, plan.trajectory, steps)
    y0, mask = fc.empty_measurements()
    mask[:] = True
    ys = [y0 + 0.01 * rng.standard_normal(y0.shape) for _ in range(steps)]
    # real datagrams of each step, encoded once by the codec (the SITL has them anyway)
    enc = EngineLogObserver(RunLog(tmp / "enc.mcap"), sc)
    datagrams = []
    for k in range(steps):
        out = fc.step(k, ys[k], mask)
        meas = {i: np.zeros((len(sc.measured_orders), len(fc.rows[i]), 3)) for i in range(n)}
        data = StepData(k, k * sc.dt_s, meas, out, None, None, None, None)
        t_us = k * enc.dt_us
        datagrams.append(
            [(Direction.IN, i + 1, enc.inbound(i, t_us, k, meas[i])) for i in range(n)]
            + [(Direction.OUT, i + 1, enc.outbound(i, t_us, k, data)) for i in range(n)]
        )
    enc.log.close()

    def loop(log, period_s: float = 0.0) -> float:
        """Run the steps; seconds spent inside the logging calls. `period_s` > 0 pads each
        step to that period by sleeping, as the SITL fusion center waits on its sockets."""
        fcl = FusionCenter(sc, plan.trajectory, steps)
        spent = stepping = spent_cpu = stepping_cpu = 0.0
        clock, cpu = time.perf_counter, time.thread_time  # thread CPU: preemption excluded
        next_t = clock()
        for k in range(steps):
            t_step, c_step = clock(), cpu()
            out = fcl.step(k, ys[k], mask)
            t0, c0 = clock(), cpu()
            stepping += t0 - t_step
            stepping_cpu += c0 - c_step
            if log is not None:
                t = k * 10_000_000
                for d, s, b in datagrams[k]:
                    log.datagram(d, s, b, t)
                log.estimate(k, t, out.estimate, out.p_diag)
                spent += clock() - t0
                spent_cpu += cpu() - c0
            if period_s:
                next_t += period_s
                pause = next_t - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)
        return spent, stepping, spent_cpu, stepping_cpu

    loop(None)  # warm-up
    _, base_w, base_c = _timed(lambda: loop(None))
    rows = [("fusion step, no logging (baseline)", base_w, base_c, 0.0, base_w, 0.0, 1.0, "")]
    for label, kw, period_s in (
        ("RunLog in-process, raw only", {"decode": ()}, 0.0),
        ("RunLog in-process, every frame decoded", {}, 0.0),
        ("RunLog offload (child), raw only", {"decode": (), "offload": True}, 0.0),
        ("RunLog offload (child), every frame decoded", {"offload": True}, 0.0),
        ("offload, raw only, steps paced to 1 ms", {"decode": (), "offload": True}, 1e-3),
        ("offload, every frame decoded, paced to 2 ms", {"offload": True}, 2e-3),
    ):
        log = RunLog(tmp / f"a-{len(rows)}.mcap", **kw)
        (spent, stepping, spent_c, stepping_c), w, c = _timed(
            lambda log=log, p=period_s: loop(log, p)
        )
        _, wc, cc = _timed(log.close)
        note = f"close waited {wc:.2f} s" if kw.get("offload") else ""
        if period_s:
            note += f"; fusion step here {stepping / steps * 1e6:.0f} us"
        rows.append((label, w if not period_s else stepping + spent, c, spent, stepping,
                     spent_c, stepping_c, note))  # fmt: skip
    # the share is against the fusion step timed in the same loop (a paced loop runs colder)
    return [
        (label, w / steps, c / steps, spent / steps, spent / stepping, sc_ / stc, note)
        for label, w, c, spent, stepping, sc_, stc, note in rows
    ]


def part_b(total_time_s: float) -> tuple[float, float, int]:
    """The in-process engine on the same mission without a log: (wall s, cpu s, steps)."""
    from gcs.engine import run_mission
    from gcs.planning.plan import make_plan
    from gcs.scenario import load_scenario

    sc = load_scenario(None)
    traj = make_plan(sc, total_time_s).trajectory
    res, w, c = _timed(lambda: run_mission(sc, traj, record=False))
    return w, c, res.steps_run


def part_d(tmp: Path, n_steps: int = 1000) -> list[tuple[str, float]]:
    """The in-process engine's frames of `n_steps` real steps: CPU µs a step to build a step's
    16 datagrams through the codec + pymavlink, and through `frame_batch` (the same bytes)."""
    import numpy as np

    from gcs.engine import run_mission
    from gcs.logbook.engine_observer import EngineLogObserver
    from gcs.logbook.runlog import RunLog
    from gcs.planning.plan import make_plan
    from gcs.scenario import load_scenario

    sc = load_scenario(None)
    steps = []

    class Keep:
        def on_step(self, data):
            if len(steps) < n_steps:
                steps.append(data)

    run_mission(sc, make_plan(sc, 20.0).trajectory, record=False, observers=[Keep()])
    rows = []
    for label, batch in (("codec + pymavlink pack", False), ("StepFramer (frame_batch)", True)):
        obs = EngineLogObserver(RunLog(tmp / f"d-{batch}.mcap", decode=()), sc, batch=batch)
        c0 = time.process_time()
        for d in steps:
            t_us = d.step * obs.dt_us
            if batch:  # what the writer does with the observer's arrays (engine_frames)
                ids = [i for i in range(sc.n_agents) if i in d.measurements]
                allz = np.concatenate([d.measurements[i].transpose(1, 0, 2) for i in ids])
                obs.framer.inbound(t_us, d.step, allz, ids, [0] * len(ids))
                out = d.fusion
                obs.framer.outbound(
                    t_us, d.step, out.ref, out.fb_pos_m, out.fb_vel_m_s, out.p_diag, 0
                )
            else:
                for i in range(sc.n_agents):
                    obs.inbound(i, t_us, d.step, d.measurements[i])
                    obs.outbound(i, t_us, d.step, d)
        rows.append((label, (time.process_time() - c0) / len(steps)))
        obs.log.close()
    return rows


def part_c(tmp: Path, total_time_s: float) -> tuple[list[tuple], Path, tuple]:
    import numpy as np

    from gcs.fusion import FusionCenter
    from gcs.logbook.engine_observer import run_logged
    from gcs.logbook.replay import replay
    from gcs.planning.plan import make_plan
    from gcs.scenario import load_scenario

    sc = load_scenario(None)
    plan = make_plan(sc, total_time_s)
    path = tmp / f"run-{total_time_s:g}s.mcap"
    res, wg, cg = _timed(lambda: run_logged(sc, plan.trajectory, path, decode=(), record=False))
    sim_s = res.steps_run * sc.dt_s
    rows = []
    for label, exact in (("replay, fast path", False), ("replay, exact parser", True)):
        rep, w, c = _timed(lambda exact=exact: replay(path, exact_parser=exact))
        rows.append((label, rep.steps, w, c, sim_s / w, sim_s / c, rep.max_abs_diff))
    for label, whole in (("bare FusionCenter.step loop", True), ("bare filter.step loop", False)):
        fc = FusionCenter(sc, plan.trajectory, res.steps_run)
        y, mask = fc.empty_measurements()
        mask[:] = True

        def bare(fc=fc, y=y, mask=mask, whole=whole):
            for k in range(res.steps_run):
                if whole:
                    fc.step(k, y, mask)
                else:  # what replay runs: the filter alone
                    fc.filter.step(fc.lead_all[k - 1] if k else None, y, mask)

        _, w, c = _timed(bare)
        rows.append((label, res.steps_run, w, c, sim_s / w, sim_s / c, float("nan")))
    del np
    return rows, path, (wg, cg, res.steps_run)


def main() -> None:
    if any(os.environ.get(v) != "1" for v in _BLAS_VARS):
        # one BLAS thread, set before numpy loads (hence the re-exec), as `mqs` does
        env = dict(os.environ, **dict.fromkeys(_BLAS_VARS, "1"))
        os.execve(sys.executable, [sys.executable, *sys.argv], env)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="steps of part A")
    ap.add_argument("--replay-T", type=float, default=640.0, help="mission T of part C (s)")
    ap.add_argument("--skip-replay", action="store_true")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_replay_"))
    print(f"load average at start: {os.getloadavg()[0]:.2f} (2 cores)\n")

    print(f"A. logging cost on the fusion center, N = 8, {args.steps} steps, 16 datagrams + 1 "
          "estimate per step")  # fmt: skip
    print(f"{'loop':<46} {'wall us/step':>12} {'cpu us/step':>12} {'in log calls':>13} "
          f"{'vs step':>8} {'vs step (thread cpu)':>21}  note")  # fmt: skip
    for label, w, c, spent, share, share_cpu, note in part_a(args.steps, tmp):
        print(f"{label:<46} {w * 1e6:12.1f} {c * 1e6:12.1f} {spent * 1e6:13.1f} "
              f"{share * 100:7.1f}% {share_cpu * 100:20.1f}%  {note}")  # fmt: skip
    print("   (paced rows: wall = fusion step + log calls, the rest of the period is sleep; the\n"
          "    share is against the fusion step timed inside the same loop)")  # fmt: skip

    print("\nD. framing a step's 16 datagrams (in-process engine), CPU per step")
    d_rows = part_d(tmp)
    for label, c in d_rows:
        print(f"{label:<46} {c * 1e6:9.1f} us  ({d_rows[0][1] / c:.1f}x faster than the codec)")

    if not args.skip_replay:
        print(f"\nB/C. a T = {args.replay_T:g} s, N = 8 mission, logged by the in-process engine")
        rows, path, (wg, cg, n_logged) = part_c(tmp, args.replay_T)
        wp, cp, n_plain = part_b(args.replay_T)
        print("B. the in-process engine on that mission, with and without EngineLogObserver")
        print(f"{'run':<46} {'steps':>7} {'wall s':>8} {'cpu s':>8} {'wall us/step':>13}")
        for label, w, c, n in (
            ("no log", wp, cp, n_plain),
            ("logged (raw only)", wg, cg, n_logged),
        ):
            print(f"{label:<46} {n:7d} {w:8.2f} {c:8.2f} {w / n * 1e6:13.1f}")
        print(f"   logging adds {(wg / n_logged - wp / n_plain) * 1e6:.0f} us/step "
              f"({wg / wp:.1f}x the plain run)\n")  # fmt: skip
        print(f"C. replay of that log: {path.stat().st_size / 1e6:.1f} MB")
        print(f"{'what':<40} {'steps':>7} {'wall s':>8} {'cpu s':>8} {'x real (wall)':>14} "
              f"{'x real (cpu)':>13} {'max |diff|':>11}")  # fmt: skip
        for label, n, w, c, xw, xc, diff in rows:
            print(f"{label:<40} {n:7d} {w:8.2f} {c:8.2f} {xw:14.1f} {xc:13.1f} {diff:11.3g}")
    print(f"\nload average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
