"""Replay a run log through the fusion center's filter: bit-exact check, or what-if settings.

The log's scenario text, T and settle time rebuild the very `FusionCenter` of the run
(`parse_scenario`, `plan_path` + `plan_for_time`, `n_steps_for`). Each step's inbound datagrams
go through the same parser (pymavlink, the project's dialect) and decoder
(`mavwire.inbox.decode_inbound`) and into the filter as the SITL fusion center puts them: a
leader's measurement on its row, a follower's relative measurement on the row of its edge, only
for the step's time and the scenario's orders. The estimates are compared with the logged ones.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import struct
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimator.kalman import FilterSettings
from gcs.errors import LogError
from gcs.logbook import topics
from gcs.logbook.encoding import decode_array
from gcs.logbook.reader import LogReader, open_log
from gcs.logbook.runinfo import RUN_METADATA_NAME, SCENARIO_ATTACHMENT, RunInfo
from gcs.logbook.runlog import PLAN_METADATA, RunLog
from gcs.logbook.topics import Direction
from mavwire.domain import LeaderMeasurement, RelativeMeasurement
from mavwire.generated import mqs as mav
from mavwire.inbox import decode_inbound
from mavwire.link import Inbound

FILTER_KEYS = {f.name: f.type for f in dataclasses.fields(FilterSettings)}


class ReplayError(LogError):
    """A log cannot be replayed (missing metadata, bad --estimator setting)."""


@dataclass(frozen=True)
class ReplayStep:
    """What a replay observer sees of one step: time, the replayed and the logged estimate."""

    step: int
    t_s: float
    estimate: np.ndarray  # (3, 4, N)
    logged: np.ndarray | None  # (3, 4, N), None if the log has no estimate for this step


@dataclass(frozen=True)
class ReplayReport:
    """Outcome of a replay. `max_abs_diff` is the largest |replayed − logged| over every
    estimate entry and step (0.0 means bit for bit when `bit_exact`)."""

    log_path: str
    steps: int
    steps_compared: int
    max_abs_diff: float
    bit_exact: bool
    first_diff_step: int | None
    datagrams: int
    frames: int
    rejected_frames: int
    wall_time_s: float
    sim_time_s: float
    filter_settings: dict[str, Any] = field(default_factory=dict)
    out_path: str | None = None

    @property
    def speed_vs_real_time(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else float("inf")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["speed_vs_real_time"] = self.speed_vs_real_time
        return d


def parse_filter_settings(items: list[str] | Mapping[str, Any]) -> dict[str, Any]:
    """`KEY=VALUE` strings (or a mapping) → typed `FilterSettings` overrides; a `ReplayError`
    names an unknown key or a bad value and what is valid."""
    pairs = items.items() if isinstance(items, Mapping) else None
    if pairs is None:
        parsed = []
        for item in items:
            if "=" not in item:
                raise ReplayError(f"--estimator {item!r} is not KEY=VALUE (e.g. form=steady)")
            k, v = item.split("=", 1)
            parsed.append((k.strip(), v.strip()))
        pairs = parsed
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k not in FILTER_KEYS:
            raise ReplayError(
                f"--estimator key {k!r} is unknown; valid keys: {', '.join(sorted(FILTER_KEYS))}"
            )
        kind = FILTER_KEYS[k]
        if not isinstance(v, str):
            out[k] = v
        elif kind in (bool, "bool"):
            if v.lower() not in ("true", "false"):
                raise ReplayError(f"--estimator {k}={v!r} must be true or false")
            out[k] = v.lower() == "true"
        elif kind in (float, "float"):
            try:
                out[k] = float(v)
            except ValueError:
                raise ReplayError(f"--estimator {k}={v!r} must be a number") from None
        else:
            out[k] = v
    return out


@dataclass(frozen=True)
class LoggedRun:
    """What a log says about its run: scenario, plan times, step count."""

    scenario_text: str
    scenario_name: str
    seed: int
    dt_s: float
    total_time_s: float
    settle_s: float
    n_steps: int
    meta: dict[str, str]
    filter_overrides: dict[str, Any] = field(default_factory=dict)


def logged_run(log: LogReader) -> LoggedRun:
    """The run metadata and scenario of an open log (a `ReplayError` if they are missing)."""
    meta = log.metadata()
    run = meta.get(RUN_METADATA_NAME)
    plan = meta.get(PLAN_METADATA)
    scen = log.attachments().get(SCENARIO_ATTACHMENT)
    missing = [
        n
        for n, v in ((RUN_METADATA_NAME, run), (PLAN_METADATA, plan), (SCENARIO_ATTACHMENT, scen))
        if v is None
    ]
    if missing:
        raise ReplayError(
            f"log {log.path} cannot be replayed: it has no {', '.join(missing)} (a run log "
            "written by RunLog.start holds them)"
        )
    assert run is not None and plan is not None and scen is not None
    try:
        return LoggedRun(
            scenario_text=scen.decode("utf-8"),
            scenario_name=run.get("scenario_name", "replay"),
            seed=int(run.get("seed", "0")),
            dt_s=float(plan["dt_s"]),
            total_time_s=float(plan["total_time_s"]),
            settle_s=float(plan["settle_s"]),
            n_steps=int(plan["n_steps"]),
            meta=run,
            filter_overrides=json.loads(plan.get("filter_overrides", "{}")),
        )
    except (KeyError, ValueError, UnicodeDecodeError) as exc:
        raise ReplayError(f"log {log.path} has malformed run metadata: {exc}") from None


_MEASUREMENT_IDS = frozenset(
    (
        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mav.MAVLINK_MSG_ID_MQS_LEADER_HIGHER_ORDER,
        mav.MAVLINK_MSG_ID_MQS_RELATIVE_STATE,
    )
)


class _Parser:
    """pymavlink's decoder (CRC checked, the project's dialect), one frame at a time.

    A datagram that is a clean run of MAVLink 2 frames (what both engines send) is cut at its
    headers and only the measurement frames are decoded (the filter reads nothing else); any
    other datagram goes through pymavlink's robust byte parser, reset per datagram, as
    `mavwire.link.Link` runs it.
    """

    def __init__(self) -> None:
        self._mav = mav.MAVLink(None)
        self._mav.robust_parsing = True

    def inbound(
        self, data: bytes, addr: tuple[str, int], cuts: list | None
    ) -> tuple[list[Inbound], int]:
        """The measurement frames of a datagram (cut at `cuts`, or parsed byte by byte when
        it is not a clean run of frames) and how many frames it held."""
        if cuts is None:
            frames = self._robust(data, addr)
            return frames, len(frames)
        out = []
        decode = self._mav.decode
        for start, end, msgid in cuts:
            if msgid not in _MEASUREMENT_IDS:
                continue
            try:
                msg = decode(bytearray(data[start:end]))
            except (mav.MAVError, struct.error, ValueError, KeyError, IndexError):
                continue  # a frame the live parser would also have dropped (bad CRC)
            out.append(Inbound(msg, msg.get_srcSystem(), msg.get_srcComponent(), addr))
        return out, len(cuts)

    def _robust(self, data: bytes, addr: tuple[str, int]) -> list[Inbound]:
        m = self._mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mav.HEADER_LEN_V1 + 2
        m.have_prefix_error = False
        try:
            msgs = m.parse_buffer(data) or []
        except Exception:
            return []
        return [
            Inbound(msg, msg.get_srcSystem(), msg.get_srcComponent(), addr)
            for msg in msgs
            if not isinstance(msg, mav.MAVLink_bad_data | mav.MAVLink_unknown)
        ]


def _cut_frames(data: bytes) -> list[tuple[int, int, int]] | None:
    """(start, end, msgid) of each frame if `data` is exactly a run of MAVLink 2 frames."""
    out = []
    pos, n = 0, len(data)
    while pos < n:
        if data[pos] != 0xFD or pos + 12 > n:
            return None
        end = pos + 12 + data[pos + 1] + (13 if data[pos + 2] & 0x01 else 0)
        if end > n:
            return None
        out.append((pos, end, data[pos + 7] | (data[pos + 8] << 8) | (data[pos + 9] << 16)))
        pos = end
    return out


def _field_slices(cls: type) -> dict[str, slice]:
    """Where each field sits in the tuple the message's own unpacker returns (wire order)."""
    out, pos = {}, 0
    for name, n in zip(cls.ordered_fieldnames, cls.lengths, strict=True):
        out[name] = slice(pos, pos + n)
        pos += n
    return out


class _FastMeasurements:
    """The measurement frames of a cleanly framed datagram, straight into (y, mask).

    It decodes with each message's own pymavlink unpacker and CRC (crc_extra), and takes a
    frame only when it passes everything the codec and the SITL fusion center check (sender
    and neighbour ids, valid_orders equal to the measured orders, time of the step, the
    companion's time, finite values within the codec's limits); NED → ENU is the codec's
    exact permutation and negation. It returns False, touching nothing, for any datagram it
    cannot take whole, and the caller then runs the exact path (pymavlink parser,
    `decode_inbound`). A test holds both paths to identical estimates.
    """

    _LPN = mav.MAVLink_local_position_ned_message
    _HI = mav.MAVLink_mqs_leader_higher_order_message
    _REL = mav.MAVLink_mqs_relative_state_message

    def __init__(self, orders: tuple[int, ...], edge_row: dict[tuple[int, int], int]) -> None:
        from mavwire.codec import ABSURD_LIMIT

        self.orders = orders
        self.mask_bits = sum(1 << o for o in orders)
        self.limits = np.array([ABSURD_LIMIT[o] for o in orders])[None, :, None]
        self.edge_row = edge_row
        lpn, hi, rel = (_field_slices(c) for c in (self._LPN, self._HI, self._REL))
        # where each measured order's NED triple sits in the unpacked tuples
        lpn_o = {0: (lpn["x"].start, 3), 1: (lpn["vx"].start, 3)}
        hi_o = {2: hi["acc_ned"].start, 3: hi["jerk_ned"].start}
        self.lead_idx = [("a", *lpn_o[o]) if o in lpn_o else ("b", hi_o[o], 3) for o in orders]
        rel_o = {0: "pos_ned", 1: "vel_ned", 2: "acc_ned", 3: "jerk_ned"}
        self.rel_idx = [rel[rel_o[o]].start for o in orders]
        self.lpn_t, self.hi_t, self.hi_v = (
            lpn["time_boot_ms"].start, hi["time_usec"].start, hi["valid_orders"].start,
        )  # fmt: skip
        self.rel_t, self.rel_n, self.rel_v = (
            rel["time_usec"].start, rel["neighbour_sysid"].start, rel["valid_orders"].start,
        )  # fmt: skip
        self.cls = {c.id: c for c in (self._LPN, self._HI, self._REL)}
        self.extra = {c.id: bytes((c.crc_extra,)) for c in self.cls.values()}
        self.mcrf4xx = mav.mcrf4xx  # pymavlink's C CRC-16/MCRF4XX (what x25crc calls)

    def _payload(self, data: bytes, start: int, end: int, msgid: int) -> tuple | None:
        """The frame's unpacked payload if its CRC (with the message's crc_extra) holds."""
        cls = self.cls[msgid]
        crc_at = end - (13 if data[start + 2] & 0x01 else 0) - 2
        view = memoryview(data)
        crc = self.mcrf4xx(self.extra[msgid], self.mcrf4xx(view[start + 1 : crc_at], 0xFFFF))
        if crc != data[crc_at] | (data[crc_at + 1] << 8):
            return None
        payload = data[start + 10 : crc_at]
        size = cls.unpacker.size
        if len(payload) > size:
            return None
        return cls.unpacker.unpack(payload + bytes(size - len(payload)))

    def take(self, data, cuts, t_us: int, rows: list[int], values: list) -> bool:
        """Append the datagram's measurement rows and NED values; False (nothing appended)
        if any frame needs the exact path."""
        n_rows = len(rows)
        j, n = 0, len(cuts)
        lpn_id, hi_id, rel_id = self._LPN.id, self._HI.id, self._REL.id
        while j < n:
            start, end, msgid = cuts[j]
            src = data[start + 5]
            if msgid == lpn_id:
                ok = j + 1 < n and cuts[j + 1][2] == hi_id and 1 <= src <= 3
                if ok:
                    h_start, h_end, _ = cuts[j + 1]
                    ok = data[h_start + 5] == src and data[h_start + 6] == data[start + 6]
                a = self._payload(data, start, end, lpn_id) if ok else None
                b = self._payload(data, h_start, h_end, hi_id) if a is not None else None
                if b is None:
                    del rows[n_rows:], values[n_rows:]
                    return False
                t_hi = b[self.hi_t]
                if t_hi != t_us or t_hi // 1000 != a[self.lpn_t] or b[self.hi_v] != self.mask_bits:
                    del rows[n_rows:], values[n_rows:]
                    return False
                src_t = {"a": a, "b": b}
                rows.append(src - 1)
                values.append([src_t[w][i : i + k] for w, i, k in self.lead_idx])
                j += 2
                continue
            if msgid == rel_id:
                r = self._payload(data, start, end, msgid)
                row = None if r is None else self.edge_row.get((src - 1, r[self.rel_n] - 1))
                if row is None or r[self.rel_t] != t_us or r[self.rel_v] != self.mask_bits:
                    del rows[n_rows:], values[n_rows:]
                    return False
                rows.append(row)
                values.append([r[i : i + 3] for i in self.rel_idx])
            elif msgid == hi_id:  # a companion without its LOCAL_POSITION_NED: the exact path
                del rows[n_rows:], values[n_rows:]
                return False
            j += 1
        return True

    def put(self, rows: list[int], values: list, y: np.ndarray, mask: np.ndarray) -> bool:
        """Check and place a step's rows (all of them, or none: False)."""
        if not rows:
            return True
        ned = np.array(values)  # (k, n_orders, 3)
        if not (np.abs(ned) <= self.limits).all():  # False for NaN too
            return False
        enu = ned[:, :, [1, 0, 2]]
        enu[:, :, 2] = -enu[:, :, 2]
        # a later frame for the same row wins, as in the exact path
        for r, v in zip(rows, enu, strict=True):
            y[:, :, r] = v.T
            mask[r] = True
        return True


def replay(
    log_path: str | Path,
    *,
    filter_settings: Mapping[str, Any] | list[str] | None = None,
    out_path: str | Path | None = None,
    speed: float | None = None,
    on_step: Callable[[ReplayStep], None] | None = None,
    exact_parser: bool = False,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> ReplayReport:
    """Feed the log's inbound measurement datagrams through the parser and filter again.

    filter_settings: `FilterSettings` overrides (what-if); with them, or with `out_path`, a
      new log is written (the inbound datagrams again and the new estimates).
    speed: play back at `speed` × real time on `clock` (None: as fast as possible).
    on_step: called after every step (e.g. a Rerun view).
    exact_parser: decode every datagram with pymavlink's parser and `decode_inbound`; by
      default clean measurement frames take a fast path held to the same arrays (see
      `_FastMeasurements`), and everything else still takes this one.
    """
    from gcs.engine import n_steps_for
    from gcs.fusion import FusionCenter
    from gcs.planning.plan import plan_for_time, plan_path
    from gcs.scenario import parse_scenario

    if speed is not None and not (speed > 0 and np.isfinite(speed)):
        raise ReplayError(f"speed {speed!r} must be a finite number > 0 (× real time)")
    asked = parse_filter_settings(filter_settings or {})
    wall0 = time.perf_counter()
    with open_log(log_path) as log:
        run = logged_run(log)
        sc = parse_scenario(run.scenario_text, f"<scenario of {log.path}>")
        # a what-if log carries its overrides: replaying it reproduces its own estimates
        overrides = {**run.filter_overrides, **asked}
        if overrides:
            try:
                new_filter = dataclasses.replace(sc.filter, **overrides)
            except (TypeError, ValueError) as exc:
                raise ReplayError(f"--estimator settings {overrides}: {exc}") from None
            sc = dataclasses.replace(sc, filter=new_filter)
        traj = plan_for_time(plan_path(sc), sc, run.total_time_s).trajectory
        n_steps = n_steps_for(run.total_time_s, sc.dt_s, run.settle_s)
        fc = FusionCenter(sc, traj, n_steps)
        edge_row = {e: 3 + r for r, e in enumerate(sc.graph.edges)}
        orders = tuple(sc.measured_orders)
        dt_ns = int(round(sc.dt_s * 1e9))
        dt_us = dt_ns // 1000
        in_topics = [
            t
            for t in log.topics()
            if (key := topics.parse_datagram_topic(t)) and key[0] == Direction.IN
        ]
        est_topics = [topics.ESTIMATE] if topics.ESTIMATE in log.topics() else []
        writer: RunLog | None = None
        if asked or out_path is not None:
            writer = _new_log(log, run, sc, overrides, out_path)
        parser = _Parser()
        # without pymavlink's C CRC the fast path would not be fast: take the exact one
        fast = None if exact_parser or mav.mcrf4xx is None else _FastMeasurements(orders, edge_row)
        # file order: both engines write in sim-time order (checked below), and it is cheaper
        stream = log.raw_messages(in_topics + est_topics)
        tally = {"compared": 0, "datagrams": 0, "frames": 0, "rejected": 0}
        diffs: list[tuple[int, float, bool]] = []
        play0 = clock()

        def run_step(k: int, y: np.ndarray, mask: np.ndarray, ref: np.ndarray | None) -> None:
            out = fc.step(k, y, mask)
            if ref is not None:
                tally["compared"] += 1
                diff = float(np.max(np.abs(out.estimate - ref))) if ref.size else 0.0
                if diff != 0.0 or not np.array_equal(out.estimate, ref):
                    diffs.append((k, diff, False))
            if writer is not None:
                writer.estimate(k, k * dt_ns, out.estimate, out.p_diag)
            if on_step is not None:
                on_step(ReplayStep(k, k * sc.dt_s, out.estimate, ref))
            if speed is not None:
                wait = play0 + (k * sc.dt_s) / speed - clock()
                if wait > 0:
                    sleep(wait)

        k = 0
        try:
            for s, group in itertools.groupby(stream, key=lambda r: r[1] // dt_ns):
                if s >= n_steps:
                    break
                if s < k:
                    raise ReplayError(
                        f"log {log.path} is not in sim-time order (step {s} after step {k - 1})"
                    )
                while k < s:  # a step with nothing logged: the filter still steps (no rows)
                    run_step(k, *fc.empty_measurements(), None)
                    k += 1
                y, mask = fc.empty_measurements()
                ref = None
                t_us = s * dt_us
                rows: list[int] = []
                values: list = []
                datagrams: list[tuple[bytes, list | None, bool]] = []
                for topic, log_time, pub_time, data in group:
                    if topic == topics.ESTIMATE:
                        obj = json.loads(data)
                        if int(obj["step"]) == s:
                            ref = decode_array(obj["x"])
                        continue
                    if writer is not None:
                        sysid = int(topic.rsplit("/", 1)[1])
                        writer.datagram(Direction.IN, sysid, data, log_time, pub_time)
                    cuts = _cut_frames(data)
                    took = (
                        fast is not None
                        and cuts is not None
                        and fast.take(data, cuts, t_us, rows, values)
                    )
                    datagrams.append((data, cuts, took))
                tally["datagrams"] += len(datagrams)
                exact = [d for d in datagrams if not d[2]]
                if fast is None or (exact and len(exact) < len(datagrams)):
                    exact = datagrams  # mixed: all through the exact path, in arrival order
                elif not fast.put(rows, values, y, mask):
                    exact = datagrams  # a value beyond the codec's limits: let it judge
                if exact is datagrams:
                    y, mask = fc.empty_measurements()
                for _data, cuts, took in datagrams:
                    if cuts is not None and (took and exact is not datagrams):
                        tally["frames"] += len(cuts)
                for data, cuts, _took in exact:
                    inbound, n_frames = parser.inbound(data, ("log", 0), cuts)
                    tally["frames"] += n_frames
                    dec = decode_inbound(inbound)
                    tally["rejected"] += len(dec.rejected)
                    _put_measurements(fc, y, mask, dec.items, t_us, orders, edge_row)
                run_step(k, y, mask, ref)
                k += 1
        except BaseException as exc:
            if writer is not None:
                writer.close(status="aborted", error=f"{type(exc).__name__}: {exc}")
            raise
        if writer is not None:
            writer.close()
    max_diff = max((d for _, d, _ in diffs), default=0.0)
    return ReplayReport(
        log_path=str(log_path),
        steps=k,
        steps_compared=tally["compared"],
        max_abs_diff=max_diff,
        bit_exact=tally["compared"] > 0 and not diffs,
        first_diff_step=diffs[0][0] if diffs else None,
        datagrams=tally["datagrams"],
        frames=tally["frames"],
        rejected_frames=tally["rejected"],
        wall_time_s=time.perf_counter() - wall0,
        sim_time_s=k * sc.dt_s,
        filter_settings=dataclasses.asdict(sc.filter),
        out_path=None if writer is None else str(writer.path),
    )


def _put_measurements(fc, y, mask, items, t_us: int, orders, edge_row) -> None:
    """Decoded measurements of step time `t_us` into (y, mask), as the SITL fusion center does:
    a leader's on its own row, a follower's relative one on its edge's row; others ignored."""
    for _f, obj in items:
        if isinstance(obj, LeaderMeasurement) and obj.t_us == t_us:
            i = obj.agent_id - 1
            if i < 3 and obj.orders == orders:
                fc.put(y, mask, i, obj.values[:, None, :])
        elif isinstance(obj, RelativeMeasurement) and obj.t_us == t_us:
            row = edge_row.get((obj.agent_id - 1, obj.neighbour_id - 1))
            if row is not None and obj.orders == orders:
                y[:, :, row] = obj.values.T
                mask[row] = True


def _new_log(
    log: LogReader,
    run: LoggedRun,
    sc: Any,
    overrides: dict[str, Any],
    out_path: str | Path | None,
) -> RunLog:
    if out_path is None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        out_path = log.path.with_name(f"{log.path.stem}-replay-{stamp}.mcap")
    out = Path(out_path)
    if out.exists():
        raise ReplayError(f"replay output {out} already exists; a log is never overwritten")
    writer = RunLog(out, decode=())
    info = RunInfo(
        run.scenario_name,
        run.scenario_text,
        run.seed,
        ("mqs", "replay", str(log.path), *(f"--estimator={k}={v}" for k, v in overrides.items())),
        "replay",
        run.meta.get("signing_key_fingerprint", ""),
    )
    writer.start(
        info,
        dt_s=run.dt_s,
        total_time_s=run.total_time_s,
        settle_s=run.settle_s,
        n_steps=run.n_steps,
        extra={"replay_of": str(log.path), "filter_overrides": json.dumps(overrides)},
    )
    return writer
