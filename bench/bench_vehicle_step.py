"""A vehicle process's lockstep step, CPU per step: the compiled step (`_receive_lockstep`,
vehicle_sim.fast_step) against the exact path (`_handle` of `Link.receive()`), in one process.

Two vehicle processes' objects with the same configuration get the same signed datagrams of
the fusion center's common form from a loopback link ([SET_POSITION_TARGET_LOCAL_NED,
MQS_SETPOINT_HIGHER_ORDER, ODOMETRY, MQS_TICK], random setpoints near hover); their
in-neighbours' truth is on a truth board before each tick. The CPU time (thread clock) of one
wake-up is measured from receiving the datagram to sending the answer (measurements, HEARTBEAT,
MQS_TICK_ACK), which includes the UDP receive and send but not the wait. Both answer with the
same bytes (tests/test_vehicle_fast_step.py). Run:
``.venv/bin/python bench/bench_vehicle_step.py [--steps 2000] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from engine_scenarios import short_scenario  # noqa: E402

from gcs.sitl.launcher import free_udp_ports  # noqa: E402
from mavwire import codec  # noqa: E402
from mavwire.domain import Tick  # noqa: E402
from mavwire.endpoint import UdpEndpoint  # noqa: E402
from mavwire.ids import GCS_SYSID  # noqa: E402
from mavwire.link import Link  # noqa: E402
from mavwire.signing import SigningKey  # noqa: E402
from mavwire.truth_board import TruthBoard, create_board_file  # noqa: E402
from vehicle_sim.process import VehicleConfig, VehicleProcess  # noqa: E402

N_AGENTS, DT_US = 8, 10_000


def vehicle(sc, agent_id, nbrs, fc_addr, board, key) -> VehicleProcess:
    ports = free_udp_ports(N_AGENTS)
    cfg = VehicleConfig(
        agent_id=agent_id, n_agents=N_AGENTS, in_neighbour_ids=nbrs, out_neighbour_ids=(),
        params=sc.quad, gains=sc.gains, yaw_gains=sc.yaw_gains, snap_feedforward=False,
        dt_s=DT_US * 1e-6, orders=sc.measured_orders, measurement_sigma=0.1,
        disturbance_sigma_m_s2=0.1, seed=1, start_pos_m=(0.0, 0.0, 10.0), gcs_addr=fc_addr,
        truth_addrs={i + 1: ("127.0.0.1", p) for i, p in enumerate(ports)}, key=key,
        truth_board=str(board),
    )  # fmt: skip
    v = VehicleProcess(cfg)
    v._warm_up()
    return v


def run(agent_id: int, nbrs: tuple[int, ...], steps: int) -> tuple[float, float]:
    """(exact, compiled) µs of CPU per step, median over the steps."""
    sc = short_scenario()
    key = SigningKey.generate()
    rng = np.random.default_rng(7)
    with tempfile.TemporaryDirectory() as tmp:
        boards = [create_board_file(N_AGENTS, Path(tmp)) for _ in range(2)]
        readers = [TruthBoard(b, N_AGENTS) for b in boards]
        with Link(UdpEndpoint(), GCS_SYSID, 190, key) as fc:
            vs = [vehicle(sc, agent_id, nbrs, fc.endpoint.address, b, key) for b in boards]
            wakes = (lambda: vs[0]._handle(vs[0].link.receive()), vs[1]._receive_lockstep)
            cpu = ([], [])
            truth = rng.normal(0.0, 1.0, (N_AGENTS, 4, 3))
            try:
                for k in range(steps):
                    frames = []
                    if k:
                        x = vs[0].st.x
                        ref = np.concatenate([x[:, None, :3], np.zeros((1, 4, 3))], axis=1)
                        ref += rng.normal(0.0, 0.1, ref.shape)
                        frames = codec.encode_swarm_step_payloads(
                            (k - 1) * DT_US, [agent_id], ref, x[:, :3], x[:, 3:6],
                            np.ones((1, 3)), np.ones((1, 3)),
                        )[0]  # fmt: skip
                    tick = codec.encode_tick_payload(Tick(k, k * DT_US, DT_US, agent_id))
                    data = fc.pack([*frames, tick])
                    for r in readers:
                        for j in nbrs:
                            r.write(j, k, truth[j - 1])
                    for v, wake, out in zip(vs, wakes, cpu, strict=True):
                        fc.endpoint.send(data, v.link.endpoint.address)
                        v.link.wait(1.0)
                        t0 = time.thread_time_ns()
                        wake()
                        out.append(time.thread_time_ns() - t0)
                    fc.endpoint.recv_all()
                assert np.array_equal(vs[0].st.x, vs[1].st.x)
            finally:
                for v in vs:
                    v.close()
                for r in readers:
                    r.close()
    skip = steps // 10  # the first steps load code and warm caches
    return tuple(float(np.median(c[skip:])) / 1e3 for c in cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} (2 cores shared)")
    print("vehicle            exact µs  compiled µs  ratio")
    for name, agent_id, nbrs in (("leader 1", 1, ()), ("follower 5 (2 nbr)", 5, (1, 4))):
        for _ in range(args.repeat):
            exact, fast = run(agent_id, nbrs, args.steps)
            print(f"{name:<18} {exact:9.1f} {fast:12.1f} {exact / fast:6.2f}")


if __name__ == "__main__":
    main()
