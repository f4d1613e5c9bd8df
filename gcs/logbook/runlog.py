"""`RunLog`: the one object both engines write a run's MCAP log through.

Layout (topics in `topics`): every datagram into and out of the fusion center is one raw message on
`/mavlink/<in|out>/<sysid>` (its frames concatenated, bit-exact, message encoding `mavlink2`; the
frames' message names are in their headers, see `frames`); decoded frames are JSON on
`/decoded/<dir>/<sysid>/<MSG>` for the message names in `decode` (all by default, `mavjson`), those
of one step in `decode_stride(Δt)`: a plotting aid at most `DECODED_RATE_HZ` of sim time (every
frame is in the raw topics); the estimate `x` (3, 4, N) and covariance diagonal one record per step
on `/fc/estimate` (float64, exact); the desired trajectory on `/fc/desired`; the truth of the whole
swarm per step on `/truth/swarm` and its safety metrics on `/safety/step`; link counters on
`/link/stats` and the datagrams the link refused on `/link/rejected`; the plan on `/plan` and in
the `mqs.plan` metadata; the result and safety summary on `/run/result` and `/safety` at close.

Cost: a datagram or a step's arrays are appended, as bytes, to one buffer (~1 µs and ~5 µs a call);
batches go to the writer, in this process (`offload=False`) or, through a sender thread, to a child
process (`offload=True`, `LogbookProcess`). The writer does the costly work: the SITL's frames are
decoded to JSON there, the safety metrics computed there, and mcap's writer (`mcap.writer.Writer`,
~35 messages a step at N = 8, ~80 in a step whose frames are decoded) runs there. The in-process
engine's frames are built from the step's arrays (`engine_frames`) and decoded from the same arrays
either there or, with `frame_here` (what `run_logged` does offloaded), in the caller's process, so
that the engine's core shares the work. Log time is sim time (step · Δt in ns), publish time the
wall time at the call.

The SITL fusion center hands its datagrams over with `link_observer(...)` as the
`mavwire.link.Link` observer; the in-process engine through `EngineLogObserver`.
"""

from __future__ import annotations

import base64
import math
import queue
import struct
import threading
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gcs.errors import LogError
from gcs.logbook import topics
from gcs.logbook.engine_frames import StepFramer
from gcs.logbook.mavjson import FrameJson
from gcs.logbook.offload import LogbookProcess
from gcs.logbook.runinfo import RUN_METADATA_NAME, SCENARIO_ATTACHMENT, RunInfo
from gcs.logbook.topics import Direction
from gcs.logbook.writer import Logbook

if TYPE_CHECKING:
    from gcs.foxglove.scene import FoxgloveScene

PLAN_METADATA = "mqs.plan"
DEFAULT_BATCH_RECORDS = 128
DEFAULT_BATCH_INTERVAL_S = 0.05
DEFAULT_CHUNK_SIZE = 256 * 1024
# The decoded JSON topics are for plots (Foxglove): a frame each is ~60 MCAP messages a step at
# N = 8, most of the log writer's CPU and of the file. They take every step at most this often
# in sim time (Hz); replay, inspect and the viewers read the raw frames, which are all there.
DECODED_RATE_HZ = 30.0
_DIR = {Direction.IN: 0, Direction.OUT: 1}
_DIRECTIONS = (Direction.IN, Direction.OUT)
# The hot records (datagrams, per-step arrays) are packed into one bytearray, so handing a
# batch to the child costs a memory copy, not a pickle of thousands of tuples.
_DATAGRAM = struct.Struct("<BBBQQI")  # op 1, direction (0 in, 1 out), sysid, t_sim, t_wall, len
_ARRAYS = struct.Struct("<BBIQQB")  # op 2, kind, step, t_sim, t_wall, number of arrays
_ARRAY = struct.Struct("<BB")  # name, ndim; then ndim uint16 dims, then float64 data
_F8 = np.dtype("<f8")
_KINDS = (
    (topics.ESTIMATE, "mqs.Estimate"),
    (topics.DESIRED, "mqs.Desired"),
    (topics.TRUTH_SWARM, "mqs.SwarmTruth"),
    (topics.SAFETY_STEP, "mqs.SafetyStep"),
)
_ESTIMATE, _DESIRED, _TRUTH, _SAFETY = range(4)  # JSON records as they come
_FRAMES_IN, _FRAMES_OUT, _SWARM = range(4, 7)  # framed, or evaluated, by the writer
_NAMES = (
    "x",
    "p_diag",
    "pos_m",
    "ref",
    "derivs",
    "rotor_speed_rad_s",
    "tracking_error_m",
    "min_separation_m",
    "max_rotor_speed_rad_s",
    "euler_rad",
    "z",
    "ids",
    "seq",
    "fb_pos_m",
    "fb_vel_m_s",
)  # fmt: skip (append only)
_NAME_ID = {n: i for i, n in enumerate(_NAMES)}


def _pack_arrays(
    buf: bytearray, kind: int, step: int, t_sim: int, t_wall: int, named: Mapping[str, Any]
) -> None:
    """Append one per-step record of float64 arrays (snapshotted as bytes: cheap, exact)."""
    rec = bytearray(_ARRAYS.pack(2, kind, step, t_sim, t_wall, len(named)))
    for name, value in named.items():
        a = value if type(value) is np.ndarray and value.dtype == _F8 else np.asarray(value, _F8)
        shape = a.shape
        rec += _ARRAY.pack(_NAME_ID[name], len(shape))
        rec += struct.pack(f"<{len(shape)}H", *shape)
        rec += a.tobytes()  # C order, whatever the strides
    buf += rec  # whole records only, even if an array above could not be packed


def _write_packed(lb: Logbook, blob: bytes, decode: frozenset[str] | None) -> None:
    pos, n = 0, len(blob)
    while pos < n:
        op = blob[pos]
        if op == 1:
            _, d, sysid, t_sim, t_wall, length = _DATAGRAM.unpack_from(blob, pos)
            pos += _DATAGRAM.size
            _write_datagram(lb, _DIRECTIONS[d], sysid, blob[pos : pos + length], t_sim, t_wall,
                            decode)  # fmt: skip
            pos += length
        elif op == 2:
            _, kind, step, t_sim, t_wall, count = _ARRAYS.unpack_from(blob, pos)
            pos += _ARRAYS.size
            obj: dict[str, Any] = {"step": step, "t_s": t_sim * 1e-9}
            for _ in range(count):
                name, ndim = _ARRAY.unpack_from(blob, pos)
                pos += _ARRAY.size
                shape = struct.unpack_from(f"<{ndim}H", blob, pos)
                pos += 2 * ndim
                size = 8 * math.prod(shape)
                obj[_NAMES[name]] = np.frombuffer(blob, "<f8", size // 8, pos).reshape(shape)
                pos += size
            if kind == _SWARM:
                _write_swarm_step(lb, obj, t_sim, t_wall)
                continue
            if kind >= _FRAMES_IN:
                _write_engine_frames(lb, kind, obj, t_sim, t_wall, decode)
                continue
            topic, schema = _KINDS[kind]
            lb.json(topic, schema, obj, t_sim, t_wall)
            if (
                kind == _ESTIMATE
                and lb.foxglove_log is not None
                and decode_due(lb.decode_cadence, t_sim)
            ):
                lb.foxglove_log.estimate(step, t_sim, t_wall, obj["x"], obj["p_diag"])
        else:  # pragma: no cover - written only by RunLog
            raise LogError(f"run-log record buffer is corrupt at byte {pos} (op {op})")


def _write_swarm_step(lb: Logbook, obj: dict, t_sim: int, t_wall: int) -> None:
    """A step's truth record and the safety metrics that follow from it (`RunLog.swarm_step`),
    computed here, in the writer: ‖r_i − r_i,d‖, the smallest pairwise distance (lost
    vehicles, NaN rows, left out), each agent's fastest rotor."""
    derivs, desired, rotor = obj["derivs"], obj.pop("pos_m"), obj["rotor_speed_rad_s"]
    lb.json(topics.TRUTH_SWARM, "mqs.SwarmTruth", obj, t_sim, t_wall)
    pos = derivs[:, 0, :]
    safety = {
        "step": obj["step"],
        "t_s": obj["t_s"],
        "tracking_error_m": np.linalg.norm(pos - desired, axis=1),
        "min_separation_m": np.asarray([min_separation_m(pos)], dtype=float),
        "max_rotor_speed_rad_s": rotor.max(axis=1),
    }
    lb.json(topics.SAFETY_STEP, "mqs.SafetyStep", safety, t_sim, t_wall)
    if lb.foxglove_log is not None and decode_due(lb.decode_cadence, t_sim):
        sep = float(safety["min_separation_m"][0])
        euler = obj.get("euler_rad")
        lb.foxglove_log.swarm(obj["step"], t_sim, t_wall, pos, desired, rotor, euler, sep)


def _write_engine_frames(lb: Logbook, kind: int, obj: dict, t_sim: int, t_wall: int,
                         decode: frozenset[str] | None) -> None:  # fmt: skip
    """An in-process engine step's datagrams, framed here from its arrays (`StepFramer`), and
    their frames decoded from the same arrays (the JSON `FrameJson.datagram` would give)."""
    framer = lb.engine_framer
    if framer is None:  # pragma: no cover - RunLog sends the spec first
        raise LogError("engine frames before the engine's framing spec")
    fj = _decoder(decode) if decode_due(lb.decode_cadence, t_sim) else None
    t_us, step = t_sim // 1000, obj["step"]
    if kind == _FRAMES_IN:
        ids = obj["ids"].astype(int).tolist()
        seqs = obj["seq"].astype(int).tolist()
        dgrams = framer.inbound(t_us, step, obj["z"], ids, seqs, fj)
        direction = Direction.IN
    else:
        seq = int(obj["seq"][0])
        dgrams = framer.outbound(t_us, step, obj["ref"], obj["fb_pos_m"], obj["fb_vel_m_s"],
                                 obj["p_diag"], seq, fj)  # fmt: skip
        direction = Direction.OUT
    schema = None if fj is None else fj.schema
    for sysid, data, decoded in dgrams:
        lb.datagram(direction, sysid, data, t_sim, t_wall, _kept(decoded, decode), schema)


def _write_datagram(lb: Logbook, direction: Direction, sysid: int, data: bytes, t_sim: int,
                    t_wall: int, decode: frozenset[str] | None) -> None:  # fmt: skip
    fj = _decoder(decode) if decode_due(lb.decode_cadence, t_sim) else None
    decoded = [] if fj is None else _kept(fj.datagram(data), decode)
    lb.datagram(direction, sysid, data, t_sim, t_wall, decoded,
                None if _FRAME_JSON is None else _FRAME_JSON.schema)  # fmt: skip


_FRAME_JSON: FrameJson | None = None


def _frame_json() -> FrameJson:
    """This process's `FrameJson` (made once)."""
    global _FRAME_JSON
    if _FRAME_JSON is None:
        _FRAME_JSON = FrameJson()
    return _FRAME_JSON


def decode_stride(dt_s: float) -> int:
    """Every how many steps the decoded topics take one: the fewest that keep them at most
    `DECODED_RATE_HZ` of sim time (Δt = 10 ms: every 4th step, 25 Hz)."""
    return max(1, math.ceil(1.0 / (dt_s * DECODED_RATE_HZ) - 1e-9))


def decode_due(cadence: tuple[int, int] | None, t_sim_ns: int) -> bool:
    """Whether the frames of sim time `t_sim_ns` are decoded: `cadence` (Δt ns, stride) from
    `RunLog.start`, None (no start: a hand-built log) every frame."""
    if cadence is None:
        return True
    dt_ns, every = cadence
    return (t_sim_ns // dt_ns) % every == 0


def _decoder(decode: frozenset[str] | None) -> FrameJson | None:
    """The `FrameJson` that decodes frames, None when no frame is decoded."""
    return _frame_json() if decode is None or decode else None


def _kept(decoded: list[tuple[str, bytes]], decode: frozenset[str] | None) -> list:
    """The decoded frames whose message names are in `decode` (None: all)."""
    if decode is None or not decoded:
        return decoded
    return [d for d in decoded if d[0] in decode]


def write_records(lb: Logbook, batch: list[tuple], decode: frozenset[str] | None) -> None:
    """Write a batch of `RunLog` records to `lb` (in the caller's process or the child's).

    `decode`: the message names whose frames also go to the decoded JSON topics (None: all).
    """
    for rec in batch:
        op = rec[0]
        if op == "B":
            _write_packed(lb, rec[1], decode)
        elif op == "j":
            _, topic, schema_name, obj, t_sim, t_wall = rec
            lb.json(topic, schema_name, obj, t_sim, t_wall)
        elif op == "D":  # an engine step's datagrams, framed by the caller (`frame_here`)
            _, d, t_sim, t_wall, dgrams = rec
            schema = _frame_json().schema
            for sysid, data, decoded in dgrams:
                lb.datagram(_DIRECTIONS[d], sysid, data, t_sim, t_wall, decoded, schema)
        elif op == "d":  # the same, with their frames decoded here, from their bytes
            _, d, t_sim, t_wall, dgrams = rec
            for sysid, data, _none in dgrams:
                _write_datagram(lb, _DIRECTIONS[d], sysid, data, t_sim, t_wall, decode)
        elif op == "e":
            lb.engine_framer = StepFramer(**rec[1])
        elif op == "f":  # the Foxglove scene (`RunLog.scene`): static messages now, steps after
            # imported here: `gcs.foxglove.scene` itself imports this package (its topics)
            from gcs.logbook.foxglove import FoxgloveLog

            lb.foxglove_log = FoxgloveLog(lb, rec[1], rec[2])
        elif op == "r":  # the decoded topics' cadence (`RunLog.start`)
            lb.decode_cadence = (rec[1], rec[2])
        elif op == "m":
            lb.metadata(rec[1], rec[2])
        elif op == "t":
            lb.attachment(rec[1], rec[2], rec[3], rec[4])
        else:  # pragma: no cover - records are made only by RunLog
            raise LogError(f"unknown run-log record {op!r}")


def min_separation_m(pos_m: np.ndarray) -> float:
    """Smallest distance between two of the agents at positions pos_m (N, 3), m; rows that are
    not finite (a lost vehicle) are left out (inf if fewer than two agents remain)."""
    pos_m = np.asarray(pos_m)
    pos_m = pos_m[np.isfinite(pos_m).all(axis=1)]
    if len(pos_m) < 2:
        return float("inf")
    diff = pos_m[:, None, :] - pos_m[None, :, :]
    dist = np.sqrt((diff**2).sum(axis=2))
    np.fill_diagonal(dist, np.inf)
    return float(dist.min())


def frame_sysid(data: bytes) -> int:
    """Sender system id of a datagram's first frame (MAVLink 2 or 1), 0 if there is none."""
    if len(data) >= 6 and data[0] == 0xFD:
        return data[5]
    if len(data) >= 4 and data[0] == 0xFE:
        return data[3]
    return 0


class RunLog:
    """One run's log. Use as a context manager, or call `close(result)`.

    `path` must not exist. `offload=True` writes in a child process (the caller then pays only
    for queueing); `decode` limits the decoded JSON topics to these message names (None: all;
    empty: none). `wall_clock_ns` stamps publish times (injected for tests). `max_pending`
    (offload only): batches that may wait for the child before a flush blocks the caller (None:
    no bound, so a real-time caller never waits; the in-process engine, faster than its
    writer, sets one so that its backlog stays small). `frame_here`: the directions whose
    in-process engine datagrams (`engine_frames_in`/`_out`) are framed and decoded in the
    caller's process instead of the writer's (offloaded, the caller's core does part of the
    writer's work); `decode_here`: of those, the directions whose frames are decoded to JSON
    here too (None: all of them; the others are decoded by the writer from their bytes, as
    the SITL's are). Other keyword arguments go to `Logbook` (chunk_size, flush_interval_s,
    compression, fsync).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        offload: bool = False,
        decode: Collection[str] | None = None,
        wall_clock_ns: Callable[[], int] = time.time_ns,
        batch_records: int = DEFAULT_BATCH_RECORDS,
        batch_interval_s: float = DEFAULT_BATCH_INTERVAL_S,
        max_pending: int | None = None,
        frame_here: Collection[Direction] = (),
        decode_here: Collection[Direction] | None = None,
        **logbook_kwargs: Any,
    ) -> None:
        if max_pending is not None and (not isinstance(max_pending, int) or max_pending < 1):
            raise LogError(f"max_pending {max_pending!r} must be None or an integer >= 1")
        if not isinstance(batch_records, int) or batch_records < 1:
            raise LogError(f"batch_records {batch_records!r} must be an integer >= 1")
        if not batch_interval_s > 0:
            raise LogError(f"batch_interval_s {batch_interval_s!r} must be > 0 seconds")
        self.path = Path(path)
        self._decode = None if decode is None else frozenset(decode)
        self._cadence: tuple[int, int] | None = None  # the decoded topics' (Δt ns, stride)
        # Bigger chunks than the Logbook's 16 KiB: the writer still closes the open chunk every
        # flush interval (1 s), so a crash loses no more, and a 640 s log has ~1k chunks, not
        # ~25k, whose index the reader must parse before the first message.
        logbook_kwargs.setdefault("chunk_size", DEFAULT_CHUNK_SIZE)
        self._sink: Logbook | LogbookProcess
        self._queue: queue.Queue | None = None
        self._sender: threading.Thread | None = None
        self._sender_error: BaseException | None = None
        if offload:
            self._sink = LogbookProcess(self.path, record_writer=write_records, **logbook_kwargs)
            # a thread hands the batches to the child: a pipe write that waits for the child
            # to drain it (it releases the GIL) never holds up the fusion center's loop
            self._queue = queue.Queue(max_pending or 0)
            self._sender = threading.Thread(
                target=self._send_loop, name=f"runlog-send:{self.path.name}", daemon=True
            )
            self._sender.start()
        else:
            # the writer keeps its own clock for flushing: records carry their wall times
            self._sink = Logbook(self.path, **logbook_kwargs)
        self._clock = wall_clock_ns
        self._batch: list[tuple] = []
        self._buf = bytearray()
        self._n = 0  # records queued (packed and tuples)
        self._batch_max = batch_records
        self._interval_ns = int(batch_interval_s * 1e9)
        self._last_ns = time.monotonic_ns()
        self._closed = False
        self._dt_ns = 0
        self._peer_sysid: dict[Any, int] = {}
        self._frame_here = frozenset(Direction(d) for d in frame_here)
        self._decode_here = (
            self._frame_here
            if decode_here is None
            else frozenset(Direction(d) for d in decode_here) & self._frame_here
        )
        self._framer: StepFramer | None = None

    # -- lifecycle ----------------------------------------------------------------------

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is None:
            self.close()
        else:
            self.close(status="aborted", error=f"{exc_type.__name__}: {exc}")

    @property
    def closed(self) -> bool:
        return self._closed

    def start(
        self,
        info: RunInfo,
        *,
        dt_s: float,
        total_time_s: float,
        settle_s: float,
        n_steps: int,
        waypoints_m: np.ndarray | None = None,
        noise_free: bool = False,
        extra: Mapping[str, str] | None = None,
    ) -> None:
        """Run metadata (scenario text, seed, versions, argv, key fingerprint) and the plan.

        Floats are written as `repr`, which parses back to the same double: replay rebuilds
        the trajectory from them bit for bit.
        """
        self._check_open()
        if not dt_s > 0:
            raise LogError(f"dt_s {dt_s!r} must be > 0 seconds")
        self._dt_ns = int(round(dt_s * 1e9))
        self._cadence = (self._dt_ns, decode_stride(dt_s))
        self._push(("r", *self._cadence))
        plan = {
            "dt_s": repr(float(dt_s)),
            "total_time_s": repr(float(total_time_s)),
            "settle_s": repr(float(settle_s)),
            "n_steps": str(int(n_steps)),
            "noise_free": str(bool(noise_free)).lower(),
            **dict(extra or {}),
        }
        self._push(("m", RUN_METADATA_NAME, info.as_metadata()))
        self._push(("t", SCENARIO_ATTACHMENT, "application/toml", info.scenario_text.encode(), 0))
        self._push(("m", PLAN_METADATA, plan))
        obj: dict[str, Any] = {
            "total_time_s": float(total_time_s),
            "settle_s": float(settle_s),
            "dt_s": float(dt_s),
            "n_steps": int(n_steps),
        }
        if waypoints_m is not None:
            obj["waypoints_m"] = np.asarray(waypoints_m, dtype=float).tolist()
        self._push(("j", topics.PLAN, "mqs.Plan", obj, 0, self._clock()))
        self.flush()

    def scene(self, scene: FoxgloveScene) -> None:
        """The run's static scene for Foxglove (`gcs.foxglove.scene.foxglove_scene`): from
        here on the writer draws the swarm, the estimates, the desired formation and the frames
        at the decoded cadence (`logbook.foxglove`); obstacles and the plan once, now."""
        self._check_open()
        self._push(("f", scene, self._clock()))

    def close(self, result: Any = None, status: str = "complete", error: str = "") -> None:
        """Write the result (a `RunResult` or its dict) and safety summary; close the file."""
        if self._closed:
            return
        try:
            if result is not None:
                d = result.to_dict() if hasattr(result, "to_dict") else dict(result)
                t_end = max(int(d.get("steps_run", 1)) - 1, 0) * self._dt_ns
                now = self._clock()
                self._push(("j", topics.RUN_RESULT, "mqs.RunResult", d, t_end, now))
                safety = {"safety": d.get("safety"), "first_violation": d.get("first_violation"),
                          "feasible": d.get("feasible")}  # fmt: skip
                self._push(("j", topics.SAFETY, "mqs.Safety", safety, t_end, now))
            self.flush()
        finally:
            self._closed = True
            if self._sender is not None:
                assert self._queue is not None
                self._queue.put(None)
                self._sender.join()
            self._sink.close(status, error)
        if self._sender_error is not None:
            raise LogError(f"run log {self.path}: {self._sender_error}") from self._sender_error

    # -- what both engines write ----------------------------------------------------------

    def datagram(
        self,
        direction: Direction,
        sysid: int,
        data: bytes,
        t_sim_ns: int,
        t_wall_ns: int | None = None,
    ) -> None:
        """One datagram in or out of the fusion center; `sysid` is the vehicle at the other end.

        `data` must not be mutated afterwards (bytes are immutable; a bytearray is copied)."""
        d = _DIR.get(direction)
        if (
            d is None
            or type(data) is not bytes
            or type(sysid) is not int
            or type(t_sim_ns) is not int
            or not 0 <= sysid <= 255
            or t_sim_ns < 0
            or self._closed
        ):
            data = self._checked_datagram(direction, sysid, data, t_sim_ns)
            d = _DIR[direction]
        buf = self._buf
        buf += _DATAGRAM.pack(1, d, sysid, t_sim_ns, self._clock() if t_wall_ns is None else
                              t_wall_ns, len(data))  # fmt: skip
        buf += data
        self._n += 1
        if self._n >= self._batch_max:
            self.flush()

    def _checked_datagram(self, direction: Any, sysid: Any, data: Any, t_sim_ns: Any) -> bytes:
        """The slow path of `datagram`: a clear error for bad input, bytes for bytes-likes."""
        if direction not in _DIR:
            raise LogError(f"datagram direction {direction!r} is not a Direction (IN or OUT)")
        if type(sysid) is not int or not 0 <= sysid <= 255:
            raise LogError(f"datagram sysid {sysid!r} is not a MAVLink system id 0..255")
        if type(t_sim_ns) is not int or t_sim_ns < 0:
            raise LogError(f"datagram t_sim_ns {t_sim_ns!r} must be an integer >= 0 ns")
        self._check_open()
        if isinstance(data, bytearray | memoryview):
            return bytes(data)
        if type(data) is not bytes:
            raise LogError(f"datagram data must be bytes, got {type(data).__name__}")
        return data

    def engine_spec(self, spec: Mapping[str, Any]) -> None:
        """How the in-process engine's steps are framed (`StepFramer.spec()`), before them."""
        self._push(("e", dict(spec)))
        if self._frame_here:
            self._framer = StepFramer(**spec)

    def engine_frames_in(
        self, step: int, t_sim_ns: int, allz: np.ndarray, ids: Any, seqs: Any
    ) -> None:
        """The step's datagrams from the vehicles `ids`, as arrays (`StepFramer.inbound`): the
        writer frames them (or this process, with `frame_here`). One record a step instead of
        one a vehicle."""
        if self._framer is not None and Direction.IN in self._frame_here:
            fj = None
            if Direction.IN in self._decode_here and decode_due(self._cadence, t_sim_ns):
                fj = _decoder(self._decode)
            ids, seqs = [int(i) for i in ids], [int(q) for q in seqs]
            dgrams = self._framer.inbound(t_sim_ns // 1000, step, allz, ids, seqs, fj)
            self._built(Direction.IN, t_sim_ns, dgrams)
            return
        named = {"z": allz, "ids": ids, "seq": seqs}
        self._arrays(_FRAMES_IN, step, t_sim_ns, named)

    def engine_frames_out(
        self,
        step: int,
        t_sim_ns: int,
        ref: np.ndarray,
        pos_m: np.ndarray,
        vel_m_s: np.ndarray,
        p_diag: np.ndarray,
        seq: int,
    ) -> None:
        """The step's datagrams to every vehicle, as arrays (`StepFramer.outbound`)."""
        if self._framer is not None and Direction.OUT in self._frame_here:
            fj = None
            if Direction.OUT in self._decode_here and decode_due(self._cadence, t_sim_ns):
                fj = _decoder(self._decode)
            dgrams = self._framer.outbound(t_sim_ns // 1000, step, ref, pos_m, vel_m_s, p_diag,
                                           int(seq), fj)  # fmt: skip
            self._built(Direction.OUT, t_sim_ns, dgrams)
            return
        named = {"ref": ref, "fb_pos_m": pos_m, "fb_vel_m_s": vel_m_s, "p_diag": p_diag,
                 "seq": (seq,)}  # fmt: skip
        self._arrays(_FRAMES_OUT, step, t_sim_ns, named)

    def estimate(self, step: int, t_sim_ns: int, x: np.ndarray, p_diag: np.ndarray) -> None:
        """The filter's posterior `x` (3, 4, N) and covariance diagonal (3, 4, N) of a step."""
        self._arrays(_ESTIMATE, step, t_sim_ns, {"x": x, "p_diag": p_diag})
        if time.monotonic_ns() - self._last_ns >= self._interval_ns:
            self.flush()

    def desired(self, step: int, t_sim_ns: int, pos_m: np.ndarray, ref: np.ndarray) -> None:
        """The planned desired positions (N, 3) and the setpoints sent (N, 5, 3), ENU."""
        self._arrays(_DESIRED, step, t_sim_ns, {"pos_m": pos_m, "ref": ref})

    def truth(
        self,
        step: int,
        t_sim_ns: int,
        derivs: np.ndarray,
        rotor_speed_rad_s: np.ndarray | None = None,
        euler_rad: np.ndarray | None = None,
    ) -> None:
        """Ground truth of every vehicle (N, 4, 3) position … jerk ENU, rotor speeds (N, 4) and
        Euler angles φ, θ, ψ (N, 3), rad."""
        named = {"derivs": derivs}
        if rotor_speed_rad_s is not None:
            named["rotor_speed_rad_s"] = rotor_speed_rad_s
        if euler_rad is not None:
            named["euler_rad"] = euler_rad
        self._arrays(_TRUTH, step, t_sim_ns, named)

    def safety_step(
        self,
        step: int,
        t_sim_ns: int,
        tracking_error_m: np.ndarray,
        min_separation_m: float,
        max_rotor_speed_rad_s: np.ndarray,
    ) -> None:
        """One step's safety metrics: ‖r_i − r_i,d‖ per agent (N,), the smallest pairwise
        distance (m), each agent's fastest rotor (N,) (rad/s). Evaluation only, like truth."""
        named = {
            "tracking_error_m": tracking_error_m,
            "min_separation_m": np.asarray([min_separation_m], dtype=float),
            "max_rotor_speed_rad_s": max_rotor_speed_rad_s,
        }
        self._arrays(_SAFETY, step, t_sim_ns, named)

    def swarm_step(
        self,
        step: int,
        t_sim_ns: int,
        derivs: np.ndarray,
        desired_m: np.ndarray,
        rotor_speed_rad_s: np.ndarray,
        euler_rad: np.ndarray | None = None,
    ) -> None:
        """A step's truth (`truth`) and the safety metrics that follow from it (`safety_step`):
        ‖r_i − r_i,d‖ against the planned desired positions (N, 3), the smallest pairwise
        distance, each agent's fastest rotor. Both engines log a step's evaluation through it;
        the arrays go to the writer as one record and the metrics are computed there (off the
        fusion center's step when the log is offloaded)."""
        named = {"derivs": derivs, "rotor_speed_rad_s": rotor_speed_rad_s}
        if euler_rad is not None:
            named["euler_rad"] = euler_rad
        named["pos_m"] = desired_m
        self._arrays(_SWARM, step, t_sim_ns, named)

    def link_stats(self, t_sim_ns: int, stats: Mapping[int, Any]) -> None:
        """Per-vehicle link counters (e.g. `mavwire.link.PeerStats`) by sysid; the last record
        is what `inspect` reports (signing rejections, bad CRCs, ...)."""
        obj = {}
        for sysid, st in stats.items():
            obj[str(int(sysid))] = asdict(st) if is_dataclass(st) else dict(st)
        self._push(("j", topics.LINK_STATS, "mqs.LinkStats", obj, int(t_sim_ns), self._clock()))

    def link_observer(self, sim_time_ns: Callable[[], int]) -> Callable[[str, bytes, Any], None]:
        """An observer for `mavwire.link.Link(observer=...)`: logs each datagram at the sim time
        `sim_time_ns()` returns; the vehicle's sysid comes from inbound frame headers and is
        remembered by address for outbound datagrams."""

        def observe(direction: str, data: bytes, peer: Any) -> None:
            if direction == "in":
                sysid = frame_sysid(data)
                if sysid:
                    self._peer_sysid[peer] = sysid
                self.datagram(Direction.IN, sysid, data, sim_time_ns())
            else:
                self.datagram(Direction.OUT, self._peer_sysid.get(peer, 0), data, sim_time_ns())

        return observe

    def rejection_observer(
        self, sim_time_ns: Callable[[], int]
    ) -> Callable[[bytes, Any, dict[str, int]], None]:
        """An ``on_reject`` for `mavwire.link.Link`: each datagram the link refused frames of
        goes to `topics.REJECTED` at the sim time `sim_time_ns()` returns, with its sender's
        address, the reasons (the link's counters it moved) and its bytes (base64), never under
        a vehicle's topics: a forged frame's claimed sender is not a vehicle's."""

        def observe(data: bytes, peer: Any, reasons: dict[str, int]) -> None:
            record = {
                "address": f"{peer[0]}:{peer[1]}",
                "reasons": dict(reasons),
                "bytes": len(data),
                "data_base64": base64.b64encode(data).decode("ascii"),
            }
            t = int(sim_time_ns())
            self._push(("j", topics.REJECTED, "mqs.Rejected", record, t, self._clock()))

        return observe

    def flush(self) -> None:
        """Hand the queued records to the writer now."""
        self._check_open()
        self._seal()
        if self._sender_error is not None:
            raise LogError(f"run log {self.path}: {self._sender_error}") from self._sender_error
        if self._batch:
            batch, self._batch = self._batch, []
            self._n = 0
            if self._queue is not None:
                self._queue.put(batch)
            else:
                write_records(self._sink, batch, self._decode)
        self._last_ns = time.monotonic_ns()

    # -- internals ------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise LogError(f"run log {self.path} is closed; nothing more can be written")

    def _send_loop(self) -> None:
        assert self._queue is not None and isinstance(self._sink, LogbookProcess)
        while True:
            batch = self._queue.get()
            if batch is None:
                return
            if self._sender_error is not None:
                continue  # drain: the error is raised in the caller's thread
            try:
                self._sink.records(batch, self._decode, send=self._queue.empty())
            except BaseException as exc:  # reported at the caller's next flush or close
                self._sender_error = exc

    def _seal(self) -> None:
        if self._buf:
            self._batch.append(("B", bytes(self._buf)))
            self._buf = bytearray()

    def _arrays(self, kind: int, step: int, t_sim_ns: int, named: Mapping[str, Any]) -> None:
        if self._closed:
            self._check_open()
        try:
            _pack_arrays(self._buf, kind, int(step), int(t_sim_ns), self._clock(), named)
        except (struct.error, TypeError, ValueError) as exc:
            shapes = {k: np.shape(v) for k, v in named.items()}
            raise LogError(
                f"arrays {shapes} cannot be logged (at most 65535 per axis): {exc}"
            ) from exc
        self._n += 1
        if self._n >= self._batch_max:
            self.flush()

    def _built(self, direction: Direction, t_sim_ns: int, dgrams: list) -> None:
        """Queue a step's framed datagrams (`StepFramer`'s (sysid, data, decoded)) as one
        record: a list of bytes pickles at C speed, the child writes each as it is (and, for
        a direction not in `decode_here`, decodes its frames from their bytes)."""
        if direction not in self._decode_here:
            self._push(("d", _DIR[direction], int(t_sim_ns), self._clock(), dgrams))
            return
        if self._decode is not None:
            dgrams = [(sysid, data, _kept(dec, self._decode)) for sysid, data, dec in dgrams]
        self._push(("D", _DIR[direction], int(t_sim_ns), self._clock(), dgrams))

    def _push(self, rec: tuple) -> None:
        if self._closed:
            self._check_open()
        self._seal()  # keep the records in call order
        self._batch.append(rec)
        self._n += 1
        if self._n >= self._batch_max:
            self.flush()
