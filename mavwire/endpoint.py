"""A non-blocking UDP endpoint: one socket, datagrams in and out, nothing MAVLink-specific."""

from __future__ import annotations

import errno
import select
import socket
from types import TracebackType

from mavwire.errors import WireError

Address = tuple[str, int]
MAX_DATAGRAM = 65507  # largest IPv4 UDP payload
# A send the network refused at once is a datagram lost, as on any radio: no route (a host's
# link down), a firewall's output rule (EPERM), no buffer. Counted, never raised.
_SEND_LOST = frozenset(
    {errno.ENETUNREACH, errno.EHOSTUNREACH, errno.ENETDOWN, errno.EHOSTDOWN, errno.EPERM,
     errno.ENOBUFS, errno.EADDRNOTAVAIL}
)  # fmt: skip


class EndpointError(WireError):
    """A UDP endpoint could not be opened or used."""


class UdpEndpoint:
    """A bound, non-blocking IPv4 UDP socket (default: 127.0.0.1, an OS-chosen port).

    Use as a context manager or call :meth:`close`. ``recv_all`` drains every queued
    datagram without blocking; ``wait`` blocks at most ``timeout_s`` for one to arrive.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, rcvbuf_bytes: int = 1 << 20):
        if not 0 <= port <= 65535:
            raise EndpointError(f"port={port} must be in 0..65535 (0 = any free port)")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            self._sock.bind((host, port))
        except OSError as e:
            self._sock.close()
            raise EndpointError(f"cannot bind UDP {host}:{port}: {e.strerror}") from e
        self._sock.setblocking(False)
        self.address: Address = self._sock.getsockname()[:2]
        self.send_errors = 0

    @property
    def port(self) -> int:
        """The bound port (the OS's choice when constructed with port 0)."""
        return self.address[1]

    def send(self, data: bytes, addr: Address) -> bool:
        """Send one datagram; False (and counted in ``send_errors``) if the OS refused it
        (buffer full, peer port closed, no route to the peer's network, a firewall): UDP is
        lossy and the caller tolerates it."""
        if len(data) > MAX_DATAGRAM:
            raise EndpointError(f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
        try:
            self._sock.sendto(data, addr)
            return True
        except (BlockingIOError, ConnectionRefusedError):
            self.send_errors += 1
            return False
        except OSError as e:
            if e.errno not in _SEND_LOST:
                raise
            self.send_errors += 1
            return False

    def recv_all(self, max_datagrams: int = 10_000) -> list[tuple[bytes, Address]]:
        """Every datagram queued now (at most ``max_datagrams``), without blocking."""
        out: list[tuple[bytes, Address]] = []
        while len(out) < max_datagrams:
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                break
            except ConnectionRefusedError:  # ICMP port unreachable from an earlier send
                continue
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                if e.errno in _SEND_LOST:  # an ICMP error of an earlier send: nothing to read
                    continue
                raise
            out.append((data, addr[:2]))
        return out

    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is readable or ``timeout_s`` passed; True if readable."""
        if timeout_s < 0:
            raise EndpointError(f"timeout_s={timeout_s} must be >= 0")
        readable, _, _ = select.select([self._sock], [], [], timeout_s)
        return bool(readable)

    def fileno(self) -> int:
        """The socket's file descriptor (for select/selectors across several endpoints)."""
        return self._sock.fileno()

    def close(self) -> None:
        """Close the socket (idempotent)."""
        self._sock.close()

    @property
    def closed(self) -> bool:
        return self._sock.fileno() == -1

    def __enter__(self) -> UdpEndpoint:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
