"""`EngineLogObserver`: the in-process engine's steps logged as the frames the SITL would send.

Per step k (t_us = k·Δt in µs), as in `gcs.sitl.fusion_process` and `vehicle_sim.process`:
- in, from vehicle i (sysid i + 1): [measurement frames…, MQS_TICK_ACK]; a leader's
  LOCAL_POSITION_NED + MQS_LEADER_HIGHER_ORDER, a follower's MQS_RELATIVE_STATE per
  in-neighbour in `scenario.graph.in_neighbours[i]` order;
- out, to vehicle i: [SET_POSITION_TARGET_LOCAL_NED, MQS_SETPOINT_HIGHER_ORDER, ODOMETRY,
  MQS_TICK of step k + 1]; before step 0 each vehicle gets [MQS_TICK of step 0].
Frames are those `mavwire.codec` encodes and pymavlink packs, one sender's sequence numbers
advancing as on the wire (unsigned, as the in-process engine has no key). With `batch` (the
default) the observer only checks the values as the codec would and hands the step's arrays
and each sender's first sequence number to the `RunLog`, which frames them
(`engine_frames.StepFramer`, the same bytes) where `frame_here` says: with
`run_logged(offload=True)` (what `mqs run --engine fast` does) the engine's process frames its
datagrams and decodes the inbound ones, and the writer's child process decodes the outbound
ones and writes (mcap's writer, chunking, compression), so the two share both cores
(bench/bench_engine_log.py); without `frame_here` the writer frames them too.
The estimate, desired trajectory, truth and safety metrics (tracking error, smallest
separation, fastest rotor) of each step go to the `RunLog` too.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from estimator.formation import N_LEADERS
from gcs.engine import RunResult, StepData
from gcs.errors import MqsError
from gcs.logbook.engine_frames import StepFramer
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

# offloaded, the engine may outrun its writer (~25 steps a batch, ~1 ms a step to write): 8
# batches waiting keep its memory flat and what a SIGKILL of the engine loses well under the
# last second of writing; the child always has work queued, so the wall time is unchanged
MAX_PENDING_BATCHES = 8
# offloaded, the engine's process frames both directions and decodes its inbound frames, the
# writer child decodes the outbound ones (from their bytes) and writes: each then takes about
# half of a logged step's CPU (measured: bench/bench_engine_log.py, README)
FRAME_HERE = (Direction.IN, Direction.OUT)
DECODE_HERE = (Direction.IN,)


def refuse_faults(scenario: Scenario) -> None:
    """The in-process engine's log frames each vehicle's measurements by the start's graph,
    which `[[faults]]` change: such a run is logged by the SITL (its log is the traffic)."""
    if scenario.faults:
        raise MqsError(
            f"{scenario.source}: an in-process run with [[faults]] is not logged (its frames "
            "would follow the start's in-neighbours, which the faults change); fly it with "
            "--engine sitl, whose log is the traffic itself, or add --no-log"
        )


class EngineLogObserver:
    """A `gcs.engine.RunObserver` writing each step to `log`; call `finish(result)` at the end
    (closes the log with the result and the safety summary). `batch` hands a step's arrays
    to the log, whose writer frames them (`engine_frames`: the same bytes as `inbound` /
    `outbound`, much faster, and off the engine's step when the log is offloaded)."""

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
        refuse_faults(scenario)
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
        self.framer = StepFramer(
            self.n, N_LEADERS, self.orders, self.nbr_ids, self.dt_us, gcs_sysid, gcs_compid,
            VEHICLE_COMPID,
        )  # fmt: skip
        self._frames_in = [self.framer.frames_in(i) for i in range(self.n)]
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

    def on_step(self, data: StepData) -> None:
        k = data.step
        t_us = k * self.dt_us
        t_ns = t_us * 1000
        log = self.log
        if not self._started:
            self._started = True
            if self.batch:
                log.engine_spec(self.framer.spec())
            for i in range(self.n):
                tick = codec.encode_tick(Tick(k, t_us, self.dt_us, i + 1))
                log.datagram(Direction.OUT, i + 1, self._pack(self._gcs, [tick]), t_ns)
        meas = data.measurements
        ids = [i for i in range(self.n) if i in meas]
        if not (self.batch and ids and self._ship_in(k, t_ns, ids, meas)):
            for i in ids:
                log.datagram(Direction.IN, i + 1, self.inbound(i, t_us, k, meas[i]), t_ns)
        out = data.fusion
        log.estimate(k, t_ns, out.estimate, out.p_diag)
        if self.batch and self.framer.outbound_ok(
            out.ref, out.fb_pos_m, out.fb_vel_m_s, out.p_diag
        ):
            gcs = self._gcs
            log.engine_frames_out(k, t_ns, out.ref, out.fb_pos_m, out.fb_vel_m_s, out.p_diag,
                                  gcs.seq)  # fmt: skip
            gcs.seq = (gcs.seq + 4 * self.n) % 256
        else:
            for i in range(self.n):
                log.datagram(Direction.OUT, i + 1, self.outbound(i, t_us, k, data), t_ns)
        log.desired(k, t_ns, data.desired, out.ref)
        if self.log_truth:
            self._truth(k, t_ns, data)

    def _ship_in(self, k: int, t_ns: int, ids: list[int], meas: dict[int, np.ndarray]) -> bool:
        """Hand the step's measurements to the log as arrays (the writer frames them); False
        if the codec would refuse a value (the caller then takes `inbound`, which raises)."""
        allz = np.concatenate([meas[i].transpose(1, 0, 2) for i in ids])  # (rows, orders, 3)
        if not self.framer.inbound_ok(allz):
            return False
        seqs = []
        for i in ids:
            link = self._vehicles[i]
            seqs.append(link.seq)
            link.seq = (link.seq + self._frames_in[i]) % 256
        self.log.engine_frames_in(k, t_ns, allz, ids, seqs)
        return True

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
    settle_s: float | None = None,
    offload: bool = False,
    decode: Collection[str] | None = None,
    logbook: Mapping[str, Any] | None = None,
    frame_here: Collection[Direction] | None = None,
    decode_here: Collection[Direction] | None = None,
    **run_kwargs: Any,
) -> RunResult:
    """`gcs.engine.run_mission` with its log written to the new file `path`; the `RunResult`.

    The log holds the run metadata and plan, every step (see `EngineLogObserver`) and, at the
    end, the result; an exception leaves a valid log marked aborted. `logbook`: keyword
    arguments for the writer (`Logbook`: compression, chunk_size, ...). `frame_here`: the
    directions whose datagrams are framed in this process and `decode_here` those decoded
    here too (`RunLog`); None: as `FRAME_HERE` and `DECODE_HERE` when offloaded, so that
    both cores share the work."""
    from gcs.engine import n_steps_for, run_mission
    from gcs.foxglove.scene import foxglove_scene
    from gcs.logbook.runinfo import RunInfo

    refuse_faults(scenario)
    if settle_s is None:
        settle_s = scenario.safety.settle_s
    n_steps = n_steps_for(trajectory.total_time_s, scenario.dt_s, settle_s)
    info = RunInfo(scenario.source, scenario.text, scenario.seed, tuple(argv), "fast")
    if frame_here is None:
        frame_here = FRAME_HERE if offload else ()
        decode_here = DECODE_HERE if offload and decode_here is None else decode_here
    with RunLog(
        path,
        offload=offload,
        decode=decode,
        max_pending=MAX_PENDING_BATCHES,
        frame_here=frame_here,
        decode_here=decode_here,
        **dict(logbook or {}),
    ) as log:
        log.start(
            info,
            dt_s=scenario.dt_s,
            total_time_s=trajectory.total_time_s,
            settle_s=settle_s,
            n_steps=n_steps,
            waypoints_m=waypoints_m,
            noise_free=bool(run_kwargs.get("noise_free", False)),
        )
        log.scene(foxglove_scene(scenario, trajectory))
        observers = [*run_kwargs.pop("observers", ()), EngineLogObserver(log, scenario)]
        result = run_mission(
            scenario, trajectory, settle_s=settle_s, observers=observers, **run_kwargs
        )
        log.close(result)
    return result
