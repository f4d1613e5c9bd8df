"""`EngineLogObserver`: the in-process engine's steps logged as the frames the SITL would send.

Per step k (t_us = k·Δt in µs), as in `gcs.sitl.fusion_process` and `vehicle_sim.process`:
- in, from vehicle i (sysid i + 1): [measurement frames…, MQS_TICK_ACK]; a leader's
  LOCAL_POSITION_NED + MQS_LEADER_HIGHER_ORDER, a follower's MQS_RELATIVE_STATE per
  in-neighbour in `scenario.graph.in_neighbours[i]` order;
- out, to vehicle i: [SET_POSITION_TARGET_LOCAL_NED, MQS_SETPOINT_HIGHER_ORDER, ODOMETRY,
  MQS_TICK of step k + 1]; before step 0 each vehicle gets [MQS_TICK of step 0].
Frames are encoded by `mavwire.codec` and packed by one pymavlink `MAVLink` per sender (sequence
numbers advance as on the wire; unsigned, as the in-process engine has no key). The estimate,
desired trajectory, truth and safety metrics (tracking error, smallest separation, fastest
rotor) of each step go to the `RunLog` too.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from estimator.formation import N_LEADERS
from gcs.engine import RunResult, StepData
from gcs.logbook import frame_batch as fb
from gcs.logbook.runlog import RunLog
from gcs.logbook.topics import Direction
from gcs.planning.trajectory import LeaderTrajectory
from gcs.scenario import Scenario
from mavwire import codec
from mavwire.domain import (
    LeaderMeasurement,
    RelativeMeasurement,
    Setpoint,
    StateEstimate,
    Tick,
    TickAck,
)
from mavwire.generated import mqs as mav
from mavwire.ids import GCS_COMPID, GCS_SYSID, VEHICLE_COMPID
from vehicle_sim.state import EULER


class EngineLogObserver:
    """A `gcs.engine.RunObserver` writing each step to `log`; call `finish(result)` at the end
    (closes the log with the result and the safety summary). `batch` frames a step's
    datagrams through `frame_batch` (the same bytes as `inbound`/`outbound`, much faster)."""

    def __init__(
        self,
        log: RunLog,
        scenario: Scenario,
        *,
        gcs_sysid: int = GCS_SYSID,
        gcs_compid: int = GCS_COMPID,
        log_truth: bool = True,
        batch: bool = True,
    ) -> None:
        self.log = log
        self.sc = scenario
        self.n = scenario.n_agents
        self.orders = tuple(scenario.measured_orders)
        self.dt_us = int(round(scenario.dt_s * 1e6))
        self.nbr_ids: list[tuple[int, ...]] = [
            tuple(j + 1 for j in nb) for nb in scenario.graph.in_neighbours
        ]
        self._vehicles = [
            mav.MAVLink(None, srcSystem=i + 1, srcComponent=VEHICLE_COMPID) for i in range(self.n)
        ]
        self._gcs = mav.MAVLink(None, srcSystem=gcs_sysid, srcComponent=gcs_compid)
        self.log_truth = log_truth
        self.batch = batch
        self.mask_bits = sum(1 << o for o in self.orders)
        self._started = False

    def _pack(self, link: mav.MAVLink, msgs: Sequence[mav.MAVLink_message]) -> bytes:
        # pymavlink advances the sequence number in send(), not in pack(): do it here, per frame
        parts = []
        for m in msgs:
            parts.append(m.pack(link))
            link.seq = (link.seq + 1) % 256
        return b"".join(parts)

    def inbound(self, i: int, t_us: int, step: int, z: np.ndarray) -> bytes:
        """Vehicle i's datagram of a step: its measurement z (n_orders, rows, 3) and the ack."""
        aid = i + 1
        if i < N_LEADERS:
            msgs = codec.encode_leader_measurement(
                LeaderMeasurement(aid, t_us, self.orders, z[:, 0, :])
            )
        else:
            msgs = [
                codec.encode_relative_measurement(
                    RelativeMeasurement(aid, j, t_us, self.orders, z[:, r, :])
                )
                for r, j in enumerate(self.nbr_ids[i])
            ]
        msgs.append(codec.encode_tick_ack(TickAck(aid, step, t_us)))
        return self._pack(self._vehicles[i], msgs)

    def outbound(self, i: int, t_us: int, step: int, data: StepData) -> bytes:
        """The fusion center's datagram to vehicle i: setpoint, own estimate, next tick."""
        aid = i + 1
        out = data.fusion
        msgs = codec.encode_setpoint(Setpoint(aid, t_us, out.ref[i]))
        msgs.append(
            codec.encode_state_estimate(
                StateEstimate(
                    aid,
                    t_us,
                    out.fb_pos_m[i],
                    out.fb_vel_m_s[i],
                    out.p_diag[:, 0, i],
                    out.p_diag[:, 1, i],
                )  # fmt: skip
            )
        )
        msgs.append(codec.encode_tick(Tick(step + 1, t_us + self.dt_us, self.dt_us, aid)))
        return self._pack(self._gcs, msgs)

    def _inbound_fast(self, t_us: int, step: int, meas: dict[int, np.ndarray]) -> dict:
        """`inbound`'s bytes of every vehicle with a measurement, through `frame_batch`, by
        agent index; a vehicle whose values the codec would refuse is left out (the caller
        takes `inbound` for it, which raises as before)."""
        ids = [i for i in range(self.n) if i in meas]
        if not ids:
            return {}
        # (rows, orders, 3) of every vehicle, stacked: leaders one row, followers one a neighbour
        zt = [meas[i].transpose(1, 0, 2) for i in ids]
        counts = [len(z) for z in zt]
        allz = np.concatenate(zt)
        good = (np.abs(allz) <= fb.order_limits(self.orders)).all(axis=(1, 2))
        full = fb.ned(fb.full_rows(allz, self.orders, 4))  # (rows, 4, 3)
        ends = np.cumsum(counts)
        first = ends - counts
        lead = [b for b, i in enumerate(ids) if i < N_LEADERS]
        fol = [b for b, i in enumerate(ids) if i >= N_LEADERS]
        payloads: dict[int, list] = {}
        if lead:
            at = first[lead]
            a = fb.LPN.empty(len(lead))
            a["time_boot_ms"] = t_us // 1000
            for ax, name in enumerate("xyz"):
                a[name] = full[at, 0, ax]
                a["v" + name] = full[at, 1, ax]
            h = fb.LEADER_HI.empty(len(lead))
            h["time_usec"], h["valid_orders"] = t_us, self.mask_bits
            h["acc_ned"], h["jerk_ned"] = full[at, 2], full[at, 3]
            pa, ph = fb.split(a), fb.split(h)
            for j, b in enumerate(lead):
                payloads[b] = [(fb.LPN, pa[j]), (fb.LEADER_HI, ph[j])]
        if fol:
            rows = np.concatenate([np.arange(first[b], ends[b]) for b in fol])
            r = fb.REL.empty(len(rows))
            r["time_usec"], r["valid_orders"] = t_us, self.mask_bits
            r["neighbour_sysid"] = np.concatenate([self.nbr_ids[ids[b]] for b in fol])
            for o, name in enumerate(("pos_ned", "vel_ned", "acc_ned", "jerk_ned")):
                r[name] = full[rows, o]
            pr = fb.split(r)
            k = 0
            for b in fol:
                payloads[b] = [(fb.REL, p) for p in pr[k : k + counts[b]]]
                k += counts[b]
        ack = fb.ACK.empty(len(ids))
        ack["time_usec"], ack["step"] = t_us, step
        pk = fb.split(ack)
        out = {}
        for b, i in enumerate(ids):
            if good[first[b] : ends[b]].all():
                link = self._vehicles[i]
                out[i] = self._framed(link, i + 1, VEHICLE_COMPID, [*payloads[b], (fb.ACK, pk[b])])
        return out

    def _outbound_fast(self, t_us: int, step: int, data: StepData) -> list[bytes] | None:
        """`outbound`'s bytes for every vehicle through `frame_batch`; None where the codec
        would refuse a value (then every vehicle takes `outbound`, in order)."""
        out = data.fusion
        p_var, v_var = out.p_diag[:, 0, :].T, out.p_diag[:, 1, :].T
        if not (
            fb.rows_ok(out.ref, range(5))
            and fb.rows_ok(np.stack([out.fb_pos_m, out.fb_vel_m_s], axis=1), (0, 1))
            and np.isfinite(p_var).all()
            and np.isfinite(v_var).all()
            and (p_var >= 0).all()
            and (v_var >= 0).all()
        ):
            return None
        sp, hi = fb.setpoint_payloads(t_us, out.ref)
        od = fb.odometry_payloads(t_us, out.fb_pos_m, out.fb_vel_m_s, p_var, v_var)
        tick = fb.TICK.empty(self.n)
        tick["time_usec"], tick["step"], tick["dt_usec"] = t_us + self.dt_us, step + 1, self.dt_us
        tick["target_system"] = np.arange(1, self.n + 1)
        cols = [(fb.SET_TARGET, sp), (fb.SET_HI, hi), (fb.ODOMETRY, od), (fb.TICK, tick)]
        split = [(lay, fb.split(arr)) for lay, arr in cols]
        gcs = self._gcs
        return [
            self._framed(gcs, gcs.srcSystem, gcs.srcComponent, [(lay, p[i]) for lay, p in split])
            for i in range(self.n)
        ]

    @staticmethod
    def _framed(link: mav.MAVLink, sysid: int, compid: int, payloads: list) -> bytes:
        parts = []
        for layout, payload in payloads:
            parts.append(fb.frame(layout, payload, link.seq, sysid, compid))
            link.seq = (link.seq + 1) % 256
        return b"".join(parts)

    def on_step(self, data: StepData) -> None:
        k = data.step
        t_us = k * self.dt_us
        t_ns = t_us * 1000
        log = self.log
        if not self._started:
            self._started = True
            for i in range(self.n):
                tick = codec.encode_tick(Tick(k, t_us, self.dt_us, i + 1))
                log.datagram(Direction.OUT, i + 1, self._pack(self._gcs, [tick]), t_ns)
        fast = self._inbound_fast(t_us, k, data.measurements) if self.batch else {}
        for i in range(self.n):
            z = data.measurements.get(i)
            if z is not None:
                dgram = fast.get(i) or self.inbound(i, t_us, k, z)
                log.datagram(Direction.IN, i + 1, dgram, t_ns)
        log.estimate(k, t_ns, data.fusion.estimate, data.fusion.p_diag)
        outs = self._outbound_fast(t_us, k, data) if self.batch else None
        for i in range(self.n):
            dgram = self.outbound(i, t_us, k, data) if outs is None else outs[i]
            log.datagram(Direction.OUT, i + 1, dgram, t_ns)
        log.desired(k, t_ns, data.desired, data.fusion.ref)
        if self.log_truth:
            self._truth(k, t_ns, data)

    def _truth(self, k: int, t_ns: int, data: StepData) -> None:
        self.log.swarm_step(
            k, t_ns, data.truth, data.desired, data.rotor_speed_rad_s, data.state[:, EULER]
        )

    def finish(self, result: object = None) -> None:
        """Close the log with the run's result (the engine's `RunResult`)."""
        self.log.close(result)


def run_logged(
    scenario: Scenario,
    trajectory: LeaderTrajectory,
    path: str | Path,
    *,
    argv: Sequence[str] = (),
    waypoints_m: np.ndarray | None = None,
    settle_s: float = 0.0,
    offload: bool = False,
    decode: Collection[str] | None = None,
    **run_kwargs: Any,
) -> RunResult:
    """`gcs.engine.run_mission` with its log written to the new file `path`; the `RunResult`.

    The log holds the run metadata and plan, every step (see `EngineLogObserver`) and, at the
    end, the result; an exception leaves a valid log marked aborted."""
    from gcs.engine import n_steps_for, run_mission
    from gcs.logbook.runinfo import RunInfo

    n_steps = n_steps_for(trajectory.total_time_s, scenario.dt_s, settle_s)
    info = RunInfo(scenario.source, scenario.text, scenario.seed, tuple(argv), "fast")
    with RunLog(path, offload=offload, decode=decode) as log:
        log.start(
            info,
            dt_s=scenario.dt_s,
            total_time_s=trajectory.total_time_s,
            settle_s=settle_s,
            n_steps=n_steps,
            waypoints_m=waypoints_m,
            noise_free=bool(run_kwargs.get("noise_free", False)),
        )
        observers = [*run_kwargs.pop("observers", ()), EngineLogObserver(log, scenario)]
        result = run_mission(
            scenario, trajectory, settle_s=settle_s, observers=observers, **run_kwargs
        )
        log.close(result)
    return result
