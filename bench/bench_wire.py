"""Wire cost per message and per datagram bundle, as ratios to pymavlink's plain encode.

Baseline (same process): pymavlink packing one LOCAL_POSITION_NED, unsigned, no codec.
Rows: codec encode + pack (signed, as a run sends) and parse + codec decode (signature
checked), per message type and per typical one-datagram bundle. Run:
``.venv/bin/python bench/bench_wire.py``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from mavwire import codec
from mavwire import frame_kernels as fk
from mavwire.domain import (
    FlightMode,
    LeaderMeasurement,
    RelativeMeasurement,
    Setpoint,
    StateEstimate,
    Tick,
    Truth,
    VehicleStatus,
)
from mavwire.endpoint import UdpEndpoint
from mavwire.framing import pack_frame, parse_frames, payload_of
from mavwire.generated import mqs as mav
from mavwire.link import Link
from mavwire.signing import SigningKey


def best_us(fn: Callable[[], object], n: int = 2000, repeats: int = 5) -> float:
    """Best-of-``repeats`` mean wall time of ``fn`` in microseconds."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main() -> None:
    rng = np.random.default_rng(0)
    key = SigningKey.generate()
    now = time.time()
    with UdpEndpoint() as ep_v, UdpEndpoint() as ep_fc:
        vehicle = Link(ep_v, 4, 1, key, time_fn=lambda: now)
        fc = Link(ep_fc, 250, 190, key, time_fn=lambda: now)

        plain = mav.MAVLink(None, 4, 1)
        lpn = mav.MAVLink_local_position_ned_message(10, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
        base_encode = best_us(lambda: lpn.pack(plain))
        lpn_bytes = lpn.pack(plain)
        parser = mav.MAVLink(None, 250, 190)
        base_parse = best_us(lambda: parser.decode(bytearray(lpn_bytes)))

        leader = LeaderMeasurement(1, 10_000, (0, 1, 2, 3), rng.normal(size=(4, 3)))
        rels = [
            RelativeMeasurement(4, j, 10_000, (0, 1, 2, 3), rng.normal(size=(4, 3)))
            for j in (1, 5, 7)
        ]
        setpoint = Setpoint(4, 10_000, rng.normal(size=(5, 3)), yaw_rad=0.1)
        estimate = StateEstimate(4, 10_000, *rng.normal(size=(2, 3)), np.ones(3), np.ones(3))
        truth = Truth(4, 10_000, rng.normal(size=(4, 3)))
        tick = Tick(1, 10_000, 10_000)
        status = VehicleStatus(4, True, FlightMode.GUIDED)

        cases: list[tuple[str, Callable[[], list]]] = [
            (
                "LOCAL_POSITION_NED+MQS_LEADER_HIGHER_ORDER (leader)",
                lambda: codec.encode_leader_measurement(leader),
            ),
            ("MQS_RELATIVE_STATE", lambda: [codec.encode_relative_measurement(rels[0])]),
            (
                "SET_POSITION_TARGET_LOCAL_NED+MQS_SETPOINT_HIGHER_ORDER",
                lambda: codec.encode_setpoint(setpoint),
            ),
            ("ODOMETRY (own estimate)", lambda: [codec.encode_state_estimate(estimate)]),
            ("MQS_TRUTH", lambda: [codec.encode_truth(truth)]),
            ("MQS_TICK", lambda: [codec.encode_tick(tick)]),
            ("HEARTBEAT", lambda: [codec.encode_heartbeat(status)]),
            (
                "bundle: follower step (3 relatives)",
                lambda: [codec.encode_relative_measurement(r) for r in rels],
            ),
            (
                "bundle: FC -> vehicle (setpoint pair + ODOMETRY)",
                lambda: codec.encode_setpoint(setpoint) + [codec.encode_state_estimate(estimate)],
            ),
        ]
        decoders = {
            "LOCAL_POSITION_NED": None,
            "MQS_LEADER_HIGHER_ORDER": None,
            "MQS_RELATIVE_STATE": codec.decode_relative_measurement,
            "SET_POSITION_TARGET_LOCAL_NED": None,
            "MQS_SETPOINT_HIGHER_ORDER": None,
            "ODOMETRY": lambda m: codec.decode_state_estimate(m, 4),
            "MQS_TRUTH": codec.decode_truth,
            "MQS_TICK": codec.decode_tick,
            "HEARTBEAT": codec.decode_heartbeat,
        }

        def decode_all(inbound: list) -> None:
            msgs = [i.msg for i in inbound]
            k = 0
            while k < len(msgs):
                t = msgs[k].get_type()
                if t == "LOCAL_POSITION_NED":
                    codec.decode_leader_measurement(msgs[k], msgs[k + 1])
                    k += 2
                elif t == "SET_POSITION_TARGET_LOCAL_NED":
                    codec.decode_setpoint(msgs[k], msgs[k + 1])
                    k += 2
                else:
                    decoders[t](msgs[k])
                    k += 1

        print(
            f"baseline: pymavlink LOCAL_POSITION_NED pack {base_encode:.2f} us, "
            f"decode {base_parse:.2f} us (unsigned, no codec)"
        )
        print(
            f"{'case':58s} {'frames':>6s} {'bytes':>6s} {'enc us':>8s} {'x base':>7s} "
            f"{'dec us':>8s} {'x base':>7s}"
        )
        for name, make in cases:
            msgs = make()
            n_frames = len(msgs)
            enc = best_us(lambda make=make: vehicle.pack(make()), n=1000)
            # every parse needs a fresh signed datagram (a repeated one is a replay)
            datagrams = [vehicle.pack(make()) for _ in range(5 * 1000 + 10)]
            it = iter(datagrams)
            addr = ep_v.address

            def parse_decode(it=it, addr=addr) -> None:
                decode_all(fc.parse_datagram(next(it), addr))

            dec = best_us(parse_decode, n=1000)
            size = len(datagrams[0])
            print(
                f"{name:58s} {n_frames:6d} {size:6d} {enc:8.2f} {enc / base_encode:7.1f} "
                f"{dec:8.2f} {dec / base_parse:7.1f}"
            )
        # the whole path of one step's bundle: pack, sendto, select, recvfrom, parse, decode
        bundle = [codec.encode_relative_measurement(r) for r in rels]

        def loopback() -> None:
            vehicle.send(bundle, ep_fc.address)
            fc.wait(1.0)
            decode_all(fc.receive())

        rt = best_us(loopback, n=1000)
        print(
            f"{'loopback: follower bundle send -> receive -> decode':58s} {3:6d} "
            f"{len(vehicle.pack(bundle)):6d} {rt:8.2f} {rt / base_encode:7.1f}"
        )
        assert fc.stats().dropped == 0, fc.stats()
        framing_vs_pymavlink(key)


def framing_vs_pymavlink(key: SigningKey, rounds: int = 7, n: int = 300) -> None:
    """mavwire.framing against pymavlink's own pack / parse_buffer on the same signed frames
    (an FC -> vehicle bundle), timed in alternating batches so that load affects both alike."""
    rng = np.random.default_rng(1)
    frames = codec.encode_setpoint(Setpoint(4, 10_000, rng.normal(size=(5, 3)))) + [
        codec.encode_state_estimate(
            StateEstimate(4, 10_000, *rng.normal(size=(2, 3)), np.ones(3), np.ones(3))
        ),
        codec.encode_tick(Tick(1, 10_000, 10_000, 4)),
    ]

    def signer() -> mav.MAVLink:
        m = mav.MAVLink(None, 250, 190)
        m.signing.secret_key, m.signing.sign_outgoing = key.secret, True
        m.signing.timestamp = 10**12
        return m

    def receiver() -> mav.MAVLink:
        m = mav.MAVLink(None, 4, 1)
        m.robust_parsing = True
        m.signing.secret_key, m.signing.timestamp = key.secret, 10**12
        return m

    ref_tx, our_tx = signer(), signer()
    datagrams = [b"".join(f.pack(ref_tx) for f in frames) for _ in range(2 * rounds * n)]
    it = iter(datagrams)
    ref_rx, our_rx = receiver(), receiver()
    t = {"pack_ref": 0.0, "pack_ours": 0.0, "parse_ref": 0.0, "parse_ours": 0.0}
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            b"".join(f.pack(ref_tx) for f in frames)
        t1 = time.perf_counter()
        for _ in range(n):
            b"".join(pack_frame(f, 0, 250, 190, our_tx.signing) for f in frames)
        t2 = time.perf_counter()
        for _ in range(n):
            ref_rx.parse_buffer(next(it))
        t3 = time.perf_counter()
        for _ in range(n):
            parse_frames(our_rx, next(it))
        t4 = time.perf_counter()
        for k, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            t[k] += dt
    per = {k: 1e6 * v / (rounds * n) for k, v in t.items()}
    print(
        f"framing, FC -> vehicle bundle ({len(frames)} signed frames): pack {per['pack_ours']:.1f}"
        f" us vs pymavlink {per['pack_ref']:.1f} us ({per['pack_ref'] / per['pack_ours']:.1f}x);"
        f" parse {per['parse_ours']:.1f} us vs parse_buffer {per['parse_ref']:.1f} us"
        f" ({per['parse_ref'] / per['parse_ours']:.1f}x)"
    )
    # the compiled kernels on the same bundle: one build, one scan (SHA-256 through hashlib)
    ids = np.array([f._header.msgId for f in frames], dtype=np.int64)
    pays = [payload_of(f) for f in frames]
    offsets = np.cumsum([0] + [len(p) for p in pays]).astype(np.int64)
    flat = np.frombuffer(b"".join(pays), dtype=np.uint8)
    sig = signer().signing
    want = b"".join(pack_frame(f, j, 250, 190, sig) for j, f in enumerate(frames))
    assert fk.build(flat, offsets, ids, 0, 250, 190, key.secret, 0, 10**12) == want
    ref_tx = signer()
    it = iter([b"".join(f.pack(ref_tx) for f in frames) for _ in range(2 * rounds * n)])
    ref_rx = receiver()
    t = {"pack_ref": 0.0, "build": 0.0, "parse_ref": 0.0, "scan": 0.0}
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            b"".join(f.pack(ref_tx) for f in frames)
        t1 = time.perf_counter()
        for _ in range(n):
            fk.build(flat, offsets, ids, 0, 250, 190, key.secret, 0, 10**12)
        t2 = time.perf_counter()
        for _ in range(n):
            ref_rx.parse_buffer(next(it))
        t3 = time.perf_counter()
        for _ in range(n):
            fk.scan(next(it), key.secret)
        t4 = time.perf_counter()
        for k, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            t[k] += dt
    per = {k: 1e6 * v / (rounds * n) for k, v in t.items()}
    print(
        f"frame kernels, same bundle: build {per['build']:.1f} us vs pymavlink"
        f" {per['pack_ref']:.1f} us ({per['pack_ref'] / per['build']:.1f}x); scan"
        f" {per['scan']:.1f} us vs parse_buffer {per['parse_ref']:.1f} us"
        f" ({per['parse_ref'] / per['scan']:.1f}x)"
    )


if __name__ == "__main__":
    main()
