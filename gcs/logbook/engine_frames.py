"""`StepFramer`: a step's MAVLink datagrams of the in-process engine, from its arrays.

`EngineLogObserver` hands a step's arrays (measurements, setpoints, estimates) and each
sender's first sequence number to the `RunLog`; the writer (the offload child, off the
engine's step) frames them here into the datagrams the SITL would send, through `frame_batch`
(the codec's arithmetic in numpy record arrays, framed as pymavlink frames them). The bytes
equal the codec path's (tests/test_frame_batch.py). The observer checks the values first: a
value the codec would refuse never reaches this module (the codec path raises instead).

Per step, as in `gcs.sitl.fusion_process` and `vehicle_sim.process`: in, from vehicle i
(sysid i + 1): [measurement frames…, MQS_TICK_ACK], a leader's LOCAL_POSITION_NED +
MQS_LEADER_HIGHER_ORDER, a follower's MQS_RELATIVE_STATE per in-neighbour; out, to vehicle i:
[SET_POSITION_TARGET_LOCAL_NED, MQS_SETPOINT_HIGHER_ORDER, ODOMETRY, MQS_TICK of step k + 1].
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from gcs.logbook import frame_batch as fb
from gcs.logbook.mavjson import FrameJson

SPEC_KEYS = ("n", "n_leaders", "orders", "nbr_ids", "dt_us", "gcs_sysid", "gcs_compid",
             "vehicle_compid")  # fmt: skip


class StepFramer:
    """Frames the in-process engine's steps; built from `spec()` (plain values, picklable)."""

    def __init__(
        self,
        n: int,
        n_leaders: int,
        orders: Sequence[int],
        nbr_ids: Sequence[Sequence[int]],
        dt_us: int,
        gcs_sysid: int,
        gcs_compid: int,
        vehicle_compid: int,
    ) -> None:
        self.n, self.n_leaders = int(n), int(n_leaders)
        self.orders = tuple(int(o) for o in orders)
        self.nbr_ids = [tuple(int(j) for j in nb) for nb in nbr_ids]
        self.dt_us = int(dt_us)
        self.gcs_sysid, self.gcs_compid = int(gcs_sysid), int(gcs_compid)
        self.vehicle_compid = int(vehicle_compid)
        self.mask_bits = sum(1 << o for o in self.orders)
        self.limits = fb.order_limits(self.orders)
        self._out_limits = fb.order_limits(range(5))[:, 0]
        self._plans: dict[tuple[int, ...], dict[str, Any]] = {}

    def _plan(self, ids: list[int]) -> dict[str, Any]:
        """Where each vehicle of `ids` sits in the stacked rows, and the step's records with
        their constant fields set (one plan a set of vehicles: nearly always all of them)."""
        counts = [1 if i < self.n_leaders else len(self.nbr_ids[i]) for i in ids]
        ends = np.cumsum(counts)
        first = ends - counts
        lead = [b for b, i in enumerate(ids) if i < self.n_leaders]
        fol = [b for b, i in enumerate(ids) if i >= self.n_leaders]
        plan: dict[str, Any] = {"counts": counts, "lead": lead, "fol": fol, "at": first[lead]}
        plan["lpn"] = fb.LPN.empty(len(lead))
        plan["hi"] = fb.LEADER_HI.empty(len(lead))
        plan["hi"]["valid_orders"] = self.mask_bits
        rows = [np.arange(first[b], ends[b]) for b in fol]
        plan["rows"] = np.concatenate(rows) if rows else np.zeros(0, dtype=int)
        plan["rel"] = fb.REL.empty(len(plan["rows"]))
        plan["rel"]["valid_orders"] = self.mask_bits
        if fol:
            plan["rel"]["neighbour_sysid"] = np.concatenate([self.nbr_ids[ids[b]] for b in fol])
        self._plans[tuple(ids)] = plan
        return plan

    def spec(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in SPEC_KEYS}

    def frames_in(self, i: int) -> int:
        """Frames in vehicle i's datagram of a step."""
        return (2 if i < self.n_leaders else len(self.nbr_ids[i])) + 1

    # -- checks (the observer's, before anything is handed over) ----------------------------

    def inbound_ok(self, allz: np.ndarray) -> bool:
        """The codec accepts every row of the stacked measurements (rows, orders, 3)."""
        return bool((np.abs(allz) <= self.limits).all())  # False for NaN too

    def outbound_ok(self, ref: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, p_diag) -> bool:
        """The codec accepts every setpoint and estimate (`codec.encode_setpoint`,
        `encode_state_estimate`): finite, within its limits, variances >= 0. (max and min
        propagate NaN, and a comparison with NaN is False.)"""
        var = p_diag[:, :2, :]
        lim = self._out_limits
        return bool(
            (np.abs(ref).max(axis=(0, 2)) <= lim).all()
            and np.abs(pos_m).max() <= lim[0]
            and np.abs(vel_m_s).max() <= lim[1]
            and var.min() >= 0.0
            and var.max() < np.inf
        )

    # -- framing --------------------------------------------------------------------------

    def inbound(
        self,
        t_us: int,
        step: int,
        allz: np.ndarray,
        ids: Sequence[int],
        seqs: Sequence[int],
        frame_json: FrameJson | None = None,
    ) -> list[tuple[int, bytes, list]]:
        """(sysid, datagram, decoded) of each vehicle in `ids` (agent indices, ascending)
        whose rows, stacked in `allz` (rows, orders, 3) in that order, are the step's
        measurements; `seqs[b]`: the sequence number of vehicle ids[b]'s first frame.
        `decoded`: with `frame_json`, its frames' (name, JSON) as `frame_json.datagram` would
        decode the datagram (from the records it was framed from), else []."""
        ids = [int(i) for i in ids]
        plan = self._plans.get(tuple(ids)) or self._plan(ids)
        counts, lead, fol, at, rows = (
            plan["counts"],
            plan["lead"],
            plan["fol"],
            plan["at"],
            plan["rows"],
        )
        full = fb.ned(fb.full_rows(allz, self.orders, 4))  # (rows, 4, 3)
        payloads: dict[int, list] = {}
        if lead:
            a = plan["lpn"].copy()
            a["time_boot_ms"] = t_us // 1000
            for ax, name in enumerate("xyz"):
                a[name] = full[at, 0, ax]
                a["v" + name] = full[at, 1, ax]
            h = plan["hi"].copy()
            h["time_usec"] = t_us
            h["acc_ned"], h["jerk_ned"] = full[at, 2], full[at, 3]
            pa, ph = fb.split(a), fb.split(h)
            ja, jh = _json(frame_json, fb.LPN, a), _json(frame_json, fb.LEADER_HI, h)
            for j, b in enumerate(lead):
                payloads[b] = [(fb.LPN, pa[j], ja[j]), (fb.LEADER_HI, ph[j], jh[j])]
        if fol:
            r = plan["rel"].copy()
            r["time_usec"] = t_us
            for o, name in enumerate(("pos_ned", "vel_ned", "acc_ned", "jerk_ned")):
                r[name] = full[rows, o]
            pr, jr = fb.split(r), _json(frame_json, fb.REL, r)
            k = 0
            for b in fol:
                payloads[b] = [(fb.REL, pr[j], jr[j]) for j in range(k, k + counts[b])]
                k += counts[b]
        ack = fb.ACK.empty(len(ids))
        ack["time_usec"], ack["step"] = t_us, step
        pk, jk = fb.split(ack), _json(frame_json, fb.ACK, ack)
        comp = self.vehicle_compid
        out = []
        for b, i in enumerate(ids):
            frames = [*payloads[b], (fb.ACK, pk[b], jk[b])]
            data = fb.frames([(lay, p) for lay, p, _ in frames], int(seqs[b]), i + 1, comp)
            out.append((i + 1, data, _decoded(frame_json, frames)))
        return out

    def outbound(
        self,
        t_us: int,
        step: int,
        ref: np.ndarray,
        pos_m: np.ndarray,
        vel_m_s: np.ndarray,
        p_diag: np.ndarray,
        seq: int,
        frame_json: FrameJson | None = None,
    ) -> list[tuple[int, bytes, list]]:
        """(sysid, datagram, decoded) to every vehicle: setpoint (ref (N, 5, 3)), own estimate
        (N, 3) with variances from p_diag (3, 4, N), the tick of step + 1; `seq`: the first
        frame's sequence number (the fusion center's, four frames a vehicle); `decoded` as
        `inbound`'s."""
        n = self.n
        p_var, v_var = p_diag[:, 0, :].T, p_diag[:, 1, :].T
        sp, hi = fb.setpoint_payloads(t_us, ref)
        od = fb.odometry_payloads(t_us, pos_m, vel_m_s, p_var, v_var)
        tick = fb.TICK.empty(n)
        tick["time_usec"], tick["step"], tick["dt_usec"] = t_us + self.dt_us, step + 1, self.dt_us
        tick["target_system"] = np.arange(1, n + 1)
        cols = [(fb.SET_TARGET, sp), (fb.SET_HI, hi), (fb.ODOMETRY, od), (fb.TICK, tick)]
        split = [(lay, fb.split(arr), _json(frame_json, lay, arr)) for lay, arr in cols]
        sysid, comp = self.gcs_sysid, self.gcs_compid
        out = []
        for i in range(n):
            frames = [(lay, p[i], j[i]) for lay, p, j in split]
            data = fb.frames([(lay, p) for lay, p, _ in frames], (seq + 4 * i) % 256, sysid, comp)
            out.append((i + 1, data, _decoded(frame_json, frames)))
        return out


def _json(frame_json: FrameJson | None, layout: Any, records: np.ndarray) -> Sequence:
    """Each record's decoded JSON, or Nones when nothing is decoded."""
    if frame_json is None:
        return [None] * len(records)
    return frame_json.records(layout.msgid, records)


def _decoded(frame_json: FrameJson | None, frames: list) -> list[tuple[str, bytes]]:
    return [] if frame_json is None else [(lay.name, j) for lay, _p, j in frames]
