"""UDP receive and send callable from compiled code: the C library's ``recvfrom`` and
``sendto`` on a socket's file descriptor, so that a vehicle's lockstep wake-up (receive, check,
step, answer) is one compiled call with no Python in it (`vehicle_sim.fast_wake`).

The compiled code calls the C library by symbol name (``intrinsic`` calls: nothing
process-specific is baked into numba's on-disk cache; the process has the C library loaded).
IPv4 only: addresses are ``struct sockaddr_in`` as 16 bytes (:func:`sockaddr_in`, read back
with :func:`address_of`), as the swarm's UDP endpoints bind them.
"""

from __future__ import annotations

import errno as _errno
import socket
import struct
import time

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

SOCKADDR_IN_BYTES = 16
_EAGAIN, _ECONNREFUSED = _errno.EAGAIN, _errno.ECONNREFUSED
MSG_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0x40)
MSG_PEEK = socket.MSG_PEEK


def sockaddr_in(host: str, port: int) -> np.ndarray:
    """``struct sockaddr_in`` of an IPv4 ``host`` (a name is resolved once) and ``port``."""
    ip = socket.inet_aton(socket.gethostbyname(host))
    raw = struct.pack("=H", socket.AF_INET) + struct.pack("!H", port) + ip + bytes(8)
    return np.frombuffer(raw, dtype=np.uint8).copy()


def address_of(raw: bytes) -> tuple[str, int]:
    """The (host, port) of a ``struct sockaddr_in`` (16 bytes), as ``recvfrom`` gives it."""
    return socket.inet_ntoa(raw[4:8]), struct.unpack("!H", raw[2:4])[0]


def _i64_call(symbol: str, arg_bits: tuple[int, ...]):
    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.IntType(64), [ir.IntType(b) for b in arg_bits])
        fn = cgutils.get_or_insert_function(builder.module, fnty, symbol)
        cast = [
            builder.trunc(a, ir.IntType(b)) if b < 64 else a
            for a, b in zip(args, arg_bits, strict=True)
        ]
        return builder.call(fn, cast)

    return codegen


@intrinsic
def recvfrom(typingctx, fd, buf, n, flags, addr, addrlen):  # pragma: no cover - compiled
    """Compiled code only: ``recvfrom(fd, buf, n, flags, addr, addrlen)``, pointers as
    ``array.ctypes.data``; the byte count, or −1 (nothing queued with MSG_DONTWAIT, or an
    error)."""
    sig = types.int64(types.int64, types.uintp, types.int64, types.int64, types.uintp, types.uintp)
    return sig, _i64_call("recvfrom", (32, 64, 64, 32, 64, 64))


@intrinsic
def sendto(typingctx, fd, buf, n, flags, addr, addrlen):  # pragma: no cover - compiled
    """Compiled code only: ``sendto(fd, buf, n, flags, addr, addrlen)``, pointers as
    ``array.ctypes.data``; the byte count sent, or −1."""
    sig = types.int64(types.int64, types.uintp, types.int64, types.int64, types.uintp, types.int64)
    return sig, _i64_call("sendto", (32, 64, 64, 32, 64, 32))


@intrinsic
def errno(typingctx):  # pragma: no cover - compiled
    """Compiled code only: the calling thread's ``errno`` (glibc's ``__errno_location``), to
    tell "nothing queued" from an error after a −1."""

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.IntType(32).as_pointer(), [])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "__errno_location")
        return builder.sext(builder.load(builder.call(fn, [])), ir.IntType(64))

    return types.int64(), codegen


POLLIN = 1
POLLFD_WORDS = 2  # struct pollfd as int32: fd, then events (low half) and revents (high half)


def pollfd(fd: int) -> np.ndarray:
    """``struct pollfd`` of ``fd`` waiting for input, as :func:`poll` takes it."""
    return np.array([fd, POLLIN], dtype=np.int32)


@intrinsic
def poll(typingctx, fds, nfds, timeout_ms):  # pragma: no cover - compiled
    """Compiled code only: ``poll(fds, nfds, timeout_ms)``, ``fds`` as ``array.ctypes.data``
    of :func:`pollfd`; how many are ready, 0 on the timeout, −1 on an error (a signal: EINTR)."""

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.IntType(32), [ir.IntType(64), ir.IntType(64), ir.IntType(32)])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "poll")
        ptr, n, ms = args
        got = builder.call(fn, [ptr, n, builder.trunc(ms, ir.IntType(32))])
        return builder.sext(got, ir.IntType(64))

    return types.int64(types.uintp, types.int64, types.int64), codegen


@njit(cache=True)
def send_each(fd, data, ends, dsts, max_bytes):  # pragma: no cover - compiled
    """Datagram r = data[ends[r − 1]:ends[r]] (from 0) to the ``struct sockaddr_in`` dsts[r],
    each with ``sendto``: (−1 if one exceeds ``max_bytes``, nothing sent; else how many the
    OS refused as UDP may: a full buffer or a closed port), then the first other errno (0:
    none)."""
    start = 0
    for r in range(ends.size):
        if ends[r] - start > max_bytes:
            return -1, 0
        start = ends[r]
    refused = 0
    other = 0
    start = 0
    for r in range(ends.size):
        sent = sendto(fd, data.ctypes.data + start, ends[r] - start, 0,
                      dsts.ctypes.data + r * SOCKADDR_IN_BYTES, SOCKADDR_IN_BYTES)  # fmt: skip
        if sent < 0:
            e = errno()
            if e == _EAGAIN or e == _ECONNREFUSED:
                refused += 1
            elif other == 0:
                other = e
        start = ends[r]
    return refused, other


CLOCK_MONOTONIC = time.CLOCK_MONOTONIC


@intrinsic
def clock_gettime(typingctx, clock_id, timespec):  # pragma: no cover - compiled
    """Compiled code only: ``clock_gettime(clock_id, timespec)``, ``timespec`` as
    ``array.ctypes.data`` of two int64 (seconds, nanoseconds); 0, or −1 on an error."""

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.IntType(32), [ir.IntType(32), ir.IntType(64)])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_gettime")
        got = builder.call(fn, [builder.trunc(args[0], ir.IntType(32)), args[1]])
        return builder.sext(got, ir.IntType(64))

    return types.int64(types.int64, types.uintp), codegen


@njit(cache=True)
def monotonic_ns(timespec):  # pragma: no cover - compiled
    """``time.monotonic_ns()`` in compiled code (``timespec``: scratch of two int64)."""
    clock_gettime(CLOCK_MONOTONIC, timespec.ctypes.data)
    return timespec[0] * 1_000_000_000 + timespec[1]


@intrinsic
def sched_yield(typingctx):  # pragma: no cover - compiled
    """Compiled code only: ``sched_yield()``, give the CPU to another runnable process."""

    def codegen(context, builder, signature, args):
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.IntType(32), []), "sched_yield"
        )
        return builder.sext(builder.call(fn, []), ir.IntType(64))

    return types.int64(), codegen
