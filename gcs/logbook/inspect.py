"""Inspect a run log: per-vehicle and per-message counts, rates, gaps, drops, latency, signing
rejections, the safety summary and the first violation (`mqs inspect LOG [--json]`).

Definitions (sim time = log time, wall time = publish time):
- rate: messages per second of sim time over the log's sim span (first to last step, inclusive
  of one Δt).
- gaps: runs of consecutive steps in which a vehicle sent nothing; `missing_steps` counts the
  steps, `max_gap_s` is the longest sim-time interval between two of its inbound datagrams.
- drops: inbound frames lost on the link, from MAVLink sequence-number jumps per
  (sysid, compid) (8-bit, wrapping).
- latency: per inbound datagram, its wall time minus the wall time of the last datagram the
  fusion center sent to that vehicle (in lockstep: tick sent → measurement received).
- signing rejections: the last `/link/stats` record (unsigned, bad signature, replayed,
  duplicate, ...), counted at each vehicle's own address.
- rejected: every datagram the fusion center's link refused frames of (`/link/rejected`, from
  any address: a forger's, a replayer's, a vehicle's own), frames by reason and by sender
  address. In a log of format 2 refused frames are never in a vehicle's topics, so they count
  in no vehicle's frames, senders or drops (format 1 logged them there, and has no
  `/link/rejected`).
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from gcs import json_out
from gcs.logbook import topics
from gcs.logbook.reader import open_log
from gcs.logbook.recover import RECOVERED_METADATA
from gcs.logbook.runlog import PLAN_METADATA
from gcs.logbook.topics import Direction
from gcs.logbook.writer import END_METADATA
from gcs.summary import tally_rejections
from mavwire.generated import mqs as mav

_SIGNATURE_LEN = 13


def frame_headers(data: bytes) -> list[tuple[int, int, int, int]]:
    """(msgid, sysid, compid, seq) of every frame of a datagram, from the headers alone
    (MAVLink 2 and 1); stops at bytes that are not a frame start."""
    out = []
    pos, n = 0, len(data)
    while pos + 8 <= n:
        magic = data[pos]
        if magic == 0xFD and pos + 12 <= n:
            length = data[pos + 1]
            signed = data[pos + 2] & 0x01
            msgid = data[pos + 7] | (data[pos + 8] << 8) | (data[pos + 9] << 16)
            out.append((msgid, data[pos + 5], data[pos + 6], data[pos + 4]))
            pos += 10 + length + 2 + (_SIGNATURE_LEN if signed else 0)
        elif magic == 0xFE:
            length = data[pos + 1]
            out.append((data[pos + 5], data[pos + 3], data[pos + 4], data[pos + 2]))
            pos += 6 + length + 2
        else:
            break
    return out


def message_name(msgid: int) -> str:
    """The dialect's name of a message id, or `MSG_<id>` for one it does not know."""
    cls = mav.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"MSG_{msgid}"


@dataclass
class VehicleStats:
    """One vehicle's traffic with the fusion center (sysid = agent id)."""

    sysid: int
    datagrams_in: int = 0
    datagrams_out: int = 0
    frames_in: int = 0
    frames_out: int = 0
    rate_in_hz: float = 0.0
    rate_out_hz: float = 0.0
    missing_steps: int = 0
    gaps: int = 0
    max_gap_s: float = 0.0
    drops: int = 0
    latency_mean_ms: float | None = None
    latency_max_ms: float | None = None
    link: dict[str, int] = field(default_factory=dict)


@dataclass
class MessageStats:
    """One message type in one direction."""

    direction: str
    name: str
    count: int
    rate_hz: float
    vehicles: int


@dataclass
class InspectReport:
    """What `inspect_log` found; `to_dict()` is the `--json` output."""

    path: str
    status: str
    recovered: bool
    engine: str
    scenario_name: str
    seed: int | None  # None: the log names none (or not as a whole number)
    dt_s: float | None
    steps: int
    sim_start_s: float
    sim_end_s: float
    wall_span_s: float
    speed_vs_real_time: float | None
    message_count: int
    vehicles: list[VehicleStats]
    messages: list[MessageStats]
    signing_rejections: dict[str, int]
    rejected: dict[str, Any]  # datagrams, by_reason, by_address (see the module docstring)
    safety: dict[str, Any] | None
    first_violation: dict[str, Any] | None
    feasible: bool | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _whole(text: str) -> int | None:
    """A metadata string (MCAP metadata holds strings only) as the integer it writes."""
    try:
        return int(text)
    except (TypeError, ValueError):
        return None


def inspect_log(path: str | Path) -> InspectReport:
    """Read the whole log once and summarise it (see the module docstring for definitions)."""
    with open_log(path) as log:
        meta = log.metadata()
        stats = log.statistics()
        plan = meta.get(PLAN_METADATA, {})
        run = meta.get("mqs.run", {})
        dt_s = float(plan["dt_s"]) if "dt_s" in plan else None
        all_topics = log.topics()
        dg_topics = [t for t in all_topics if topics.parse_datagram_topic(t) is not None]
        json_topics = [
            t for t in (topics.SAFETY, topics.LINK_STATS, topics.RUN_RESULT) if t in all_topics
        ]
        vehicles: dict[int, VehicleStats] = {}
        msg_count: Counter[tuple[str, str]] = Counter()
        msg_vehicles: defaultdict[tuple[str, str], set[int]] = defaultdict(set)
        in_steps: defaultdict[int, list[int]] = defaultdict(list)
        last_seq: dict[tuple[int, int], int] = {}
        last_out_wall: dict[int, int] = {}
        latencies: defaultdict[int, list[float]] = defaultdict(list)
        t_min = t_max = None
        w_min = w_max = None
        dt_ns = int(round(dt_s * 1e9)) if dt_s else None
        keys = {t: topics.parse_datagram_topic(t) for t in dg_topics}
        # file order is the order the fusion center logged them in (arrival order)
        for topic, t, w, data in log.raw_messages(dg_topics):
            direction, sysid = keys[topic]
            v = vehicles.get(sysid)
            if v is None:
                v = vehicles[sysid] = VehicleStats(sysid)
            t_min = t if t_min is None else min(t_min, t)
            t_max = t if t_max is None else max(t_max, t)
            w_min = w if w_min is None else min(w_min, w)
            w_max = w if w_max is None else max(w_max, w)
            heads = frame_headers(data)
            d = direction.value
            for msgid, src, comp, seq in heads:
                name = message_name(msgid)
                msg_count[(d, name)] += 1
                msg_vehicles[(d, name)].add(sysid)
                if direction == Direction.IN:
                    prev = last_seq.get((src, comp))
                    if prev is not None and seq != prev:  # a sender that never advances: no drops
                        v.drops += (seq - prev - 1) % 256
                    last_seq[(src, comp)] = seq
            if direction == Direction.IN:
                v.datagrams_in += 1
                v.frames_in += len(heads)
                in_steps[sysid].append(t)
                if sysid in last_out_wall:
                    latencies[sysid].append((w - last_out_wall[sysid]) * 1e-6)
            else:
                v.datagrams_out += 1
                v.frames_out += len(heads)
                last_out_wall[sysid] = w
        last: dict[str, Any] = {}
        for item in log.json(json_topics) if json_topics else ():
            last[item.topic] = item.obj
        rejected = _rejected(log, all_topics)
    if t_min is None:
        t_min, t_max = stats.message_start_ns, stats.message_end_ns
    span_s = (t_max - t_min) * 1e-9 + (dt_s or 0.0)
    steps = int(round(span_s / dt_s)) if dt_s else 0
    for sysid, v in vehicles.items():
        if span_s > 0:
            v.rate_in_hz = v.datagrams_in / span_s
            v.rate_out_hz = v.datagrams_out / span_s
        ts = sorted(set(in_steps.get(sysid, [])))
        if ts and dt_ns:
            # steps are counted over the log's whole span, from its first to its last step
            bounds = [t_min - dt_ns, *ts, t_max + dt_ns]
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                missed = (b - a) // dt_ns - 1
                if missed > 0:
                    v.missing_steps += missed
                    v.gaps += 1
            v.max_gap_s = max(((b - a) * 1e-9 for a, b in zip(ts[:-1], ts[1:], strict=True)),
                              default=0.0)  # fmt: skip
        elif dt_ns:
            v.missing_steps, v.gaps = steps, 1 if steps else 0
        lat = latencies.get(sysid)
        if lat:
            v.latency_mean_ms = sum(lat) / len(lat)
            v.latency_max_ms = max(lat)
    rejections: Counter[str] = Counter()
    for sysid_s, st in (last.get(topics.LINK_STATS) or {}).items():
        sysid = int(sysid_s)
        v = vehicles.setdefault(sysid, VehicleStats(sysid))
        v.link = {k: int(x) for k, x in st.items()}
        # a signed link's byte-identical copies of a frame are dropped as duplicates
        for k in ("unsigned", "bad_signature", "replayed", "duplicate", "bad_crc", "malformed"):
            rejections[k] += int(st.get(k, 0))
    messages = [
        MessageStats(d, name, n, n / span_s if span_s > 0 else 0.0, len(msg_vehicles[(d, name)]))
        for (d, name), n in sorted(msg_count.items())
    ]
    safety_rec = last.get(topics.SAFETY) or {}
    wall_span = (w_max - w_min) * 1e-9 if w_min is not None else 0.0
    return InspectReport(
        path=str(path),
        status=meta.get(END_METADATA, {}).get("status", "unknown (no end record)"),
        recovered=RECOVERED_METADATA in meta,
        engine=run.get("engine", ""),
        scenario_name=run.get("scenario_name", ""),
        seed=_whole(run.get("seed", "")),
        dt_s=dt_s,
        steps=steps,
        sim_start_s=t_min / 1e9,
        sim_end_s=t_max / 1e9,
        wall_span_s=wall_span,
        speed_vs_real_time=(span_s / wall_span) if wall_span > 0 else None,
        message_count=stats.message_count,
        vehicles=[vehicles[s] for s in sorted(vehicles)],
        messages=messages,
        signing_rejections=dict(rejections),
        rejected=rejected,
        safety=safety_rec.get("safety"),
        first_violation=safety_rec.get("first_violation"),
        feasible=safety_rec.get("feasible"),
    )


def _rejected(log: Any, all_topics: Any) -> dict[str, Any]:
    """Frames the link refused, from `/link/rejected`: datagrams, by reason, by address."""
    records = [j.obj for j in log.json([topics.REJECTED])] if topics.REJECTED in all_topics else []
    pairs = ((r.get("address", "?"), r.get("reasons", {})) for r in records)
    return {"datagrams": len(records)} | tally_rejections(pairs)


def format_report(r: InspectReport) -> str:
    """The human-readable `mqs inspect` output."""
    rec = " (recovered)" if r.recovered else ""
    speed = f", {r.speed_vs_real_time:.1f}× real time" if r.speed_vs_real_time else ""
    lines = [
        f"log: {r.path}{rec} — status {r.status}, engine {r.engine or '?'}, "
        f"scenario {r.scenario_name or '?'}, seed {'?' if r.seed is None else r.seed}",
        f"sim time {r.sim_start_s:.3f} … {r.sim_end_s:.3f} s ({r.steps} steps of "
        f"{r.dt_s if r.dt_s is not None else '?'} s), wall span {r.wall_span_s:.3f} s{speed}; "
        f"{r.message_count} MCAP messages",
        "",
        " sysid  dgrams in  out   frames in    out  rate in (Hz)  missing  gaps  max gap (s)"
        "  drops  latency mean/max (ms)",
    ]
    for v in r.vehicles:
        lat = (
            "-"
            if v.latency_mean_ms is None
            else f"{v.latency_mean_ms:.3f} / {v.latency_max_ms:.3f}"
        )
        lines.append(
            f" {v.sysid:5d}  {v.datagrams_in:9d} {v.datagrams_out:4d}  {v.frames_in:9d} "
            f"{v.frames_out:6d}  {v.rate_in_hz:12.2f}  {v.missing_steps:7d}  {v.gaps:4d}  "
            f"{v.max_gap_s:11.3f}  {v.drops:5d}  {lat}"
        )
    lines += ["", " dir  message                          count   rate (Hz)  vehicles"]
    for m in r.messages:
        lines.append(
            f" {m.direction:<4} {m.name:<30} {m.count:8d}  {m.rate_hz:10.2f}  {m.vehicles:8d}"
        )
    rej = ", ".join(f"{k} {n}" for k, n in sorted(r.signing_rejections.items())) or "none logged"
    lines += ["", f"signing/link rejections at the vehicles' addresses: {rej}"]
    rj = r.rejected
    if rj["datagrams"]:
        why = ", ".join(f"{k} {n}" for k, n in rj["by_reason"].items())
        lines.append(
            f"refused by the link: {rj['datagrams']} datagrams ({why}) from "
            f"{len(rj['by_address'])} addresses:"
        )
        for addr, c in rj["by_address"].items():
            lines.append(f"  {addr}: " + ", ".join(f"{k} {n}" for k, n in c.items()))
    else:
        lines.append("refused by the link: nothing")
    if r.safety is None:
        lines.append("safety: no summary in the log (the run did not close it)")
    else:
        s = r.safety
        lines.append(
            f"safety: max tracking error {_num(_max(s.get('max_tracking_error_m')), '.4f')} m, "
            f"max rotor speed {_num(_max(s.get('max_rotor_speed_rad_s')), '.1f')} rad/s, "
            f"min separation {_num(s.get('min_separation_m'), '.3f')} m, "
            f"min clearance {_num(s.get('min_obstacle_clearance_m'), '.3f')} m"
        )
        fv = r.first_violation
        if fv is None:
            lines.append("first violation: none" + (" (feasible)" if r.feasible else ""))
        else:
            who = f"agent {fv['agent_id']}" if fv.get("agent_id") else "swarm"
            lines.append(
                f"first violation: {fv['condition']} by {who} at t = {fv['t_s']:.2f} s "
                f"(value {fv['value']:.6g}, limit {fv['limit']:.6g})"
            )
    return "\n".join(lines)


def _max(values: Any) -> float | None:
    vals = [v for v in (values or []) if isinstance(v, int | float)]
    return max(vals) if vals else None


def _num(value: Any, fmt: str) -> str:
    return "-" if not isinstance(value, int | float) else format(value, fmt)


def report_json(r: InspectReport) -> str:
    """`--json` output (NaN/inf written as null)."""
    return json_out.dumps(r.to_dict())


__all__ = ["InspectReport", "MessageStats", "VehicleStats", "format_report", "inspect_log"]
