"""Injectable, seeded link faults: loss, latency, jitter, duplication and reordering on send.

:class:`FaultyEndpoint` wraps a :class:`~mavwire.endpoint.UdpEndpoint` and has its interface
(``send``, ``recv_all``, ``wait``, ``fileno``, ``close``, ``address``, ``port``), so a
:class:`~mavwire.link.Link` runs over it unchanged::

    ep = FaultyEndpoint(UdpEndpoint(host, port), FaultSpec(loss=0.2, seed=7))
    link = Link(ep, sysid, compid, key)

Faults apply to outgoing datagrams only (a link's receive side is its peer's send side). Each
datagram handed to ``send`` takes exactly five draws from the endpoint's own generator, in this
order: loss, duplication, reordering, the first copy's jitter, the second copy's jitter. So the
fate of the n-th datagram depends only on the seed and n, never on timing.

- **loss**: the datagram is dropped (``send`` still returns True: the OS took it, the network
  lost it).
- **latency, jitter**: each copy leaves ``latency_s + jitter_s · u`` later (u uniform in
  [0, 1)); copies are queued and released in due-time order.
- **duplicate**: a second copy is sent (with its own jitter).
- **reorder**: the datagram is held back until the next datagram to the same peer has been
  released, and goes right after it; if none comes within ``REORDER_MAX_HOLD_S`` it goes alone.

No thread: queued datagrams are released by the endpoint's own later ``send``, ``recv_all``
and ``wait`` calls (``wait`` wakes up at the next due time to release it, so a process waiting
for its peer's answer keeps its own delayed datagrams flowing), by ``release_due`` and
``flush``. A process that selects over several sockets uses :func:`wait_readable` (or bounds
its ``select`` by ``next_release_in_s``). ``close`` discards what is still queued (counted in
``FaultStats.discarded``).
"""

from __future__ import annotations

import heapq
import select
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from types import TracebackType

import numpy as np

from mavwire.endpoint import Address, EndpointError, UdpEndpoint
from mavwire.errors import WireError

# A reordered datagram waits at most this long (s) for a later one to the same peer.
REORDER_MAX_HOLD_S = 0.05
# Latency and jitter beyond this (s) are a configuration mistake, not a radio link.
MAX_DELAY_S = 60.0
_DRAWS_PER_DATAGRAM = 5
# Fault events an observer sees: (event, datagram, peer address).
FaultObserver = Callable[[str, bytes, Address], None]


class FaultSpecError(WireError):
    """A link-fault setting is out of range or unreadable; the message names the field."""


_PROBABILITIES = ("loss", "duplicate", "reorder")
_DELAYS = ("latency_s", "jitter_s")
# CLI / scenario spellings -> field names
_ALIASES = {
    "loss": "loss",
    "latency": "latency_s",
    "latency_s": "latency_s",
    "jitter": "jitter_s",
    "jitter_s": "jitter_s",
    "duplicate": "duplicate",
    "dup": "duplicate",
    "reorder": "reorder",
    "seed": "seed",
}


@dataclass(frozen=True)
class FaultSpec:
    """Faults of one link direction (the datagrams one endpoint sends).

    ``loss``, ``duplicate``, ``reorder``: probabilities per datagram in [0, 1] (loss < 1, or
    nothing would ever arrive). ``latency_s``: fixed delay (s); ``jitter_s``: extra delay
    uniform in [0, jitter_s) (s), both in [0, 60]. ``seed``: the generator's seed (int >= 0).
    """

    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in _PROBABILITIES + _DELAYS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
                raise FaultSpecError(f"link fault {name}={v!r} must be a number")
            v = float(v)
            object.__setattr__(self, name, v)
            if name in _PROBABILITIES and not 0.0 <= v <= 1.0:  # False for NaN too
                raise FaultSpecError(f"link fault {name}={v} must be a probability in [0, 1]")
            if name in _DELAYS and not 0.0 <= v <= MAX_DELAY_S:
                raise FaultSpecError(f"link fault {name}={v} s must be in [0, {MAX_DELAY_S:g}] s")
        if self.loss >= 1.0:
            raise FaultSpecError(f"link fault loss={self.loss} must be < 1 (nothing would arrive)")
        s = self.seed
        if isinstance(s, bool) or not isinstance(s, int | np.integer) or s < 0:
            raise FaultSpecError(f"link fault seed={s!r} must be an integer >= 0")
        object.__setattr__(self, "seed", int(s))

    @property
    def is_clean(self) -> bool:
        """True when no fault is enabled (the endpoint then only forwards)."""
        return not any(getattr(self, n) for n in _PROBABILITIES + _DELAYS)

    def derive(self, stream: int) -> FaultSpec:
        """The same faults with an independent seed for link number ``stream`` (e.g. one per
        vehicle from one command-line spec): ``SeedSequence(seed).spawn``'s ``stream``-th
        child, so links never share a random stream."""
        if isinstance(stream, bool) or not isinstance(stream, int) or stream < 0:
            raise FaultSpecError(f"link fault stream={stream!r} must be an integer >= 0")
        child = np.random.SeedSequence(self.seed).spawn(stream + 1)[stream]
        return replace(self, seed=int(child.generate_state(1, np.uint32)[0]))

    @classmethod
    def from_mapping(cls, values: Mapping[str, object], where: str = "link faults") -> FaultSpec:
        """From a table such as a scenario's ``[sitl.link_faults]`` (keys as in
        :func:`parse_fault_spec`); unknown keys are refused by name."""
        kwargs: dict[str, object] = {}
        for key, value in values.items():
            name = _ALIASES.get(str(key))
            if name is None:
                raise FaultSpecError(
                    f"{where}: unknown key {key!r}; valid: {', '.join(sorted(_ALIASES))}"
                )
            if name in kwargs:
                raise FaultSpecError(f"{where}: {name} is given twice")
            kwargs[name] = value
        try:
            return cls(**kwargs)  # type: ignore[arg-type]
        except FaultSpecError as e:
            raise FaultSpecError(f"{where}: {e}") from e

    def to_text(self) -> str:
        """The command-line form, ``parse_fault_spec(spec.to_text()) == spec``."""
        parts = [f"{n}={getattr(self, n)!r}" for n in _PROBABILITIES + _DELAYS]
        return ",".join(parts + [f"seed={self.seed}"]).replace("_s=", "=")


DOWNLINK_STREAM = 0  # the fusion center's sends; vehicle i's uplink is stream i (agent id)


@dataclass(frozen=True)
class LinkFaultPlan:
    """Which faults every link of a SITL run suffers, from one spec and per-vehicle overrides.

    ``base`` applies to every link: the fusion center's downlink (its sends to every vehicle,
    one endpoint) and each vehicle's uplink (its sends to the fusion center). ``uplinks`` maps
    an agent id to the spec of that vehicle's uplink instead (e.g. one bad radio). Each link
    draws from its own stream, ``spec.derive(stream)`` (0: downlink, i: agent i), so every
    process computes the same plan from the same scenario and command line, and links never
    share random numbers. The truth and evaluation channels carry no faults: they stand in for
    the followers' relative sensors and for the evaluation, not for radio links.
    """

    base: FaultSpec | None = None
    uplinks: tuple[tuple[int, FaultSpec], ...] = ()

    @property
    def active(self) -> bool:
        """True when some link has a fault enabled."""
        specs = [self.base, *(s for _, s in self.uplinks)]
        return any(s is not None and not s.is_clean for s in specs)

    def downlink(self) -> FaultSpec | None:
        """The fusion center's spec (None: a clean link)."""
        return _live(self.base, DOWNLINK_STREAM)

    def uplink(self, agent_id: int) -> FaultSpec | None:
        """Vehicle ``agent_id``'s spec (None: a clean link)."""
        return _live(dict(self.uplinks).get(agent_id, self.base), agent_id)

    def max_delay_s(self) -> float:
        """The longest delay any link adds to a datagram (latency + jitter), s."""
        specs = [self.base, *(s for _, s in self.uplinks)]
        return max((s.latency_s + s.jitter_s for s in specs if s is not None), default=0.0)

    def describe(self, agent_ids: Sequence[int]) -> dict[str, object]:
        """JSON-ready: each link's spec in ``--link-faults`` text (None: clean)."""
        down = self.downlink()
        return {
            "downlink": None if down is None else down.to_text(),
            "uplinks": {
                str(i): None if (u := self.uplink(i)) is None else u.to_text() for i in agent_ids
            },
        }


def _live(spec: FaultSpec | None, stream: int) -> FaultSpec | None:
    return None if spec is None or spec.is_clean else spec.derive(stream)


def parse_fault_spec(text: str) -> FaultSpec:
    """Parse ``--link-faults`` text: comma-separated ``key=value`` pairs, keys ``loss``,
    ``latency`` (s), ``jitter`` (s), ``duplicate`` (or ``dup``), ``reorder``, ``seed``;
    omitted keys are 0. Example: ``loss=0.2,latency=0.01,jitter=0.005,seed=3``."""
    values: dict[str, object] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        key, sep, raw = part.partition("=")
        key, raw = key.strip(), raw.strip()
        if not sep or not raw:
            raise FaultSpecError(
                f"--link-faults {text!r}: {part!r} is not key=value "
                "(e.g. loss=0.2,latency=0.01,jitter=0.005,duplicate=0.01,reorder=0.05,seed=3)"
            )
        field = _ALIASES.get(key)
        if key in values:
            raise FaultSpecError(f"--link-faults {text!r}: {field or key} is given twice")
        try:
            values[key] = int(raw) if field == "seed" else float(raw)
        except ValueError:
            kind = "an integer" if field == "seed" else "a number"
            raise FaultSpecError(f"--link-faults {key}={raw!r} must be {kind}") from None
    return FaultSpec.from_mapping(values, where=f"--link-faults {text!r}")


def link_faults_arg(text: str) -> FaultSpec:
    """argparse ``type=`` for ``--link-faults``: a usage error (exit 2) on bad text."""
    import argparse

    try:
        return parse_fault_spec(text)
    except FaultSpecError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


@dataclass
class FaultStats:
    """What a :class:`FaultyEndpoint` did. ``sent``: datagrams given to ``send``;
    ``delivered``: copies handed to the OS; ``dropped``, ``duplicated``, ``delayed`` (copies
    queued with a delay > 0), ``reordered`` (held for a later datagram), ``discarded`` (still
    queued at ``close``)."""

    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    duplicated: int = 0
    delayed: int = 0
    reordered: int = 0
    discarded: int = 0

    def copy(self) -> FaultStats:
        return FaultStats(**{f.name: getattr(self, f.name) for f in fields(self)})


class FaultyEndpoint:
    """A :class:`UdpEndpoint` whose outgoing datagrams suffer the faults of ``spec``.

    ``time_fn`` (monotonic seconds) is injectable for tests; ``observer`` (optional) sees each
    fault event as ``(event, datagram, peer)`` with event ``"dropped"``, ``"duplicated"``,
    ``"delayed"`` or ``"reordered"`` (for a log of what the transport did).
    """

    def __init__(
        self,
        inner: UdpEndpoint,
        spec: FaultSpec,
        *,
        time_fn: Callable[[], float] = time.monotonic,
        observer: FaultObserver | None = None,
    ) -> None:
        if not isinstance(spec, FaultSpec):
            raise FaultSpecError(f"spec must be a FaultSpec, got {type(spec).__name__}")
        self.inner = inner
        self.spec = spec
        self.address: Address = inner.address
        self._time = time_fn
        self._observer = observer
        self._rng = np.random.default_rng(spec.seed)
        # (due, copy seq, data, addr, datagram number)
        self._queue: list[tuple[float, int, bytes, Address, int]] = []
        self._seq = 0
        # addr -> (deadline, data, datagram number): held for a later datagram to addr
        self._held: dict[Address, tuple[float, bytes, int]] = {}
        self._stats = FaultStats()

    # --- the UdpEndpoint interface -------------------------------------------------------

    @property
    def port(self) -> int:
        return self.address[1]

    @property
    def send_errors(self) -> int:
        return self.inner.send_errors

    @property
    def closed(self) -> bool:
        return self.inner.closed

    def send(self, data: bytes, addr: Address) -> bool:
        """Apply the faults to one datagram; True unless the OS refused a copy sent now."""
        if len(data) > 65507:
            raise EndpointError(f"datagram of {len(data)} bytes exceeds 65507")
        now = self._time()
        ok = self._release(now)
        st = self._stats
        st.sent += 1
        u_loss, u_dup, u_reorder, j0, j1 = self._rng.random(_DRAWS_PER_DATAGRAM).tolist()
        sp = self.spec
        if u_loss < sp.loss:
            st.dropped += 1
            self._notify("dropped", data, addr)
            return ok
        jitters = [j0, j1] if u_dup < sp.duplicate else [j0]
        if len(jitters) == 2:
            st.duplicated += 1
            self._notify("duplicated", data, addr)
        hold = u_reorder < sp.reorder
        for j in jitters:
            due = now + sp.latency_s + sp.jitter_s * j
            if due > now:
                st.delayed += 1
                self._notify("delayed", data, addr)
            if hold and addr not in self._held:
                st.reordered += 1
                self._notify("reordered", data, addr)
                self._held[addr] = (max(due, now) + REORDER_MAX_HOLD_S, data, st.sent)
                continue
            self._push(due, data, addr, st.sent)
        return self._release(now) and ok

    def recv_all(self, max_datagrams: int = 10_000) -> list[tuple[bytes, Address]]:
        """Release what is due, then every datagram queued on the socket now."""
        self._release(self._time())
        return self.inner.recv_all(max_datagrams)

    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is readable or ``timeout_s`` passed, releasing delayed
        datagrams at their due times meanwhile; True if readable."""
        if not timeout_s >= 0:
            raise EndpointError(f"timeout_s={timeout_s} must be >= 0")
        end = self._time() + timeout_s
        while True:
            now = self._time()
            self._release(now)
            due = self._next_due()
            left = end - now
            step = left if due is None else min(left, max(0.0, due - now))
            readable, _, _ = select.select([self.inner.fileno()], [], [], max(0.0, step))
            if readable:
                return True
            if self._time() >= end:
                self._release(self._time())
                return False

    def fileno(self) -> int:
        return self.inner.fileno()

    def close(self) -> None:
        """Close the socket; datagrams still queued or held are discarded (counted)."""
        self._stats.discarded += len(self._queue) + len(self._held)
        self._queue.clear()
        self._held.clear()
        self.inner.close()

    def __enter__(self) -> FaultyEndpoint:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- fault bookkeeping ---------------------------------------------------------------

    def stats(self) -> FaultStats:
        """A copy of the fault counters."""
        return self._stats.copy()

    @property
    def pending(self) -> int:
        """Datagrams queued or held, not yet handed to the OS."""
        return len(self._queue) + len(self._held)

    def flush(self) -> bool:
        """Hand every queued and held datagram to the OS now, in due-time order (a held one
        after the queue); False if the OS refused one."""
        ok = True
        while self._queue:
            _, _, data, addr, _ = heapq.heappop(self._queue)
            ok = self._deliver(data, addr) and ok
        for addr, (_, data, _) in list(self._held.items()):
            del self._held[addr]
            ok = self._deliver(data, addr) and ok
        return ok

    def release_due(self) -> bool:
        """Hand the OS every queued datagram whose time has come (what ``send``, ``recv_all``
        and ``wait`` do first); False if the OS refused one."""
        return self._release(self._time())

    def next_release_in_s(self) -> float | None:
        """Seconds until the next queued or held datagram is due (0 if overdue), None if
        nothing waits: the longest a caller selecting on ``fileno`` may sleep."""
        due = self._next_due()
        return None if due is None else max(0.0, due - self._time())

    def _push(self, due: float, data: bytes, addr: Address, number: int) -> None:
        heapq.heappush(self._queue, (due, self._seq, data, addr, number))
        self._seq += 1

    def _next_due(self) -> float | None:
        times = [q[0] for q in self._queue[:1]] + [h[0] for h in self._held.values()]
        return min(times) if times else None

    def _release(self, now: float) -> bool:
        ok = True
        while self._queue and self._queue[0][0] <= now:
            _, _, data, addr, number = heapq.heappop(self._queue)
            ok = self._deliver(data, addr) and ok
            held = self._held.get(addr)
            if held is not None and number > held[2]:
                # the held one goes right after the later datagram it waited for
                del self._held[addr]
                ok = self._deliver(held[1], addr) and ok
        for addr, (deadline, data, _) in list(self._held.items()):
            if deadline <= now:
                del self._held[addr]
                ok = self._deliver(data, addr) and ok
        return ok

    def _deliver(self, data: bytes, addr: Address) -> bool:
        self._stats.delivered += 1
        return self.inner.send(data, addr)

    def _notify(self, event: str, data: bytes, addr: Address) -> None:
        if self._observer is not None:
            self._observer(event, data, addr)


def wait_readable(
    endpoints: Sequence[UdpEndpoint | FaultyEndpoint], timeout_s: float
) -> list[UdpEndpoint | FaultyEndpoint]:
    """``select`` over several endpoints (plain or faulty) for at most ``timeout_s``; the
    readable ones. Faulty endpoints' delayed datagrams keep leaving on time meanwhile (a bare
    ``select`` on their ``fileno`` would sleep through their due times)."""
    if not timeout_s >= 0:
        raise EndpointError(f"timeout_s={timeout_s} must be >= 0")
    slow = [e for e in endpoints if isinstance(e, FaultyEndpoint)]
    end = time.monotonic() + timeout_s
    while True:
        step = max(0.0, end - time.monotonic())
        for e in slow:
            e.release_due()
            due = e.next_release_in_s()
            if due is not None:
                step = min(step, due)
        readable, _, _ = select.select([e.fileno() for e in endpoints], [], [], step)
        if readable:
            return [e for e in endpoints if e.fileno() in readable]
        if time.monotonic() >= end:
            for e in slow:
                e.release_due()
            return []


def faulty(
    endpoint: UdpEndpoint, spec: FaultSpec | None, **kwargs: object
) -> UdpEndpoint | FaultyEndpoint:
    """``endpoint`` wrapped in a :class:`FaultyEndpoint` when ``spec`` has a fault enabled,
    else ``endpoint`` itself (no cost on clean runs). For ``Link(faulty(UdpEndpoint(...),
    spec), ...)``."""
    if spec is None or spec.is_clean:
        return endpoint
    return FaultyEndpoint(endpoint, spec, **kwargs)  # type: ignore[return-value,arg-type]
