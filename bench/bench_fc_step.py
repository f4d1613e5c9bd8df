"""The lockstep fusion center's CPU per step in one process, on a step's clean signed traffic:
its array path (`Link.receive_batch` tables, `gcs.sitl.step_traffic`, one compiled call per
batch and per step) against the exact path (message objects from `Link.receive`,
`decode_inbound`, each measurement placed in arrival order, `encode_swarm_step_payloads`
framed by `Link.pack`), both over the same datagrams and the same filter output.

Areas (CPU µs per step, `time.process_time`): receive (the link: checks, signatures, replay
rules), gather (acknowledgements, counts, decoding, placement), answer (every vehicle's
datagram built and framed, not sent: the socket calls are the same both ways), and the
filter step for scale (one BLAS thread, as `mqs` runs it). The socket calls are left out, so
this is the Python a step costs, not the process's CPU (`bench/bench_sitl.py` has that). Run:
``.venv/bin/python bench/bench_fc_step.py [--agents 8,32] [--steps 300] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # as `mqs` runs the fusion center: one BLAS thread

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_sitl import scenario  # noqa: E402
from test_step_traffic import exact_step  # noqa: E402

from gcs.planning.plan import plan_for_time, plan_path  # noqa: E402
from gcs.sitl.fusion_process import FusionCenterProcess, LinkState  # noqa: E402
from mavwire import codec  # noqa: E402
from mavwire.domain import LeaderMeasurement, Tick, TickAck  # noqa: E402
from mavwire.ids import GCS_COMPID, GCS_SYSID  # noqa: E402
from mavwire.link import Link  # noqa: E402
from mavwire.signing import SigningKey  # noqa: E402


def traffic(sc, key: SigningKey, dt_us: int, n_steps: int) -> list[list]:
    """Every step's datagrams, one per vehicle: a leader's measurement pair or a follower's
    relative measurements, then its acknowledgement (what the vehicles send)."""
    rng = np.random.default_rng(1)
    n, orders = sc.n_agents, tuple(sc.measured_orders)
    links = {i: Link(None, i, 1, key) for i in range(1, n + 1)}
    nbrs = {i: [j + 1 for a, j in sc.graph.edges if a == i - 1] for i in links}
    steps = []
    for k in range(n_steps):
        t_us, out = k * dt_us, []
        for i, link in links.items():
            if i <= 3:
                z = rng.normal(size=(len(orders), 3))
                frames = codec.encode_leader_measurement_payloads(
                    LeaderMeasurement(i, t_us, orders, z)
                )
            else:
                z = rng.normal(size=(len(orders), len(nbrs[i]), 3))
                frames = codec.encode_relative_payloads(i, nbrs[i], t_us, orders, z)
            frames.append(codec.encode_tick_ack_payload(TickAck(i, k, t_us)))
            out.append((link.pack(frames), ("127.0.0.1", 40_000 + i)))
        steps.append(out)
    return steps


def run(n: int, n_steps: int, key: SigningKey) -> dict[str, float]:
    sc = scenario(n)
    traj = plan_for_time(plan_path(sc), sc, 2.0 + n_steps * sc.dt_s).trajectory
    fc = FusionCenterProcess(sc, traj, key=key)
    try:
        oracle = Link(None, GCS_SYSID, GCS_COMPID, key)
        links = {i: LinkState(i) for i in fc.links}
        steps = traffic(sc, key, fc.dt_us, n_steps)
        live = list(fc.links)
        t = dict.fromkeys(
            ("recv", "gather", "answer", "recv0", "gather0", "answer0", "filter"), 0.0
        )
        clock = time.process_time
        warm = min(20, n_steps // 4)
        for k, datagrams in enumerate(steps):
            c0 = clock()
            batches = [fc.link.parse_batch([d]) for d in datagrams]
            c1 = clock()
            fc._inbox.clear()
            waiting = set(live)
            for b in batches:
                fc._take(b, k, waiting)
            y, mask = fc._close_step(k, live)
            c2 = clock()
            out = fc.fusion.step(k, y, mask)
            c3 = clock()
            rows = fc._datagrams.records(k, fc.dt_us, live, out, k + 1)
            flat = rows.view(np.uint8).reshape(len(live), -1)
            data, ends = fc.link.pack_rows(fc._datagrams.msgids, flat, fc._datagrams.offsets)
            raw = data.tobytes()  # as send_step slices it, one datagram per vehicle
            sent = [raw[a:b] for a, b in zip([0, *ends[:-1].tolist()], ends.tolist(), strict=True)]
            c4 = clock()
            frames = [[f for f in oracle.parse_datagram(d, a)] for d, a in datagrams]
            c5 = clock()
            groups = [[(d, a)] for d, a in datagrams]
            y0, mask0, _ = exact_step(sc, _Replay(frames), links, groups, k, fc.dt_us, live)
            c6 = clock()
            a = [i - 1 for i in live]
            p = out.p_diag[:, :, a].transpose(2, 1, 0)
            bundles = codec.encode_swarm_step_payloads(
                k * fc.dt_us, live, out.ref[a], out.fb_pos_m[a], out.fb_vel_m_s[a], p[:, 0], p[:, 1]
            )
            tick = [
                codec.encode_tick_payload(Tick(k + 1, (k + 1) * fc.dt_us, fc.dt_us, i))
                for i in live
            ]
            sent0 = [oracle.pack([*f, tk]) for f, tk in zip(bundles, tick, strict=True)]
            c7 = clock()
            assert np.array_equal(y, y0) and np.array_equal(mask, mask0) and mask.all()
            assert [len(s) for s in sent] == [len(s) for s in sent0]
            if k >= warm:
                for name, dt in (("recv", c1 - c0), ("gather", c2 - c1), ("filter", c3 - c2),
                                 ("answer", c4 - c3), ("recv0", c5 - c4), ("gather0", c6 - c5),
                                 ("answer0", c7 - c6)):  # fmt: skip
                    t[name] += dt
        return {name: 1e6 * v / (n_steps - warm) for name, v in t.items()}
    finally:
        fc.close()


class _Replay:
    """The exact path's datagrams already parsed (its receive cost is timed apart)."""

    def __init__(self, frames: list[list]) -> None:
        self.frames = iter(frames)

    def parse_datagram(self, data, addr):
        return next(self.frames)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default="8,32", help="comma-separated swarm sizes (default 8,32)")
    ap.add_argument("--steps", type=int, default=300, help="steps per run (default 300)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each size (default 3)")
    args = ap.parse_args()
    key = SigningKey.generate()
    print(f"fusion center, one lockstep step, CPU µs (load {os.getloadavg()[0]:.1f}, signed)")
    print(f"{'N':>3} {'receive':>15} {'gather':>15} {'answer':>15} {'filter':>7} "
          f"{'array path':>11} {'exact path':>11} {'ratio':>6}")  # fmt: skip
    for n in [int(v) for v in args.agents.split(",")]:
        for _ in range(args.repeat):
            r = run(n, args.steps, key)
            fast = r["recv"] + r["gather"] + r["answer"]
            slow = r["recv0"] + r["gather0"] + r["answer0"]
            cells = [f"{r[a]:>6.0f} / {r[a + '0']:>6.0f}" for a in ("recv", "gather", "answer")]
            print(f"{n:>3} {cells[0]:>15} {cells[1]:>15} {cells[2]:>15} {r['filter']:>7.0f} "
                  f"{fast:>11.0f} {slow:>11.0f} {fast / slow:>6.2f}")  # fmt: skip
    print("cells: array path / exact path; ratio: array over exact (receive + gather + answer)")
    print(f"load at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
