"""Replay a run log through the fusion center's filter: bit-exact check, or what-if settings.

The log's scenario text, T and settle time rebuild the very `FusionCenter` of the run
(`parse_scenario`, `plan_path` + `plan_for_time`, `n_steps_for`). Each step's inbound datagrams
go through the same parser (pymavlink, the project's dialect) and decoder
(`mavwire.inbox.decode_inbound`) and into the filter as the SITL fusion center puts them: a
leader's measurement on its row, a follower's relative measurement on the row of its edge, only
for the step's time and the scenario's orders. The estimates are compared with the logged ones.

Speed: a clean measurement frame (the normal case) takes `_BlockDecoder`, which reads 256
steps at once: the datagrams of one sender and length (the same frames every step) as one
byte matrix, checked column-wise against one layout, each measurement frame's CRC checked,
payloads read through each message's own pymavlink layout and the codec's checks applied
vectorised; anything it cannot take goes through the parser and `decode_inbound` above, and a
test holds both paths to identical estimates (`exact_parser=True` forces the parser).

Signing: the key is never logged, so replay cannot check signatures; it takes every frame that
parses. A log of format 2 holds on its inbound topics only the frames the fusion center's link
admitted (what it refused is on `/link/rejected`), so that is what the filter saw; a format-1
log of a run whose link refused frames (see `mqs inspect`) may not replay exactly.
"""

from __future__ import annotations

import collections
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
from mavwire.frame_kernels import record_dtype
from mavwire.generated import mqs as mav
from mavwire.inbox import decode_inbound
from mavwire.link import Inbound

FILTER_KEYS = {f.name: f.type for f in dataclasses.fields(FilterSettings)}


_BLOCK_STEPS = 256  # steps decoded at once on the fast path
_WORKER_MIN_STEPS = 20_000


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


_ACK_IDS = frozenset({mav.MAVLINK_MSG_ID_MQS_TICK_ACK})


class _Parser:
    """pymavlink's decoder (CRC checked, the project's dialect), one frame at a time.

    A datagram that is a clean run of MAVLink 2 frames (what both engines send) is cut at its
    headers and only the measurement frames are decoded (the filter reads nothing else); any
    other datagram goes through pymavlink's robust byte parser, reset per datagram, as
    `mavwire.link.Link` runs it.
    """

    def __init__(self, also: frozenset[int] = frozenset()) -> None:
        self._mav = mav.MAVLink(None)
        self._mav.robust_parsing = True
        self._wanted = _MEASUREMENT_IDS | also  # `also`: more message ids to decode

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
            if msgid not in self._wanted:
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


class _BlockDecoder:
    """The measurement frames of a block of steps, straight into (y, mask) per step.

    Per frame it checks what the wire checks (MAVLink 2 framing, CRC with the message's
    crc_extra, a leader's LOCAL_POSITION_NED followed by its MQS_LEADER_HIGHER_ORDER from the
    same sender); then, over the whole block at once, what the codec and the SITL fusion center
    check (sender and neighbour ids, valid_orders equal to the measured orders, the step's time
    and the companion's, finite values within the codec's limits), with the payloads read
    through each message's own layout and NED → ENU as the codec's exact swap and negation.
    A step with any frame it cannot take, or two frames for one row, is flagged: the caller
    runs it through the exact path (pymavlink, `decode_inbound`). A test holds both paths to
    identical estimates.
    """

    _LPN = mav.MAVLink_local_position_ned_message
    _HI = mav.MAVLink_mqs_leader_higher_order_message
    _REL = mav.MAVLink_mqs_relative_state_message

    def __init__(self, n_rows: int, orders: tuple[int, ...], edge_row: dict, dt_us: int) -> None:
        from mavwire.codec import ABSURD_LIMIT

        self.orders = orders
        self.dt_us = dt_us
        self.mask_bits = sum(1 << o for o in orders)
        self.limits = np.array([ABSURD_LIMIT[o] for o in orders])[None, :, None]
        self.n_rows = n_rows
        self.row_of = np.full((256, 256), -1, dtype=np.int64)  # [sender, neighbour] -> row
        for (i, j), row in edge_row.items():
            self.row_of[i + 1, j + 1] = row
        self.dtypes = {c.id: record_dtype(c) for c in (self._LPN, self._HI, self._REL)}
        self.size = {c.id: c.unpacker.size for c in (self._LPN, self._HI, self._REL)}
        self.extra = {c.id: bytes((c.crc_extra,)) for c in (self._LPN, self._HI, self._REL)}
        self.mcrf4xx = mav.mcrf4xx  # pymavlink's C CRC-16/MCRF4XX (what x25crc calls)

    def _payload(self, data: bytes, start: int, end: int, msgid: int) -> bytes | None:
        """The frame's payload, zero-padded to full size, if its CRC holds."""
        crc_at = end - (13 if data[start + 2] & 0x01 else 0) - 2
        crc = self.mcrf4xx(self.extra[msgid], self.mcrf4xx(memoryview(data)[start + 1 : crc_at],
                                                           0xFFFF))  # fmt: skip
        if crc != data[crc_at] | (data[crc_at + 1] << 8):
            return None
        payload = data[start + 10 : crc_at]
        size = self.size[msgid]
        return payload + bytes(size - len(payload)) if len(payload) <= size else None

    def _datagram(self, data: bytes, lead: list, rel: list) -> int | None:
        """One datagram's measurement payloads (sender, bytes) and frame count; None: the
        exact path. The general case; `_group` takes many datagrams of one layout at once."""
        lpn_id, hi_id, rel_id = self._LPN.id, self._HI.id, self._REL.id
        cuts = _cut_frames(data)
        if cuts is None:
            return None
        j, n = 0, len(cuts)
        while j < n:
            start, end, msgid = cuts[j]
            if msgid == lpn_id:
                if j + 1 >= n or cuts[j + 1][2] != hi_id:
                    return None
                h_start, h_end, _ = cuts[j + 1]
                src = data[start + 5]
                if data[h_start + 5] != src or data[h_start + 6] != data[start + 6]:
                    return None
                a = self._payload(data, start, end, lpn_id)
                b = self._payload(data, h_start, h_end, hi_id) if a is not None else None
                if b is None or not 1 <= src <= 3:
                    return None
                lead.append((src, a, b))
                j += 2
                continue
            if msgid == rel_id:
                r = self._payload(data, start, end, rel_id)
                if r is None:
                    return None
                rel.append((data[start + 5], r))
            elif msgid == hi_id:  # a companion without its LOCAL_POSITION_NED
                return None
            j += 1
        return n

    def _records(self, rows: np.ndarray, start: int, crc_at: int, msgid: int) -> np.ndarray:
        """The payloads of one frame position of a group (G, L) as records (G,), zero-padded
        to the message's full size as MAVLink 2 truncation requires."""
        raw = np.zeros((len(rows), self.size[msgid]), dtype=np.uint8)
        raw[:, : crc_at - start - 10] = rows[:, start + 10 : crc_at]
        return raw.view(self.dtypes[msgid]).reshape(len(rows))

    def _group(self, datas: list[bytes], idx: np.ndarray, exact: np.ndarray, parts: dict) -> list:
        """Datagrams of one length from one sender (the normal case: the same frames every
        step) checked and read column-wise: framing against the first one's layout, each
        measurement frame's CRC, leader pairs. Returns the rows whose layout differs (for
        `_datagram`); a CRC failure flags its step for the exact path, as `_datagram` does."""
        cuts = _cut_frames(datas[0])
        if not cuts:  # not a clean run of frames, or an empty datagram: each row the exact way
            return list(range(len(datas)))
        rows = np.frombuffer(b"".join(datas), dtype=np.uint8).reshape(len(datas), -1)
        head = rows[0]
        # every header byte but the sequence number: magic, length, flags, ids, message id
        cols = np.concatenate([a + np.array([0, 1, 2, 3, 5, 6, 7, 8, 9]) for a, _e, _m in cuts])
        same = (rows[:, cols] == head[cols]).all(axis=1)
        lpn_id, hi_id, rel_id = self._LPN.id, self._HI.id, self._REL.id
        ids = [m for _a, _e, m in cuts]
        for start, end, m in cuts:
            crc_at = end - 2 - (13 if head[start + 2] & 0x01 else 0)
            if m in self.size and crc_at - start - 10 > self.size[m]:
                return list(range(len(datas)))  # an oversized payload: _datagram refuses it
        for j, m in enumerate(ids):
            if m == lpn_id and (j + 1 >= len(ids) or ids[j + 1] != hi_id):
                return list(range(len(datas)))  # not a leader pair: every row takes _datagram
            if m == hi_id and (j == 0 or ids[j - 1] != lpn_id):
                return list(range(len(datas)))
        ok = same.copy()
        mcrf, extra = self.mcrf4xx, self.extra
        for start, end, m in cuts:
            if m not in (lpn_id, hi_id, rel_id):
                continue
            crc_at = end - 2 - (13 if head[start + 2] & 0x01 else 0)
            for g in np.flatnonzero(ok):
                d = datas[g]
                crc = mcrf(extra[m], mcrf(memoryview(d)[start + 1 : crc_at], 0xFFFF))
                if crc != d[crc_at] | (d[crc_at + 1] << 8):
                    exact[idx[g]] = True
                    ok[g] = False
        take = ok & ~exact[idx]
        sel, at = rows[take], idx[take]
        crc_at = [e - 2 - (13 if head[a + 2] & 0x01 else 0) for a, e, _m in cuts]
        for j, (start, _end, m) in enumerate(cuts):
            if m == lpn_id:
                h_start = cuts[j + 1][0]
                src = sel[:, start + 5]
                good = (sel[:, h_start + 5] == src) & (sel[:, h_start + 6] == sel[:, start + 6])
                good &= (src >= 1) & (src <= 3)
                exact[at[~good]] = True
                a = self._records(sel, start, crc_at[j], lpn_id)
                h = self._records(sel, h_start, crc_at[j + 1], hi_id)
                parts["lead"].append((at, src.astype(np.int64), a, h))
            elif m == rel_id:
                parts["rel"].append((at, sel[:, start + 5].astype(np.int64),
                                     self._records(sel, start, crc_at[j], rel_id)))  # fmt: skip
        parts["frames"].append((idx[same], len(cuts)))
        return [g for g in range(len(datas)) if not same[g]]

    def _step_parts(self, steps, exact: np.ndarray, frames: np.ndarray) -> dict:
        """Every measurement of a block: {"lead": [(block index, sender, LPN records, companion
        records)], "rel": [(block index, sender, records)]}, group by group."""
        groups: dict[tuple[int, int], tuple[list, list]] = {}
        for b, (_s, _ref, datagrams) in enumerate(steps):
            for data in datagrams:
                key = (len(data), data[5] if len(data) > 5 else -1)
                g = groups.get(key)
                if g is None:
                    g = groups[key] = ([], [])
                g[0].append(data)
                g[1].append(b)
        parts: dict[str, list] = {"lead": [], "rel": [], "frames": []}
        lpn, hi, rel_t = (self.dtypes[c.id] for c in (self._LPN, self._HI, self._REL))
        for datas, where in groups.values():
            idx = np.asarray(where, dtype=np.int64)
            for g in self._group(datas, idx, exact, parts):
                lead: list = []
                rel: list = []
                n = self._datagram(datas[g], lead, rel)
                b = idx[g : g + 1]
                if n is None:
                    exact[b] = True
                    continue
                frames[b] += n
                for src, a, h in lead:
                    pair = (np.frombuffer(a, dtype=lpn), np.frombuffer(h, dtype=hi))
                    parts["lead"].append((b, np.asarray([src]), *pair))
                for src, r in rel:
                    parts["rel"].append((b, np.asarray([src]), np.frombuffer(r, dtype=rel_t)))
        for at, count in parts.pop("frames"):
            frames[at] += count  # a step has one datagram per sender and length
        return parts

    def block(self, steps: list[tuple[int, Any, list[bytes]]]):
        """(y (B, 3, n_orders, m0), mask (B, m0), exact (B,) bool, frames (B,)) of a block."""
        nb = len(steps)
        exact = np.zeros(nb, dtype=bool)
        frames = np.zeros(nb, dtype=np.int64)
        got = self._step_parts(steps, exact, frames)
        t_us = np.array([s for s, _r, _d in steps], dtype=np.uint64) * np.uint64(self.dt_us)
        parts = []  # (block index, row, ned (k, n_orders, 3), ok) per message kind
        if got["lead"]:
            ia = np.concatenate([p[0] for p in got["lead"]])
            src = np.concatenate([p[1] for p in got["lead"]])
            a = np.concatenate([p[2] for p in got["lead"]])
            h = np.concatenate([p[3] for p in got["lead"]])
            t_hi = h["time_usec"]
            ok = (t_hi == t_us[ia]) & (t_hi // np.uint64(1000) == a["time_boot_ms"])
            ok &= h["valid_orders"] == self.mask_bits
            by_order = {
                0: np.stack([a["x"], a["y"], a["z"]], axis=1),
                1: np.stack([a["vx"], a["vy"], a["vz"]], axis=1),
                2: h["acc_ned"],
                3: h["jerk_ned"],
            }
            ned = np.stack([by_order[o] for o in self.orders], axis=1).astype(np.float64)
            parts.append((ia, src - 1, ned, ok))
        if got["rel"]:
            ir = np.concatenate([p[0] for p in got["rel"]])
            src = np.concatenate([p[1] for p in got["rel"]])
            r = np.concatenate([p[2] for p in got["rel"]])
            row = self.row_of[src, r["neighbour_sysid"]]
            ok = (row >= 0) & (r["time_usec"] == t_us[ir]) & (r["valid_orders"] == self.mask_bits)
            names = ("pos_ned", "vel_ned", "acc_ned", "jerk_ned")
            ned = np.stack([r[names[o]] for o in self.orders], axis=1).astype(np.float64)
            parts.append((ir, row, ned, ok))
        y = np.zeros((nb, 3, len(self.orders), self.n_rows))
        mask = np.zeros((nb, self.n_rows), dtype=bool)
        if parts:
            idx = np.concatenate([p[0] for p in parts])
            row = np.concatenate([p[1] for p in parts])
            ned = np.concatenate([p[2] for p in parts])
            ok = np.concatenate([p[3] for p in parts])
            ok &= (np.abs(ned) <= self.limits).all(axis=(1, 2))  # False for NaN too
            exact[idx[~ok]] = True
            # two frames for one row in a step: arrival order decides, the exact path keeps it
            key = idx * self.n_rows + np.where(ok, row, 0)
            uniq, counts = np.unique(key, return_counts=True)
            exact[(uniq[counts > 1] // self.n_rows)] = True
            take = ~exact[idx]
            idx, row, ned = idx[take], row[take], ned[take]
            enu = ned[:, :, [1, 0, 2]]
            enu[:, :, 2] = np.negative(enu[:, :, 2])
            y[idx, :, :, row] = enu.transpose(0, 2, 1)
            mask[idx, row] = True
        return y, mask, exact, frames


def replay(
    log_path: str | Path,
    *,
    filter_settings: Mapping[str, Any] | list[str] | None = None,
    out_path: str | Path | None = None,
    speed: float | None = None,
    on_step: Callable[[ReplayStep], None] | None = None,
    exact_parser: bool = False,
    workers: bool | None = None,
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
      `_BlockDecoder`), and everything else still takes this one.
    workers: read and decode in a second process while this one runs the filter (None: for
      logs of at least 20 000 steps, where the process start pays off).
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
        # a run with [latency]: its measurements reach the filter as its links delivered them
        # (the same seeded delays), late ones filtered at their own step
        lat = sc.latency
        fc = FusionCenter(sc, traj, n_steps, history_steps=lat.fusion_history_steps(sc.dt_s))
        line = None
        if lat.active:
            from gcs.latency import DelayLine, delay_steps, measurements_by_agent

            delays = delay_steps(lat, sc.dt_s, sc.seed, n_steps, sc.n_agents)
            line = DelayLine(lat, delays, np.zeros((sc.n_agents, 3)), sc.dt_s)
        edge_row = {e: 3 + r for r, e in enumerate(sc.graph.edges)}
        # a run whose swarm changed (a vehicle lost or taken back, planned or not): the fusion
        # center heard each vehicle by its tick's acknowledgement, and re-selected its graph;
        # replay hears them from the same datagrams, frame by frame (the graph changes)
        schedule = None
        changed = _swarm_changed(log)
        if line is not None and changed:
            raise ReplayError(
                f"log {log.path}: its swarm changed (a vehicle lost) under [latency]; replay "
                "does not re-run that"
            )
        if line is None and (sc.faults or changed is not False):
            from gcs.engine_faults import FaultSchedule

            schedule = FaultSchedule(sc, n_steps)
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
        # a swarm change: who acknowledged each step is who the fusion center heard
        parser = _Parser(frozenset() if schedule is None else _ACK_IDS)
        # without pymavlink's C CRC the fast path would not be fast: take the exact one
        fast = not (exact_parser or mav.mcrf4xx is None or schedule is not None) or None
        tally = {"compared": 0, "datagrams": 0, "frames": 0, "rejected": 0}
        diffs: list[tuple[int, float, bool]] = []
        play0 = clock()

        kf, lead_all = fc.filter, fc.lead_all

        def run_step(
            k: int, y: np.ndarray, mask: np.ndarray, ref: np.ndarray | None, heard=None
        ) -> None:
            nonlocal kf
            if schedule is not None:  # as the SITL fusion center: a cut radio is not heard
                cut = schedule.cut(k)
                for i in np.flatnonzero(cut):
                    mask[fc.rows[i]] = False
                x = fc.step(k, y, mask, heard=heard & ~cut).estimate
                kf = fc.filter  # re-formed when the graph changed
            elif line is None:
                # FusionCenter.step's filter call, exactly (predict with step k−1's leader
                # input, none at k = 0); the setpoints it goes on to compute are not needed
                x = kf.step(lead_all[k - 1] if k else None, y, mask)
            else:
                taken, partial = measurements_by_agent(fc, y, mask)
                x = fc.step(k, *line.deliver_up(fc, k, taken, partial)).estimate
            if ref is not None:
                tally["compared"] += 1
                if not np.array_equal(x, ref, equal_nan=True):
                    diffs.append((k, _largest_difference(x, ref), False))
            if writer is not None:
                writer.estimate(k, k * dt_ns, x, kf.p_diag)
            if on_step is not None:
                on_step(ReplayStep(k, k * sc.dt_s, x.copy(), ref))
            if speed is not None:
                wait = play0 + (k * sc.dt_s) / speed - clock()
                if wait > 0:
                    sleep(wait)

        def exact_step(s: int, datagrams: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            y, mask = fc.empty_measurements()
            heard = np.zeros(sc.n_agents, dtype=bool)
            for data in datagrams:
                inbound, n_frames = parser.inbound(data, ("log", 0), _cut_frames(data))
                tally["frames"] += n_frames
                dec = decode_inbound(inbound)
                tally["rejected"] += len(dec.rejected)
                _put_measurements(fc, y, mask, dec.items, s * dt_us, orders, fc.edge_row)
                # heard: any of its frames came in this step (a live vehicle's is its
                # acknowledgement of the step; one back from a silence answers an old tick)
                for f in inbound:
                    if 1 <= f.sysid <= sc.n_agents:
                        heard[f.sysid - 1] = True
            return y, mask, heard

        job = _DecodeJob(
            str(log.path), in_topics + est_topics, n_steps, dt_ns, fc.n_rows, orders,
            edge_row, fast is not None, writer is not None,
        )  # fmt: skip
        use_worker = workers if workers is not None else n_steps >= _WORKER_MIN_STEPS
        k = 0
        try:
            blocks = _blocks_from_worker(job) if use_worker else _decoded_blocks(job, log)
            for steps, ys, masks, exact, frames, originals in blocks:
                originals = collections.deque(originals)
                for b, (s, ref, n_datagrams, datagrams) in enumerate(steps):
                    tally["datagrams"] += n_datagrams
                    heard = None
                    if ys is None or exact[b]:
                        y, mask, heard = exact_step(s, datagrams)
                    else:
                        y, mask = ys[b], masks[b]
                        tally["frames"] += int(frames[b])
                    # the new log in sim-time order: a step's datagrams, then its estimate
                    while originals and originals[0][0] == s:
                        _s, sysid, log_time, pub_time, data = originals.popleft()
                        writer.datagram(Direction.IN, sysid, data, log_time, pub_time)
                    while line is not None and k < s:  # a step with nothing logged
                        run_step(k, *fc.empty_measurements(), None)
                        k += 1
                    run_step(s, y, mask, ref, heard)
                    k = s + 1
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


@dataclass(frozen=True)
class _DecodeJob:
    """What the block decoding needs (picklable, for the worker process)."""

    path: str
    topics: list[str]
    n_steps: int
    dt_ns: int
    n_rows: int
    orders: tuple[int, ...]
    edge_row: dict[tuple[int, int], int]
    fast: bool
    keep_originals: bool


def _steps_of_log(job: _DecodeJob, log: LogReader):
    """(step, logged estimate, [(sysid, log time, publish time, datagram)]) for every step
    0, 1, …, in order; a step with nothing logged comes with no datagrams (the filter still
    steps). File order: both engines write in sim-time order (checked)."""
    k = 0
    stream = log.raw_messages(job.topics)
    for s, group in itertools.groupby(stream, key=lambda r: r[1] // job.dt_ns):
        if s >= job.n_steps:
            break
        if s < k:
            raise ReplayError(f"log {log.path} is not in sim-time order (step {s} after {k - 1})")
        while k < s:
            yield k, None, []
            k += 1
        ref = None
        datagrams = []
        for topic, log_time, pub_time, data in group:
            if topic == topics.ESTIMATE:
                obj = json.loads(data)
                if int(obj["step"]) == s:
                    ref = decode_array(obj["x"])
                continue
            datagrams.append((int(topic.rsplit("/", 1)[1]), log_time, pub_time, data))
        yield s, ref, datagrams
        k += 1


def _decoded_blocks(job: _DecodeJob, log: LogReader):
    """Blocks of steps: ([(step, ref, n datagrams, datagrams if the exact path needs them)],
    ys, masks, exact, frames, originals for a new log); ys is None without the fast path."""
    fast = (
        _BlockDecoder(job.n_rows, job.orders, job.edge_row, job.dt_ns // 1000) if job.fast else None
    )
    steps = _steps_of_log(job, log)
    while block := list(itertools.islice(steps, _BLOCK_STEPS)):
        plain = [(s, ref, [d[3] for d in dgs]) for s, ref, dgs in block]
        originals = [(s, *d) for s, _ref, dgs in block for d in dgs] if job.keep_originals else []
        if fast is None:
            yield [(s, r, len(d), d) for s, r, d in plain], None, None, None, None, originals
            continue
        ys, masks, exact, frames = fast.block(plain)
        out = [(s, r, len(d), d if exact[b] else []) for b, (s, r, d) in enumerate(plain)]
        yield out, ys, masks, exact, frames, originals


def _worker(job: _DecodeJob, q: Any) -> None:
    """The decoding process: reads and decodes blocks while the caller runs the filter."""
    try:
        with open_log(job.path) as log:
            for item in _decoded_blocks(job, log):
                q.put(item)
        q.put(None)
    except BaseException as exc:  # the caller raises it
        q.put(("error", f"{type(exc).__name__}: {exc}", isinstance(exc, LogError)))


def _blocks_from_worker(job: _DecodeJob):
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue(maxsize=8)  # bounded: the worker runs at most 8 blocks ahead
    proc = ctx.Process(target=_worker, args=(job, q), name="replay-decode", daemon=True)
    proc.start()
    try:
        while True:
            try:
                item = q.get(timeout=5.0)
            except Exception:  # queue.Empty: is the worker still there?
                if not proc.is_alive():
                    raise ReplayError("the replay decoding process died") from None
                continue
            if item is None:
                return
            if item[0] == "error":
                raise (ReplayError if item[2] else RuntimeError)(item[1])
            yield item
    finally:
        if proc.is_alive():
            proc.terminate()
        proc.join(timeout=10)


def _largest_difference(x: np.ndarray, ref: np.ndarray) -> float:
    """max |x − ref| where they differ; NaN against a number (a diverged filter) counts as inf."""
    if x.shape != ref.shape:
        return float("inf")
    differ = ~((x == ref) | (np.isnan(x) & np.isnan(ref)))
    d = np.abs(x - ref)[differ]
    return float(np.max(np.where(np.isnan(d), np.inf, d))) if d.size else 0.0


def _swarm_changed(log: LogReader) -> bool | None:
    """Whether the run's result lists a vehicle lost or taken back; None if the run wrote no
    result (it ended early: it may have)."""
    if topics.RUN_RESULT not in log.topics():
        return None
    return any(m.obj.get("changes") for m in log.json(topics.RUN_RESULT))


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
