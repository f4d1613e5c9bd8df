"""The lockstep SITL's floor on this machine: what one step costs when the processes do
nothing but the step's UDP round trip (the fusion center sends one datagram to each of N
vehicle processes and waits for N replies), against `bench_sitl.py`'s real step.

Each vehicle is a bare Python process that answers every datagram with one; no MAVLink, no
model. The gap between this and the real SITL's step is the per-frame and per-step Python of
the fusion center and vehicles, not the operating system. Run:
``.venv/bin/python bench/bench_sitl_floor.py [--agents 8,32] [--steps 3000]``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import socket
import time

DT_S = 0.01  # the default scenario's step: x real time = DT_S / wall per step
LOOPBACK = "127.0.0.1"
STOP = b"stop"


def _vehicle(fc_port: int, ports: mp.Queue, reply_bytes: int) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOOPBACK, 0))
    ports.put(s.getsockname()[1])
    reply = bytes(reply_bytes)
    while True:
        data, _ = s.recvfrom(2048)
        if data == STOP:
            s.close()
            return
        s.sendto(reply, (LOOPBACK, fc_port))


def floor(n: int, steps: int, down_bytes: int = 200, up_bytes: int = 300) -> dict:
    """Wall and CPU per lockstep round trip with n bare vehicle processes."""
    fc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fc.bind((LOOPBACK, 0))
    fc.settimeout(10.0)
    ports: mp.Queue = mp.Queue()
    procs = [
        mp.Process(target=_vehicle, args=(fc.getsockname()[1], ports, up_bytes), daemon=True)
        for _ in range(n)
    ]
    for p in procs:
        p.start()
    addrs: list[tuple[str, int]] = []
    try:
        addrs += [(LOOPBACK, ports.get(timeout=30)) for _ in range(n)]
        down = bytes(down_bytes)
        t0, c0 = time.perf_counter(), os.times()
        for _ in range(steps):
            for a in addrs:
                fc.sendto(down, a)
            for _ in range(n):
                fc.recvfrom(2048)
        wall = time.perf_counter() - t0
        c1 = os.times()
    finally:
        for a in addrs:
            fc.sendto(STOP, a)
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
        fc.close()
    c2 = os.times()
    return {
        "wall_ms": 1e3 * wall / steps,
        "fc_cpu_ms": 1e3 * (c1.user + c1.system - c0.user - c0.system) / steps,
        "vehicle_cpu_ms": 1e3 * (c2.children_user + c2.children_system) / steps / n,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default="8,32", help="comma-separated N (default 8,32)")
    ap.add_argument("--steps", type=int, default=3000, help="round trips per N (default 3000)")
    args = ap.parse_args()
    print(f"bare lockstep round trips on loopback, load {os.getloadavg()[0]:.1f} (2 cores)")
    print(f"{'N':>4}{'wall ms':>9}{'x real':>8}{'FC cpu ms':>11}{'veh cpu ms':>12}")
    for n in (int(v) for v in args.agents.split(",")):
        r = floor(n, args.steps)
        print(
            f"{n:>4}{r['wall_ms']:>9.3f}{DT_S / (r['wall_ms'] / 1e3):>8.1f}"
            f"{r['fc_cpu_ms']:>11.3f}{r['vehicle_cpu_ms']:>12.4f}"
        )
    print("x real: the 10 ms step over the round trip's wall time; compare bench_sitl.py")


if __name__ == "__main__":
    main()
