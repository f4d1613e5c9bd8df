"""`LogbookProcess`: the `Logbook` API, with the writing done in a child process.

Why: mcap's pure-Python writer costs ~4 µs per message and JSON ~4 µs per decoded frame, so
~30 frames and an estimate cost ~0.4 ms per step in-process, more than the fusion center's
step. Here the caller only timestamps and queues each call; batches are pickled and sent over
a pipe every `send_interval_s` (or `batch_max` calls), and the child encodes and writes.

Crash safety improves too: if the caller is killed (even with SIGKILL) the child sees the pipe
close, writes everything it received and closes the log with a valid summary (status
`aborted`); at most the last `send_interval_s` of calls is lost. If both die, the child's own
1 s chunk flushing and `recover` apply as for `Logbook`. Errors found by the child (a bad
payload) are raised as `LogError` at the caller's next send or at close.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import signal
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from gcs.errors import LogError
from gcs.logbook import topics
from gcs.logbook.mavdecode import FrameDecoder
from gcs.logbook.topics import Direction
from gcs.logbook.writer import Logbook, TypedRecords, _ns

_READY_TIMEOUT_S = 60.0
_DIRECTIONS = {d.value: d for d in Direction}  # sent as "in"/"out": cheaper to pickle
_CLOSE_TIMEOUT_S = 120.0


#: writes a batch of the caller's own records to a `Logbook` (`LogbookProcess.records`)
RecordWriter = Callable[[Logbook, list, Any], None]


def _serve(
    rx, tx, path: str, kwargs: dict[str, Any], dialect: str | None, write: RecordWriter | None
) -> None:
    """The child: apply batches of calls to a `Logbook` until told to close or the pipe ends."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    try:
        decoder = FrameDecoder(dialect) if dialect is not None else None
        lb = Logbook(path, **kwargs)
    except LogError as exc:
        tx.send(("error", str(exc)))
        return
    tx.send(("ready", ""))
    status, error = "complete", ""
    try:
        while True:
            try:
                batch = pickle.loads(rx.recv_bytes())
            except EOFError:
                status = "aborted"
                error = "the process writing this log vanished before closing it"
                break
            if batch[0] == "close":
                status, error = batch[1], batch[2]
                break
            for call in batch[1]:
                _apply(lb, call, decoder, write)
    except Exception as exc:  # a bad payload (LogError) or a bug: report it, keep the log valid
        status, error = "aborted", f"log writer failed: {exc}"
        tx.send(("error", error))
    finally:
        counts = lb.counts
        lb.close(status, error)
        try:
            tx.send(("closed", counts))
        except (BrokenPipeError, OSError):
            pass


def _apply(
    lb: Logbook, call: tuple, decoder: FrameDecoder | None, write: RecordWriter | None
) -> None:
    op = call[0]
    if op == "f":
        _, d, s, name, raw, fields, t_sim, t_wall = call
        d = _DIRECTIONS[d]
        if fields is None and decoder is not None:
            fields = decoder.fields(raw)
        lb.frame(d, s, name, raw, fields, t_sim, t_wall)
    elif op == "j":
        _, topic, schema_name, blob, t_sim, t_wall, schema = call
        lb.json(topic, schema_name, pickle.loads(blob), t_sim, t_wall, schema)
    elif op == "m":
        lb.metadata(call[1], call[2])
    elif op == "a":
        lb.attachment(call[1], call[2], call[3], call[4])
    elif op == "r":
        if write is None:
            raise LogError("records were sent to a log writer given no record_writer")
        write(lb, call[1], call[2])
    elif op == "flush":
        lb.flush()


class LogbookProcess(TypedRecords):
    """Same methods as `Logbook`; the file is written by a child process (spawned).

    `send_interval_s` bounds what a killed caller loses; `wall_clock_ns` stamps publish times
    at the call (not when the child writes). With `decode_dialect` (a pymavlink dialect module
    name), a frame logged with `fields=None` is decoded by the child, so the caller pays for
    neither the decoding nor the pickling of its fields. ``record_writer`` (a module-level
    function: it is pickled by name) writes the batches `records` sends, in the child; the
    caller's record format stays the caller's (`runlog.write_records`). Other keyword arguments
    go to the child's `Logbook` (chunk_size, flush_interval_s, compression, fsync,
    array_list_max).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        send_interval_s: float = 0.05,
        batch_max: int = 1024,
        wall_clock_ns: Callable[[], int] = time.time_ns,
        decode_dialect: str | None = None,
        record_writer: RecordWriter | None = None,
        **logbook_kwargs: Any,
    ) -> None:
        self.path = Path(path)
        if not send_interval_s > 0 or batch_max < 1:
            raise LogError(
                f"send_interval_s {send_interval_s!r} must be > 0 and batch_max {batch_max!r} >= 1"
            )
        ctx = mp.get_context("spawn")  # no fork: the caller may run threads (Rerun, sockets)
        rx, self._tx = ctx.Pipe(duplex=False)
        self._rx_status, tx_status = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_serve,
            args=(rx, tx_status, str(self.path), logbook_kwargs, decode_dialect, record_writer),
            name=f"logbook:{self.path.name}",
            daemon=False,  # it must outlive a dying parent long enough to close the file
        )
        self._proc.start()
        rx.close()
        tx_status.close()
        self._clock_ns = wall_clock_ns
        self._interval_ns = int(send_interval_s * 1e9)
        self._batch_max = batch_max
        self._calls: list[tuple] = []
        self._last_send_ns = time.monotonic_ns()
        self._seen: set[tuple[Direction, int, str]] = set()
        self._closed = False
        self.counts: dict[str, int] = {}
        if not self._rx_status.poll(_READY_TIMEOUT_S):
            self._kill()
            raise LogError(f"log writer for {self.path} did not start")
        kind, msg = self._rx_status.recv()
        if kind != "ready":
            self._proc.join(timeout=10)
            raise LogError(msg)

    def __enter__(self) -> LogbookProcess:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is None:
            self.close()
        else:
            self.close(status="aborted", error=f"{exc_type.__name__}: {exc}")

    @property
    def closed(self) -> bool:
        return self._closed

    def frame(
        self,
        direction: Direction,
        sysid: int,
        msg_name: str,
        raw: bytes,
        fields: Mapping[str, Any] | None,
        t_sim_ns: int,
        t_wall_ns: int | None = None,
    ) -> None:
        """As `Logbook.frame` (`fields=None`: decoded by the child if `decode_dialect` was given).

        `raw` and `fields` must not be mutated after the call.
        """
        self._check_open()
        key = (direction, sysid, msg_name)
        if key not in self._seen:
            topics.raw_topic(direction, sysid, msg_name)  # validates the key once, here
            self._seen.add(key)
        if not isinstance(raw, bytes):
            raise LogError(f"frame raw for {msg_name!r} must be bytes, got {type(raw)}")
        t_wall = self._clock_ns() if t_wall_ns is None else _ns(t_wall_ns, "t_wall_ns")
        self._calls.append(
            ("f", direction.value, sysid, msg_name, raw, fields, _ns(t_sim_ns, "t_sim_ns"), t_wall)
        )
        self._maybe_send()

    def json(
        self,
        topic: str,
        schema_name: str,
        obj: Any,
        t_sim_ns: int,
        t_wall_ns: int | None = None,
        schema: bytes | None = None,
    ) -> None:
        """As `Logbook.json`; `obj` is snapshotted (pickled) now, so arrays may be reused."""
        self._check_open()
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise LogError(f"topic {topic!r} must be a string starting with '/'")
        t_wall = self._clock_ns() if t_wall_ns is None else _ns(t_wall_ns, "t_wall_ns")
        try:
            blob = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            raise LogError(f"payload for {topic!r} cannot be logged: {exc}") from exc
        self._calls.append(
            ("j", topic, schema_name, blob, _ns(t_sim_ns, "t_sim_ns"), t_wall, schema)
        )
        self._maybe_send()

    def metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """As `Logbook.metadata`."""
        self._check_open()
        self._calls.append(("m", name, dict(data)))
        self._maybe_send()

    def attachment(self, name: str, media_type: str, data: bytes, t_sim_ns: int = 0) -> None:
        """As `Logbook.attachment`."""
        self._check_open()
        self._calls.append(("a", name, media_type, data, t_sim_ns))
        self._maybe_send()

    def records(
        self, batch: list[tuple], decode: frozenset[str] | None, send: bool = False
    ) -> None:
        """A batch of `RunLog` records, written by the child (`runlog.write_records`);
        `send=True` hands everything queued to the child now."""
        self._check_open()
        self._calls.append(("r", batch, decode))
        if send:
            self._send()
        else:
            self._maybe_send()

    def flush(self) -> None:
        """Send what is queued and have the child close its open chunk."""
        self._check_open()
        self._calls.append(("flush",))
        self._send()

    def close(self, status: str = "complete", error: str = "") -> None:
        """Send the rest, let the child write the summary, wait for it; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._proc.is_alive():
                self._send()
                self._tx.send_bytes(pickle.dumps(("close", status, error)))
        except (BrokenPipeError, OSError):
            pass
        finally:
            self._tx.close()
        child_error = ""
        deadline = time.monotonic() + _CLOSE_TIMEOUT_S
        while time.monotonic() < deadline:
            if not self._rx_status.poll(0.1):
                if not self._proc.is_alive():
                    break
                continue
            try:
                kind, payload = self._rx_status.recv()
            except EOFError:
                break
            if kind == "error":
                child_error = payload
            elif kind == "closed":
                self.counts = payload
                break
        self._proc.join(timeout=max(0.0, deadline - time.monotonic()))
        if self._proc.is_alive():
            self._kill()
            raise LogError(f"log writer for {self.path} did not finish within the timeout")
        self._rx_status.close()
        if child_error:
            raise LogError(child_error)

    # -- internals ------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise LogError(f"logbook {self.path} is closed; nothing more can be written")

    def _maybe_send(self) -> None:
        if len(self._calls) >= self._batch_max:
            self._send()
        elif time.monotonic_ns() - self._last_send_ns >= self._interval_ns:
            self._send()

    def _send(self) -> None:
        if self._rx_status.poll():
            kind, msg = self._rx_status.recv()
            if kind == "error":
                self._closed = True
                self._tx.close()
                self._proc.join(timeout=_CLOSE_TIMEOUT_S)
                raise LogError(msg)
        if self._calls:
            try:
                self._tx.send_bytes(pickle.dumps(("batch", self._calls), pickle.HIGHEST_PROTOCOL))
            except (BrokenPipeError, OSError) as exc:
                raise LogError(f"log writer for {self.path} is gone: {exc}") from exc
            self._calls = []
        self._last_send_ns = time.monotonic_ns()

    def _kill(self) -> None:
        self._proc.kill()
        self._proc.join(timeout=10)
