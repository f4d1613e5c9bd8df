"""Two processes: the per-run key crosses by environment variable, frames by loopback UDP."""

import os
import subprocess
import sys
import textwrap

from mavwire import codec
from mavwire.domain import Tick, TickAck, VehicleStatus
from mavwire.endpoint import UdpEndpoint
from mavwire.inbox import decode_inbound
from mavwire.link import Link
from mavwire.signing import DEFAULT_ENV_VAR, SigningKey

CHILD = textwrap.dedent(
    """
    import sys
    from mavwire import codec
    from mavwire.domain import FlightMode, Tick, TickAck, VehicleStatus
    from mavwire.endpoint import UdpEndpoint
    from mavwire.inbox import decode_inbound
    from mavwire.link import Link
    from mavwire.signing import SigningKey

    fc = ("127.0.0.1", int(sys.argv[1]))
    with UdpEndpoint() as ep:
        link = Link(ep, 3, 1, SigningKey.from_env())
        link.send([codec.encode_heartbeat(VehicleStatus(3, False, FlightMode.HOLD))], fc)
        for _ in range(100):
            if link.wait(0.05):
                ticks = decode_inbound(link.receive()).of_type(Tick)
                if ticks:
                    t = ticks[0]
                    link.send([codec.encode_tick_ack(TickAck(3, t.step, t.t_us))], fc)
                    print("acked", t.step, link.stats().received)
                    break
    """
)


def test_vehicle_process_signs_with_the_key_from_its_environment() -> None:
    key = SigningKey.generate()
    env = dict(os.environ, **{DEFAULT_ENV_VAR: key.to_hex()})
    with UdpEndpoint() as ep:
        fc = Link(ep, 250, 190, key)
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(ep.address[1])],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            hello = []
            for _ in range(200):  # child start-up includes importing the bindings
                if fc.wait(0.05):
                    hello = decode_inbound(fc.receive()).of_type(VehicleStatus)
                    if hello:
                        break
            assert [h.agent_id for h in hello] == [3]
            fc.send_to(3, [codec.encode_tick(Tick(5, 50_000, 10_000, 3))])
            acks = []
            for _ in range(100):
                if fc.wait(0.05):
                    acks = decode_inbound(fc.receive()).of_type(TickAck)
                    if acks:
                        break
            assert [(a.agent_id, a.step, a.t_us) for a in acks] == [(3, 5, 50_000)]
            out, err = child.communicate(timeout=10)
            assert child.returncode == 0, err
            assert out.split() == ["acked", "5", "1"]
            assert fc.stats().dropped == 0 and fc.stats().received == 2
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(timeout=5)
