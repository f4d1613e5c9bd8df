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


class _Parser:
    """pymavlink's parser in robust mode, reset per datagram, as `mavwire.link.Link` runs it."""

    def __init__(self) -> None:
        self._mav = mav.MAVLink(None)
        self._mav.robust_parsing = True

    def inbound(self, data: bytes, addr: tuple[str, int]) -> list[Inbound]:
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


def replay(
    log_path: str | Path,
    *,
    filter_settings: Mapping[str, Any] | list[str] | None = None,
    out_path: str | Path | None = None,
    speed: float | None = None,
    on_step: Callable[[ReplayStep], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> ReplayReport:
    """Feed the log's inbound measurement datagrams through the parser and filter again.

    filter_settings: `FilterSettings` overrides (what-if); with them, or with `out_path`, a
      new log is written (the inbound datagrams again and the new estimates).
    speed: play back at `speed` × real time on `clock` (None: as fast as possible).
    on_step: called after every step (e.g. a Rerun view).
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
        stream = log._iter(in_topics + est_topics, True)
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
            for s, group in itertools.groupby(stream, key=lambda r: r[2].log_time // dt_ns):
                if s >= n_steps:
                    break
                while k < s:  # a step with nothing logged: the filter still steps (no rows)
                    run_step(k, *fc.empty_measurements(), None)
                    k += 1
                y, mask = fc.empty_measurements()
                ref = None
                t_us = s * dt_us
                for _schema, channel, msg in group:
                    if channel.topic == topics.ESTIMATE:
                        obj = json.loads(msg.data)
                        if int(obj["step"]) == s:
                            ref = decode_array(obj["x"])
                        continue
                    tally["datagrams"] += 1
                    if writer is not None:
                        sysid = int(channel.topic.rsplit("/", 1)[1])
                        writer.datagram(
                            Direction.IN, sysid, msg.data, msg.log_time, msg.publish_time
                        )
                    inbound = parser.inbound(msg.data, ("log", 0))
                    tally["frames"] += len(inbound)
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
