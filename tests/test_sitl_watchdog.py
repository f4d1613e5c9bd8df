"""The setpoint watchdog of a swarm vehicle process, both clocks: a silent fusion center makes
the vehicle hold position, say so in its HEARTBEAT (MQS_CUSTOM_MODE HOLD) and on stderr, and
resume GUIDED when setpoints come back. The fusion center here is a test socket (sysid 250)."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from gcs.sitl.launcher import free_udp_ports
from mavwire import codec
from mavwire.domain import FlightMode, Setpoint, StateEstimate, Tick
from mavwire.endpoint import UdpEndpoint
from mavwire.link import Link

START = (1.0, 2.0, 3.0)


def vehicle(fc_port: int, *extra: str) -> subprocess.Popen:
    truth_ports = free_udp_ports(8)
    cmd = [sys.executable, "-m", "gcs", "vehicle", "--sysid", "1", "--no-signing"]
    cmd += ["--gcs", f"127.0.0.1:{fc_port}", "--truth-ports", ",".join(map(str, truth_ports))]
    cmd += ["--start", ",".join(map(str, START)), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def modes(link: Link, seconds: float, first: bool = False) -> list[FlightMode]:
    """Modes of the vehicle's HEARTBEATs within ``seconds`` (``first``: return at the first)."""
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end and not (first and out):
        if link.wait(0.05):
            for f in link.receive():
                if f.msg.get_type() == "HEARTBEAT" and f.sysid == 1:
                    out.append(codec.decode_heartbeat(f.msg).mode)
    return out


def guide(link: Link, step: int, dt_us: int = 10_000) -> None:
    t_us = step * dt_us
    ref = np.vstack([START, np.zeros((4, 3))])
    frames = codec.encode_setpoint(Setpoint(1, t_us, ref))
    frames.append(
        codec.encode_state_estimate(
            StateEstimate(1, t_us, np.array(START), np.zeros(3), np.ones(3), np.ones(3))
        )
    )
    frames.append(codec.encode_tick(Tick(step, t_us, dt_us, 1)))
    link.send_to(1, frames)


def stop(p: subprocess.Popen) -> str:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)
    return p.stderr.read().decode()


@pytest.mark.parametrize(
    "extra, silent_s",
    [
        (("--setpoint-timeout", "1.0"), 1.0),  # lockstep: wall seconds
        (("--clock", "realtime", "--speedup", "5", "--setpoint-timeout", "2.0"), 0.4),
    ],
)
def test_a_silent_fusion_center_makes_the_vehicle_hold_and_say_so(extra, silent_s) -> None:
    with UdpEndpoint() as ep:
        fc = Link(ep, 250, 190, None)
        proc = vehicle(ep.address[1], *extra)
        try:
            assert modes(fc, 30.0, first=True) == [FlightMode.GUIDED]  # announcing itself
            start = codec.encode_tick(Tick(0, 0, 10_000, 1))
            fc.send_to(1, [start])
            t_start = time.monotonic()
            if "realtime" in extra:
                for k in range(0, 20, 2):  # the vehicle flies on these, then silence
                    guide(fc, k)
                    time.sleep(0.004)
            else:
                guide(fc, 0)
            t0 = time.monotonic()
            seen = modes(fc, silent_s + 3.0)
            assert FlightMode.HOLD in seen, seen
            assert time.monotonic() - t0 >= silent_s
            # setpoints again: GUIDED, announced in the next heartbeat
            for k in range(50, 450, 2):
                if "realtime" in extra:  # stamp it with the vehicle's time: wall × 5 since start
                    k = int((time.monotonic() - t_start) * 5.0 / 0.01)
                guide(fc, k)
                if FlightMode.GUIDED in modes(fc, 0.01):
                    break
            else:
                pytest.fail("no GUIDED heartbeat after setpoints resumed")
        finally:
            err = stop(proc)
    assert "holding position (HOLD)" in err and "setpoints resumed — GUIDED" in err, err
