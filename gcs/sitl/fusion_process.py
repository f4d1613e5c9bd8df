"""The fusion-center process: one UDP port for the whole swarm, the shared filter.

Two clocks. Lockstep (default, deterministic): per step k it gathers every vehicle's
measurement datagram of step k (each ends with MQS_TICK_ACK), puts the rows that arrived into
the filter (`gcs.fusion.FusionCenter`, the same object the in-process engine runs), and
answers every vehicle with its setpoint, its own estimate (ODOMETRY) and the tick of step k+1.
A vehicle silent for `step_timeout_s` is marked lost; the run goes on with the rows that
still arrive.

Real time (`clock="realtime"`): the loop of `gcs.sitl.realtime` steps on the wall clock ×
speed-up and filters whatever arrived for the current step; vehicles free-run.

Ground truth reaches this process only on a separate evaluation channel, which the filter
never reads: the evaluation port (`truth_log`), or in a lockstep run on one host the vehicles'
shared-memory truth board (`mavwire.truth_board`); it feeds the safety monitors and the log,
as an observer of the run.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs.engine import (
    RunResult,
    RunSeries,
    estimation_error_summary,
    monitor_block,
    n_steps_for,
)
from gcs.engine_faults import FaultSchedule
from gcs.errors import MqsError, RunStopped
from gcs.fusion import FusionCenter, FusionOutput, escaped_agent
from gcs.latency import DelayLine, delay_steps, measurements_by_agent
from gcs.planning.trajectory import LeaderTrajectory
from gcs.safety import (
    SafetyMonitor,
    certificate_margin_m,
    reference_min_distance_m,
)
from gcs.scenario import Scenario
from gcs.sitl import refuse_for_clock
from gcs.sitl.realtime import (
    OVERRUN_POLICIES,
    OVERRUN_STEPS,
    Overrun,
    fill_gaps,
    run_realtime,
)
from gcs.sitl.step_kernels import ACKED, FRAMES, HEARD, KINDS, STATUSTEXT, take_batch
from gcs.sitl.step_traffic import StepDatagrams, StepInbox, batch_inbounds, row_message
from mavwire import codec
from mavwire import frame_kernels as fk
from mavwire.clock import RealTimeClock
from mavwire.domain import LeaderMeasurement, Neighbours, RelativeMeasurement, SimSpeedup, Tick
from mavwire.endpoint import UdpEndpoint
from mavwire.faults import FaultyEndpoint, LinkFaultPlan, faulty
from mavwire.ids import GCS_COMPID, GCS_SYSID
from mavwire.link import REJECTIONS, Link, PeerStats, RawBatch
from mavwire.profiling import profiled
from mavwire.signing import SigningKey
from mavwire.status import diverged_step

CLOCKS = ("lockstep", "realtime")
# lockstep: queued datagrams are parsed once nothing more came for this long (s), so a step
# with a silent vehicle (dead, diverged, its neighbour's truth late) is not held to its
# retransmission for what already arrived
QUEUE_QUIET_S = 0.002
# Lockstep: a tick not acknowledged within this (wall s) is sent again, so a lost tick,
# setpoint or acknowledgement costs wall time, never the run (the vehicle answers a repeated
# tick with a bare acknowledgement; a lost measurement stays lost). With faults on it is short
# (plus the links' own delays), on clean loopback long (only a stalled process needs it).
RETRANSMIT_FAULTY_S = 0.03
RETRANSMIT_CLEAN_S = 1.0
# Lockstep: after a vehicle reported its divergence, how long (wall s) the others may take to
# report theirs of the same step (the lowest agent id is the run's `diverged` violation)
DIVERGED_GRACE_S = 0.5


def _layout(values: np.ndarray) -> np.ndarray:
    """A measurement's (orders, 3 axes) values laid out as the filter's y is: (axes, orders, 1)."""
    return values[:, None, :].transpose(2, 0, 1)


class SitlConfigError(MqsError, ValueError):
    """A fusion-center process setting is not valid (clock, speed-up, timeouts)."""


@dataclass
class LinkState:
    """What the fusion center knows of one vehicle's link (wall times from time.monotonic)."""

    agent_id: int
    last_heard_wall_s: float = 0.0
    first_heard_wall_s: float | None = None
    datagrams: int = 0
    frames: int = 0  # accepted frames from this vehicle on the swarm port
    steps_acked: int = 0
    steps_missed: int = 0
    lost_at_step: int | None = None
    # real time: measurement frames by arrival against the step being filtered
    on_time: int = 0  # for the step being filtered
    early: int = 0  # for a later step, kept until that step (a slow fusion center)
    late: int = 0  # for a step already filtered and out of the history: not applied
    late_applied: int = 0  # real time: for a step already filtered, filtered there now
    age_count: int = 0  # real time: measurements timed on arrival (sim time since taken)
    age_sum_us: int = 0
    age_max_us: int | None = None
    duplicate: int = 0  # a row already in for its step: applied once
    steps_incomplete: int = 0  # steps filtered without every row of this vehicle
    wrong_orders: int = 0  # measured orders other than the scenario's
    retransmits: int = 0  # lockstep: ticks sent again (no acknowledgement in time)
    diverged_at_step: int | None = None  # the vehicle reported its divergence at this step
    # [first step silent, step heard again or None]: each time its link went silent
    silences: list = field(default_factory=list)

    def go_silent(self, k: int) -> None:
        """Silent (not waited for) from step k on."""
        self.lost_at_step = k
        self.silences.append([k, None])

    def back(self, k: int) -> None:
        """Heard again at step k: waited for again (lockstep) from the next step."""
        self.lost_at_step = None
        self.silences[-1][1] = k

    def heard(self, now: float) -> None:
        if self.first_heard_wall_s is None:
            self.first_heard_wall_s = now
        self.last_heard_wall_s = now


@dataclass
class SitlRun:
    """The fusion center's record of a lockstep run (estimates and setpoints per step, and the
    evaluation truth) plus per-vehicle link state."""

    result: RunResult
    estimates: np.ndarray  # (K, 3, 4, N)
    setpoints: np.ndarray  # (K, N, 5, 3)
    truth: np.ndarray  # (K, N, 4, 3), NaN where a truth frame never came
    links: dict[int, LinkState] = field(default_factory=dict)
    peer_stats: dict[str, PeerStats] = field(default_factory=dict)
    link_report: dict[int, dict] = field(default_factory=dict)  # JSON-ready, see link_report()
    clock: str = "lockstep"
    sends_skipped: int = 0  # real time: steps whose setpoints were not sent (catching up)
    truth_gaps: int = 0  # real time: evaluation truth rows filled from the previous step
    step_wall_s: np.ndarray | None = None  # wall time of each step's loop iteration
    link_faults: dict | None = None  # the plan's specs and what the downlink injected
    lost: list[int] = field(default_factory=list)  # agent ids lost (link silent, or declared)
    overrun: dict | None = None  # real time: falling behind the clock, and what was done

    def step_latency_ms(self) -> dict[str, float] | None:
        """Percentiles of the per-step wall time (ms): lockstep's full round trip per step."""
        if self.step_wall_s is None or not len(self.step_wall_s):
            return None
        q = np.percentile(self.step_wall_s * 1e3, [50, 90, 99])
        top = float(self.step_wall_s.max() * 1e3)
        return {"p50": float(q[0]), "p90": float(q[1]), "p99": float(q[2]), "max": top}


class FusionCenterProcess:
    """Owns the sockets and the loop; `run()` flies the mission in lockstep."""

    def __init__(
        self,
        scenario: Scenario,
        trajectory: LeaderTrajectory,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        truth_log_port: int = 0,
        truth_log: tuple[str, int] | None = None,
        key: SigningKey | None = None,
        settle_s: float = 0.0,
        connect_timeout_s: float = 60.0,
        step_timeout_s: float = 30.0,
        observer: Callable[[str, bytes, tuple], None] | None = None,
        on_reject: Callable[[bytes, tuple, dict[str, int]], None] | None = None,
        step_observer: Callable[[int, Any], None] | None = None,
        clock: str = "lockstep",
        speedup: float = 1.0,
        link_faults: LinkFaultPlan | None = None,
        truth_board: str | None = None,
        on_overrun: str = "slow",
        overrun_steps: int = OVERRUN_STEPS,
        retransmit_s: float | None = None,
        placement: Callable[[list[int]], str] | None = None,
    ) -> None:
        """``truth_log``: the evaluation port's bind address (default ``host``:
        ``truth_log_port``). ``retransmit_s``: lockstep, a tick not acknowledged within this is
        sent again (default: RETRANSMIT_CLEAN_S, or with link faults on RETRANSMIT_FAULTY_S
        plus their delays). ``placement``: names where agents run, for the message about
        vehicles that never connected (a manifest's `describe`)."""
        refuse_for_clock(scenario, clock)
        if retransmit_s is not None and not 0 < retransmit_s < float("inf"):
            raise SitlConfigError(f"retransmit_s={retransmit_s!r}; valid: a finite number > 0")
        self.placement = placement
        if on_overrun not in OVERRUN_POLICIES:
            raise SitlConfigError(f"on_overrun={on_overrun!r}; valid: {OVERRUN_POLICIES}")
        if not (isinstance(overrun_steps, int) and overrun_steps >= 1):
            raise SitlConfigError(f"overrun_steps={overrun_steps!r}; valid: an integer >= 1")
        self.overrun = Overrun(on_overrun, overrun_steps, scenario.dt_s)
        self.rt_clock: RealTimeClock | None = None
        if clock not in CLOCKS:
            raise SitlConfigError(f"clock={clock!r}; valid: {CLOCKS}")
        if not (isinstance(speedup, int | float) and 0 < speedup < float("inf")):
            raise SitlConfigError(f"speedup={speedup!r}; valid: a finite number > 0")
        if clock == "lockstep" and speedup != 1.0:
            raise SitlConfigError(f"speedup={speedup!r} needs clock='realtime' (lockstep: 1)")
        self.clock = clock
        self.speedup = float(speedup)
        self.step_wall_s = np.zeros(n_steps_for(trajectory.total_time_s, scenario.dt_s, settle_s))
        self.sends_skipped = 0
        self.sc = scenario
        self.step_observer = step_observer  # (k, FusionOutput) after each filter step (a log)
        self.current_step = 0  # the step being gathered or answered (sim time of log records)
        self.traj = trajectory
        self.n = scenario.n_agents
        self.n_steps = n_steps_for(trajectory.total_time_s, scenario.dt_s, settle_s)
        self.dt_us = int(round(scenario.dt_s * 1e6))
        self.fault_plan = link_faults or LinkFaultPlan()
        endpoint = faulty(UdpEndpoint(host, port), self.fault_plan.downlink())
        # only the run's vehicles are heard: anyone else's frames are refused ("foreign")
        vehicles = range(1, self.n + 1)
        self.link = Link(
            endpoint, GCS_SYSID, GCS_COMPID, key, observer=observer, on_reject=on_reject,
            accept_sysids=vehicles,
        )  # fmt: skip
        self.retransmit_s = RETRANSMIT_CLEAN_S
        if self.fault_plan.active:
            self.retransmit_s = RETRANSMIT_FAULTY_S + 2 * self.fault_plan.max_delay_s()
        if retransmit_s is not None:
            self.retransmit_s = float(retransmit_s)
        # agent id -> the last tick datagram: its messages, or its `StepDatagrams` row
        self._last_tick: dict[int, list | np.ndarray] = {}
        self.truth_link = Link(
            UdpEndpoint(*(truth_log or (host, truth_log_port))), GCS_SYSID, GCS_COMPID + 1, key,
            accept_sysids=vehicles,
        )  # fmt: skip
        self.connect_timeout_s = connect_timeout_s
        self.step_timeout_s = step_timeout_s
        # real time: a measurement that arrives after its step was filtered is filtered at
        # its own step (the history's re-run), unless the scenario says not to compensate;
        # lockstep with [latency]: the links' delays in whole steps, as the engine has them
        lat = scenario.latency
        history = lat.fusion_history_steps(scenario.dt_s, realtime=clock == "realtime")
        self.fusion = FusionCenter(scenario, trajectory, self.n_steps, history_steps=history)
        self.line: DelayLine | None = None
        if clock == "lockstep" and lat.active:
            h = np.asarray(scenario.formation.H)
            start = np.einsum("nl,kal->kna", h, self.fusion.lead_all[:1, :, 0, :])[0]
            delays = delay_steps(lat, scenario.dt_s, scenario.seed, self.n_steps, self.n)
            self.line = DelayLine(lat, delays, start, scenario.dt_s)
        self._datagrams = StepDatagrams()
        self._use_graph()
        # [[faults]]: the link cuts this process plays (a vehicle_loss is the vehicle's own)
        self.schedule = FaultSchedule(scenario, self.n_steps)
        graph = scenario.graph
        # what each vehicle was last told of its neighbours (MQS_NEIGHBOURS), agent ids
        self.told = {i + 1: _neighbour_ids(graph, i) for i in range(self.n)}
        # the last answer each vehicle got, and its step: a vehicle that gets none (cut off,
        # taken back but not yet measured) is sent it again with each tick, and carries it
        self.answer_step = np.full(self.n, -1, dtype=np.int64)
        self.answer_ref = np.zeros((self.n, 5, 3))
        self.answer_pos = np.zeros((self.n, 3))
        self.answer_vel = np.zeros((self.n, 3))
        self.answer_var = np.ones((3, 4, self.n))
        self._untold: set[int] = set()  # vehicles whose neighbours changed, not yet told
        self._live_flags = np.zeros(self.n + 1, dtype=bool)
        self._counts = np.zeros((4, self.n + 1), dtype=np.int64)  # per step, see _close_step
        self.links = {i: LinkState(i) for i in range(1, self.n + 1)}
        self.truth = np.full((self.n_steps, self.n, 4, 3), np.nan)
        self.steps_run = self.n_steps  # lockstep: fewer when a vehicle diverged
        self.any_diverged = False  # a vehicle reported its divergence (see `diverged`)
        self.w2 = np.full((self.n_steps, self.n, 4), np.nan)
        self.board = None
        if truth_board is not None:
            if clock != "lockstep":
                raise SitlConfigError(
                    f"truth_board={truth_board!r} needs clock='lockstep', got {clock!r}"
                )
            from mavwire.truth_board import TruthBoard
            from mavwire.truth_board import precompile as board_precompile

            self.board = TruthBoard(truth_board, self.n)
            board_precompile()  # its read loaded before step 0
        fk.precompile()  # load the framing kernels now, not inside step 0 while all wait

    def _use_graph(self) -> None:
        """The fusion center's graph (re-selected after a loss or rejoin) into the inbox's
        edge table and the rows' owners."""
        fusion = self.fusion
        self._graph = fusion.graph
        self.edge_row = fusion.edge_row
        self._inbox = StepInbox(self.edge_row, self.sc.measured_orders)
        # the agent id each C0 row belongs to (a step's incomplete vehicles at once)
        self._row_agent = np.zeros(fusion.n_rows, dtype=np.int64)
        for a, rows in enumerate(fusion.rows):
            self._row_agent[rows] = a + 1

    def regraphed(self) -> None:
        """The fusion center re-selected its graph: the inbox follows it, and every vehicle
        whose neighbours changed is to be told (`_neighbour_frames`)."""
        self._use_graph()
        g, alive = self.fusion.graph, self.fusion.alive
        self._untold = {
            i for i in self.links if alive[i - 1] and _neighbour_ids(g, i - 1) != self.told[i]
        }  # a lost vehicle is told when it is taken back (the graph changes again then)

    @property
    def port(self) -> int:
        return self.link.endpoint.port

    @property
    def truth_log_port(self) -> int:
        return self.truth_link.endpoint.port

    def close(self) -> None:
        self.link.close()
        self.truth_link.close()
        if self.board is not None:
            self.board.close()

    # --- evaluation channel ----------------------------------------------------------------

    def _drain_truth(self, max_datagrams: int | None = None) -> None:
        """Read the evaluation port; real time reads at most ``max_datagrams`` per call, so
        that evaluation never starves the filter (what overflows is a counted truth gap)."""
        queued = self.truth_link.endpoint.recv_all(max_datagrams or 10_000)
        frames = [f for data, addr in queued for f in self.truth_link.parse_datagram(data, addr)]
        for inbound in frames:
            kind = inbound.msg.get_type()
            i = inbound.sysid - 1
            if not 0 <= i < self.n:
                continue
            if kind == "MQS_TRUTH":
                t = codec.decode_truth(inbound.msg)
                k = t.t_us // self.dt_us
                if 0 <= k < self.n_steps:
                    self.truth[k, i] = t.derivs
            elif kind == "ACTUATOR_OUTPUT_STATUS":
                k = inbound.msg.time_usec // self.dt_us
                if 0 <= k < self.n_steps:
                    self.w2[k, i] = inbound.msg.actuator[:4]

    def _read_board(self, k: int) -> None:
        """Lockstep with a truth board: every vehicle's slot of step k (its truth of step k and
        the ω² of step k − 1), complete once the vehicle acknowledged step k."""
        self.board.read_step_into(k, self.dt_us, self.truth, self.w2)

    # --- the lockstep loop -----------------------------------------------------------------

    def wait_for_vehicles(self) -> None:
        """Block until every vehicle's HEARTBEAT arrived (their addresses are then known).

        Gives up once no new vehicle announced itself for ``connect_timeout_s``: a large swarm
        on a loaded machine takes minutes to start (each vehicle loads its compiled kernels
        before it announces itself), but it keeps making progress; a missing one does not."""
        deadline = time.monotonic() + self.connect_timeout_s
        heard: set[int] = set()
        while heard != set(self.links):
            left = deadline - time.monotonic()
            if left <= 0:
                missing = sorted(set(self.links) - heard)
                refused = self.link.stats()  # frames that came but were not accepted: why
                why = (
                    f"; {refused.bad_signature} frames failed the signature check: do the "
                    "vehicles use this run's key?"
                    if refused.bad_signature
                    else f"; {refused.unsigned} unsigned frames were refused: give the vehicles "
                    "this run's key, or every process --no-signing"
                    if refused.unsigned
                    else ""
                )
                who = missing if self.placement is None else self.placement(missing)
                raise RunStopped(
                    f"vehicles {who} never connected: they sent no HEARTBEAT within "
                    f"{self.connect_timeout_s:g} s of the last one that did ({len(heard)} of "
                    f"{self.n} did){why}"
                )
            self.link.wait(min(left, 0.1))
            frames = self.link.receive()
            self.note_heard(frames)
            for inbound in frames:
                if inbound.msg.get_type() == "HEARTBEAT" and inbound.sysid in self.links:
                    if inbound.sysid not in heard:
                        deadline = time.monotonic() + self.connect_timeout_s
                    heard.add(inbound.sysid)

    def note_heard(self, frames) -> None:
        """Count accepted frames per vehicle and when it was last heard; note a vehicle's
        report that it diverged."""
        now = time.monotonic()
        for inbound in frames:
            ls = self.links.get(inbound.sysid)
            if ls is not None:
                ls.frames += 1
                ls.heard(now)
                if inbound.msg.get_type() == "STATUSTEXT":
                    self._note_status(ls, inbound.msg)

    def _note_status(self, ls: LinkState, msg) -> None:
        """A STATUSTEXT from a vehicle: its first divergence report is noted."""
        if ls.diverged_at_step is None:
            ls.diverged_at_step = diverged_step(msg)
            self.any_diverged = self.any_diverged or ls.diverged_at_step is not None

    @property
    def diverged(self) -> dict[int, int]:
        """Agent id -> step, for every vehicle that reported its divergence."""
        return {
            i: ls.diverged_at_step
            for i, ls in self.links.items()
            if ls.diverged_at_step is not None
        }

    def _send_tick(self, agent_id: int, k: int, extra: list) -> None:
        tick = codec.encode_tick_payload(Tick(k, k * self.dt_us, self.dt_us, agent_id))
        msgs = self._last_tick[agent_id] = [*extra, tick]
        self.link.send_to(agent_id, msgs)

    def _send_rows(self, agent_id: int, payloads: np.ndarray) -> None:
        """Vehicle ``agent_id``'s datagram of the step (its row of `StepDatagrams`), framed
        in one call; kept for a retransmission (framed anew: new sequence numbers and
        signing timestamps, as a repeated tick always had)."""
        addr = self.link.address_of(agent_id)
        if addr is None:
            self.link.send_to(agent_id, [])  # no frame from it yet: the link says so
        rows = self._datagrams
        self._last_tick[agent_id] = payloads
        self.link.send_payloads(rows.msgids, payloads, rows.offsets, addr)

    def _send_all_rows(self, ids: list[int], flat: np.ndarray) -> None:
        """`_send_rows` of each vehicle's row in turn (the same bytes), framed in one call."""
        link, last = self.link, self._last_tick
        addrs = [link.address_of(i) for i in ids]
        if None in addrs:  # no frame from one yet: the link says so, frame by frame
            for i, payloads in zip(ids, flat, strict=True):
                self._send_rows(i, payloads)
            return
        rows = self._datagrams
        data, ends = link.pack_rows(rows.msgids, flat, rows.offsets)
        for i, payloads in zip(ids, flat, strict=True):
            last[i] = payloads
        link.send_rows(data, ends, addrs)

    def _retransmit(self, agent_ids) -> None:
        """The last tick datagram again, to vehicles that have not acknowledged it."""
        for i in agent_ids:
            self.links[i].retransmits += 1
            last = self._last_tick[i]
            if type(last) is list:
                self.link.send_to(i, last)
            else:
                self._send_rows(i, last)

    def _gather(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Measurements of step k until every live vehicle acked it (or the step times out).

        Datagrams are queued as they come until every vehicle still waited for has sent one
        from its address (each sends one a step), then parsed, counted, acknowledged and
        decoded as one batch (`_take`). What is queued is taken too when nothing more came
        for `QUEUE_QUIET_S` (a vehicle that will not answer soon, a divergence report), before
        a retransmission or the step's timeout, and before the step ends, so that no datagram
        received is left unparsed. They are placed at the step's end, in arrival order
        (`gcs.sitl.step_traffic`)."""
        for i in np.flatnonzero(self.schedule.dead(k)).tolist():
            ls = self.links[i + 1]  # a [[faults]] vehicle_loss: its process dies at its step
            if ls.lost_at_step is None:
                ls.steps_missed += 1
                ls.go_silent(k)
        live = [i for i, ls in self.links.items() if ls.lost_at_step is None]
        waiting = set(live)
        self._inbox.clear()
        link = self.link
        now = time.monotonic()
        deadline = now + self.step_timeout_s
        resend_at = now + self.retransmit_s
        queued: list[tuple[bytes, tuple]] = []
        quiet = False  # nothing came within QUEUE_QUIET_S while datagrams were queued
        while waiting:
            now = time.monotonic()
            left = deadline - now
            due = left <= 0 or now >= resend_at
            if queued and (due or quiet or self._all_sent(queued, waiting)):
                self._take(link.parse_batch(queued), k, waiting)
                queued, quiet = [], False
                continue
            if left <= 0:
                for i in waiting if not self.any_diverged else ():
                    ls = self.links[i]
                    ls.steps_missed += 1
                    ls.go_silent(k)
                break
            if now >= resend_at:
                self._retransmit(self._unexplained(waiting))
                resend_at = now + self.retransmit_s
            wait_s = min(left, resend_at - now)
            if link.wait(min(wait_s, QUEUE_QUIET_S) if queued else wait_s):
                queued += link.endpoint.recv_all()
            else:
                quiet = bool(queued)
            if self.any_diverged:
                # the run ends at this step: wait only a moment for the others' reports
                # (a follower of the diverged vehicle would wait for its truth in vain)
                waiting -= self.diverged.keys()
                deadline = min(deadline, time.monotonic() + DIVERGED_GRACE_S)
                if time.monotonic() >= deadline:
                    break
        if queued:  # the loop ended on a divergence: what came meanwhile is still taken
            self._take(link.parse_batch(queued), k, waiting)
        self.acked = [i for i in live if i not in waiting]
        return self._close_step(k, live)

    def _unexplained(self, waiting: set[int]) -> list[int]:
        """The vehicles of ``waiting`` to send their tick again: all but those downstream
        (along in-neighbour edges) of a waiting vehicle whose own in-neighbours all answered.
        A follower waits for its in-neighbours' truth before it answers, so one lost tick
        holds up everyone that measures its vehicle, directly or not: sending them theirs
        again would only make them answer twice. Each lost datagram then costs one
        retransmission, and a chain of waits with no such start (a cycle) gets all of its."""
        ins = self._graph.in_neighbours
        roots = [i for i in waiting if not any(j + 1 in waiting for j in ins[i - 1])]
        held: set[int] = set()
        todo = list(roots)
        while todo:
            j = todo.pop()
            for i in waiting:
                if i not in held and i not in roots and j - 1 in ins[i - 1]:
                    held.add(i)
                    todo.append(i)
        return sorted(waiting - held)

    def _all_sent(self, queued: list[tuple[bytes, tuple]], waiting: set[int]) -> bool:
        """Whether a datagram from the address of every vehicle in ``waiting`` is queued
        (True too when one's address is not known yet: then only parsing tells)."""
        senders = {addr for _, addr in queued}
        for i in waiting:
            addr = self.link.address_of(i)
            if addr is None:
                return True
            if addr not in senders:
                return False
        return True

    def _close_step(self, k: int, live: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Step k's gathered measurements placed into a fresh (y, mask), counted per vehicle;
        a vehicle of ``live`` with a row missing ran the step incomplete."""
        y, mask = self.fusion.empty_measurements()
        inbox, links, counts = self._inbox, self.links, self._counts
        flags = self._live_flags
        flags[:] = False
        flags[live] = True
        inbox.place(y, mask, k * self.dt_us, self._row_agent, flags, counts)
        rows = zip(*counts.tolist(), strict=True)
        next(rows)  # agent id 0: none
        for ls, (a, b, c, d) in zip(links.values(), rows, strict=True):
            if a or b or c or d:
                ls.on_time += a
                ls.late += b
                ls.duplicate += c
                ls.steps_incomplete += d
        for i, c in inbox.wrong_orders.items():
            links[i].wrong_orders += c
        return y, mask

    def _take(self, batch: RawBatch, k: int, waiting: set[int]) -> None:
        """One batch of step k's datagrams: frames counted per vehicle, acknowledgements of
        step k taken off ``waiting``, measurements decoded into the step's inbox (placed at
        its end). A batch the fast path cannot take as `decode_inbound` would goes through it
        whole."""
        inbox = self._inbox
        inbox.reserve(batch)
        table = batch.table
        plain, n, n_refused, n_heard, n_acked, n_status = take_batch(
            table, batch.payloads, self.n, k, inbox
        )
        if batch.slow or not plain:
            inbound = batch_inbounds(batch)
            self.note_heard(inbound)
            for ack in inbox.exact(inbound, self.links):
                self._ack(ack.agent_id, ack.step, k, waiting)
            return
        inbox.took(batch, n, n_refused)
        scratch, links = inbox.scratch, self.links
        now = time.monotonic()
        heard = scratch[HEARD, :n_heard].tolist()
        for i, c in zip(heard, scratch[FRAMES, :n_heard].tolist(), strict=True):
            ls = links[i]
            ls.frames += c
            ls.heard(now)
        if n_status:
            kinds = scratch[KINDS, : len(table)]
            for r in np.flatnonzero(kinds == STATUSTEXT).tolist():
                self._note_status(links[int(table[r, fk.SYSID])], row_message(batch, r))
        for i in scratch[ACKED, :n_acked].tolist():
            links[i].steps_acked += i in waiting
            waiting.discard(i)

    def _ack(self, agent_id: int, step: int, k: int, waiting: set[int]) -> None:
        """Vehicle ``agent_id`` acknowledged ``step``: one of step k counts once."""
        if step == k:
            self.links[agent_id].steps_acked += agent_id in waiting
            waiting.discard(agent_id)

    def measurement_rows(self, obj) -> tuple[np.ndarray | slice, np.ndarray] | None:
        """The C0 rows a measurement fills and its values laid out for them, (3 axes, orders,
        rows); None if it fills none (not a measurement, or a sender or edge the graph lacks)."""
        if isinstance(obj, LeaderMeasurement):
            i = obj.agent_id - 1
            if i >= 3:
                return None
            rows = self.fusion.rows[i]
        elif isinstance(obj, RelativeMeasurement):
            row = self.edge_row.get((obj.agent_id - 1, obj.neighbour_id - 1))
            if row is None:
                return None
            rows = slice(row, row + 1)  # one row: basic indexing, cheaper than an index array
        else:
            return None
        return rows, _layout(obj.values)

    def send_step(
        self,
        k: int,
        out,
        *,
        tick: bool,
        clock_step: int | None = None,
        speedup: float | None = None,
    ) -> None:
        """Every vehicle's setpoint and own estimate of step k, one datagram each; lockstep
        appends MQS_TICK(k+1) and skips lost vehicles. Real time appends MQS_TICK(clock_step)
        (the step the fusion center's clock is in), so that a vehicle whose clock lags can
        catch up."""
        t_us = k * self.dt_us
        ids = self._receivers(tick)
        if tick:  # every vehicle's datagram as one record array, all framed in one call
            rows = self._datagrams.records(k, self.dt_us, ids, out, k + 1)
            if rows is not None:
                self._send_all_rows(ids, rows.view(np.uint8).reshape(len(ids), -1))
                return
            for i, frames in self._bundles(t_us, ids, out.ref, out.fb_pos_m, out.fb_vel_m_s,
                                           out.p_diag):  # fmt: skip
                self._send_tick(i, k + 1, frames)  # tick n_steps only flushes the last step
        else:  # real time: a vehicle taken back is answered once its measurement is in
            answered = self.fusion.answered
            for i in ids:  # taken back, not yet answered: only its neighbours
                if not answered[i - 1] and self.fusion.alive[i - 1] and i in self._untold:
                    self.link.send_to(i, self._neighbour_frames(k, i))
            ids = [i for i in ids if answered[i - 1]]
            for i, frames in self._answers(k, out, ids, clock_step, speedup):
                if i in self._untold:
                    frames += self._neighbour_frames(k, i)
                self.link.send_to(i, frames)

    def _bundles(self, t_us, ids, ref, pos_m, vel_m_s, p_diag) -> list[tuple[int, list]]:
        """Each of vehicles `ids`' frames of an answer stamped t_us (setpoint, its companion,
        ODOMETRY with its variances), from arrays over every agent."""
        a = [i - 1 for i in ids]
        var = p_diag[:, :, a].transpose(2, 1, 0)  # (K, order, axis)
        bundles = codec.encode_swarm_step_payloads(
            t_us, ids, ref[a], pos_m[a], vel_m_s[a], var[:, 0], var[:, 1]
        )
        return list(zip(ids, bundles, strict=True))

    def warm_up_answers(self) -> None:
        """Encode and frame one real-time answer for every vehicle, as `send_step` does, and
        send none: the first pass through the codec's and the link's paths costs tens of ms
        (compiled code loading for these array layouts), and at step 0 of a real-time run
        that would be tens of steps behind the clock at once."""
        n, z = self.n, np.zeros
        out = FusionOutput(0, 0.0, z((3, 4, n)), np.ones((3, 4, n)), z((n, 5, 3)), z((n, 3)),
                           z((n, 3)), z((3, 5, 3)))  # fmt: skip
        for _agent, frames in self._answers(0, out, list(self.links), 0, self.speedup):
            self.link.pack_unsent(frames)

    def _answers(
        self, k: int, out, ids: list[int], clock_step: int | None, speedup: float | None
    ) -> list[tuple[int, list]]:
        """Real time: each vehicle's frames of step k's answer (setpoint, its companion,
        ODOMETRY), with PARAM_SET SIM_SPEEDUP while the clock slows and the clock's MQS_TICK."""
        answers = self._bundles(
            k * self.dt_us, ids, out.ref, out.fb_pos_m, out.fb_vel_m_s, out.p_diag
        )
        for i, frames in answers:
            if speedup is not None:  # the clock slowed down: the vehicles follow it
                frames.append(codec.encode_sim_speedup(SimSpeedup(i, speedup)))
            if clock_step is not None:
                beacon = Tick(clock_step, clock_step * self.dt_us, self.dt_us, i)
                frames.append(codec.encode_tick(beacon))
        return answers

    def _send_delayed(self, k: int, out: FusionOutput) -> None:
        """Lockstep with [latency]: step k's answers go onto the downlinks, and every vehicle
        gets, with MQS_TICK(k + 1), the newest answer its link has delivered by step k,
        stamped with the step it is valid for (it carries it to now itself)."""
        line = self.line
        line.send_down(k, out.ref, out.fb_pos_m, out.fb_vel_m_s, out.p_diag)
        line.deliver_down(k)
        ids = self._receivers(True)
        for j in sorted({int(line.valid_step[i - 1]) for i in ids}):
            group = [i for i in ids if line.valid_step[i - 1] == j]
            answers = self._bundles(
                j * self.dt_us, group, line.ref, line.fb_pos_m, line.fb_vel_m_s, line.p_diag
            )
            for i, frames in answers:
                self._send_tick(i, k + 1, frames)

    def _send_membered(self, k: int, out: FusionOutput, cut: np.ndarray) -> None:
        """Lockstep once the swarm changed or a radio is cut: each vehicle reached (answered
        by the fusion center, its radio up) gets step k's answer, with MQS_NEIGHBOURS where
        its neighbours are not what it was last told; every other one gets its last answer
        again (it carries it, as a vehicle that hears nothing flies on what it had), all with
        MQS_TICK(k + 1)."""
        ids = self._receivers(True) + self._silent_ticked(k)
        reached = [i for i in ids if self.fusion.answered[i - 1] and not cut[i - 1]]
        a = [i - 1 for i in reached]
        self.answer_step[a] = k
        self.answer_ref[a] = out.ref[a]
        self.answer_pos[a] = out.fb_pos_m[a]
        self.answer_vel[a] = out.fb_vel_m_s[a]
        self.answer_var[:, :, a] = out.p_diag[:, :, a]
        # neighbours go to every vehicle reached, answered or only taken back (it must measure
        # its new set to be measured at all), as `gcs.engine_faults.FaultedSwarm.tell`
        told = {
            i: self._neighbour_frames(k, i)
            for i in ids
            if i in self._untold and self.fusion.alive[i - 1] and not cut[i - 1]
        }
        for j in sorted({int(self.answer_step[i - 1]) for i in ids}):
            group = [i for i in ids if self.answer_step[i - 1] == j]
            answers = self._bundles(
                j * self.dt_us, group, self.answer_ref, self.answer_pos, self.answer_vel,
                self.answer_var,
            )  # fmt: skip
            for i, frames in answers:
                self._send_tick(i, k + 1, frames + told.get(i, []))

    def _unanswered(self, k: int) -> bool:
        """Whether a vehicle still ticked is not answered (lost but heard, taken back and not
        yet measured, or silent): it gets its last answer again."""
        if self._silent_ticked(k):
            return True
        answered = self.fusion.answered
        return bool(self.fusion.changes) and not all(answered[i - 1] for i in self._receivers(True))

    def _neighbour_frames(self, k: int, agent_id: int) -> list:
        """MQS_NEIGHBOURS for a vehicle whose in- or out-neighbours in the fusion center's
        graph are not the ones it was last told (they are from now on)."""
        now = _neighbour_ids(self.fusion.graph, agent_id - 1)
        (ins, outs), (ins_was, outs_was) = now, self.told[agent_id]
        t_us, n = k * self.dt_us, Neighbours.MAX_IDS
        parts = []
        if ins != ins_was and agent_id > 3:
            parts.append(Neighbours(agent_id, t_us, Neighbours.IN, ins))
        if outs != outs_was:  # 32 a message: a hub's first, then OUT_MORE for the rest
            parts.append(Neighbours(agent_id, t_us, Neighbours.OUT, outs[:n]))
            parts += [
                Neighbours(agent_id, t_us, Neighbours.OUT_MORE, outs[a : a + n])
                for a in range(n, len(outs), n)
            ]
        frames = [codec.encode_neighbours(nb) for nb in parts]
        self.told[agent_id] = now
        self._untold.discard(agent_id)
        return frames

    def _receivers(self, lockstep: bool) -> list[int]:
        """The agent ids a step's setpoints go to: lockstep, the vehicles not lost; real time,
        every vehicle heard from (it has an address)."""
        return [
            i
            for i, ls in self.links.items()
            if ((ls.lost_at_step is None) if lockstep else (self.link.address_of(i) is not None))
        ]

    def _silent_ticked(self, k: int) -> list[int]:
        """Lockstep: the silent vehicles that still get each step's tick, not waited for (a
        process stopped and continued hears it, answers, and is taken back); not a planned
        death."""
        dead = self.schedule.dead(k)
        return [
            i
            for i, ls in self.links.items()
            if ls.lost_at_step is not None and not dead[i - 1] and self.link.address_of(i)
        ]

    def stop_if_escaped(self, k: int, out: FusionOutput, *, lockstep: bool) -> bool:
        """True if step k's setpoint or own estimate of a vehicle it goes to is beyond what
        the wire carries (`gcs.fusion.escaped_agent`): the closed loop diverged. It is recorded
        as that vehicle's divergence at step k and the run ends there, as the in-process engine
        ends it, before the step is logged or sent."""
        ids = [i for i in self._receivers(lockstep) if self.fusion.answered[i - 1]]
        escaped = escaped_agent(out, [i - 1 for i in ids])
        if escaped is None:
            return False
        self.links[escaped + 1].diverged_at_step = k
        self.any_diverged = True
        self.steps_run = k
        print(
            f"fusion center: the setpoint or estimate of vehicle {escaped + 1} left the wire's "
            f"range at step {k}: the closed loop diverged; stopping",
            file=sys.stderr,
            flush=True,
        )
        return True

    def _run_lockstep(self, progress: Callable[[int, int], None] | None) -> tuple:
        n, n_steps = self.n, self.n_steps
        est = np.zeros((n_steps, 3, 4, n))
        sps = np.zeros((n_steps, n, 5, 3))
        self.wait_for_vehicles()
        wall0 = time.perf_counter()
        for i in self.links:
            self._send_tick(i, 0, [])
        t_prev = time.perf_counter()
        for k in range(n_steps):
            self.current_step = k
            frames_before = [ls.frames for ls in self.links.values()]
            y, mask = self._gather(k)
            if all(ls.lost_at_step is not None for ls in self.links.values()):
                # nobody left to fly for (#23 item 3): the run cannot finish, say so once
                raise RunStopped(
                    f"every vehicle was lost by step {k} (t = {k * self.dt_us / 1e6:g} s): "
                    "nothing left to fly"
                )
            if self.any_diverged:
                # as the in-process engine: the run ends at the step a vehicle could not carry
                self.steps_run = k
                break
            if self.board is not None:
                self._read_board(k)  # every live vehicle acknowledged k: its slot is written
            if self.line is not None:  # [latency]: what the links have delivered by now
                taken, partial = measurements_by_agent(self.fusion, y, mask)
                y, mask = self.line.deliver_up(self.fusion, k, taken, partial)
            cut = self.schedule.cut(k)
            for i in np.flatnonzero(cut):  # a cut radio: its frames never reached us
                mask[self.fusion.rows[i]] = False
            heard = np.zeros(n, dtype=bool)
            heard[[i - 1 for i in self.acked]] = True
            dead = self.schedule.dead(k)
            for (i, ls), before in zip(self.links.items(), frames_before, strict=True):
                # a silent vehicle heard again (a process stopped, then continued): waited
                # for from the next step, taken back by the fusion center
                if ls.lost_at_step is not None and ls.frames > before and not dead[i - 1]:
                    ls.back(k)
                    heard[i - 1] = True
            out = self.fusion.step(k, y, mask, heard=heard & ~cut)
            if self.fusion.graph is not self._graph:
                self.regraphed()
            if self.stop_if_escaped(k, out, lockstep=True):
                break
            est[k] = out.estimate
            sps[k] = out.ref
            if self.step_observer is not None:
                self.step_observer(k, out)
            if self.line is not None:
                self._send_delayed(k, out)
            elif self._untold or cut.any() or self._unanswered(k):
                self._send_membered(k, out, cut)
            else:
                self.send_step(k, out, tick=True)
                self.answer_step[:] = k  # every vehicle got step k's answer
                self.answer_ref[:], self.answer_var[:] = out.ref, out.p_diag
                self.answer_pos[:], self.answer_vel[:] = out.fb_pos_m, out.fb_vel_m_s
            self._drain_truth()
            t_now = time.perf_counter()
            self.step_wall_s[k] = t_now - t_prev  # the whole round trip of step k
            t_prev = t_now
            if progress is not None and (k % 100 == 0 or k == n_steps - 1):
                progress(k + 1, n_steps)
        return est, sps, time.perf_counter() - wall0

    def run(self, progress: Callable[[int, int], None] | None = None) -> SitlRun:
        truth_gaps = 0
        if self.clock == "realtime":
            est, sps, wall = profiled("fusion-center", lambda: run_realtime(self, progress))
            self._drain_truth_until_complete(1.0)
            self.truth, truth_gaps = fill_gaps(self.truth)
            self.w2, _ = fill_gaps(self.w2)
        else:
            est, sps, wall = profiled("fusion-center", lambda: self._run_lockstep(progress))
            self._drain_truth_until_complete(5.0, resend=self.steps_run == self.n_steps)
        return SitlRun(
            result=self._evaluate(est, wall),
            estimates=est,
            setpoints=sps,
            truth=self.truth.copy(),
            links=self.links,
            peer_stats={f"{a[0]}:{a[1]}": s for a, s in self.link.peer_addresses.items()},
            link_report=self.link_report(),
            clock=self.clock,
            sends_skipped=self.sends_skipped,
            truth_gaps=truth_gaps,
            step_wall_s=self.step_wall_s.copy(),
            link_faults=self.fault_report(),
            lost=self.lost_ids(),
            overrun=self.overrun.report(self.rt_clock) if self.clock == "realtime" else None,
        )

    def fault_report(self) -> dict:
        """The links' fault specs, and what the downlink injected (each vehicle's uplink counts
        what it injected itself; here its arrivals are counted in `link_report`)."""
        out: dict = self.fault_plan.describe(sorted(self.links))
        ep = self.link.endpoint
        out["downlink_injected"] = vars(ep.stats()) if isinstance(ep, FaultyEndpoint) else None
        return out

    def lost_ids(self) -> list[int]:
        """Agent ids lost during the run: silent for good on their link, or declared lost by
        the fusion center (a vehicle taken back counts too: it was lost)."""
        link = {i for i, ls in self.links.items() if ls.lost_at_step is not None}
        declared = {c.agent_id for c in self.fusion.changes if c.kind == "lost"}
        return sorted(link | declared)

    def _drain_truth_until_complete(self, wait_s: float, resend: bool = False) -> None:
        """Evaluation rows still on their way (of live vehicles, up to the last step run);
        `resend`: lockstep's last tick again to the vehicles whose last row is missing (the
        tick that makes them report it may have been lost)."""
        deadline = time.monotonic() + wait_s
        resend_at = time.monotonic() + self.retransmit_s
        live = [i - 1 for i, ls in self.links.items() if ls.lost_at_step is None]
        # a vehicle that was silent and came back: its rows of then will never come
        back = [ls.silences[-1][1] if ls.silences else None for ls in self.links.values()]
        since = np.array([0 if b is None else b + 1 for b in back])
        needed = np.arange(self.steps_run)[:, None] >= since[None, live]
        while time.monotonic() < deadline:
            missing = (np.isnan(self.w2[: self.steps_run, live]).any(axis=2) & needed).any(axis=0)
            if not missing.any():
                return
            if resend and time.monotonic() >= resend_at:
                last = np.isnan(self.w2[self.steps_run - 1, live]).any(axis=1)
                self._retransmit([live[j] + 1 for j in np.flatnonzero(last)])
                resend_at = time.monotonic() + self.retransmit_s
            if self.board is not None:
                # the last step's ω² is in the slot of the tick after it
                self._read_board(self.steps_run)
                time.sleep(0.005)
            else:
                self.truth_link.wait(0.05)
            self._drain_truth()

    def link_report(self) -> dict[int, dict]:
        """Per vehicle: address, last heard (s before now), frame and datagram counts and
        rates (per wall second while heard), step accounting, and what the link dropped from
        the vehicle's address (signing rejections among them, from `Link.stats`)."""
        now = time.monotonic()
        out: dict[int, dict] = {}
        for i, ls in self.links.items():
            addr = self.link.address_of(i)
            ps = self.link.stats(addr) if addr is not None else PeerStats()
            span = 0.0
            if ls.first_heard_wall_s is not None:
                span = ls.last_heard_wall_s - ls.first_heard_wall_s
            out[i] = {
                "address": None if addr is None else f"{addr[0]}:{addr[1]}",
                "last_heard_s_ago": None
                if ls.first_heard_wall_s is None
                else round(now - ls.last_heard_wall_s, 6),
                "frames_in": ls.frames,
                "frame_rate_hz": ls.frames / span if span > 0 else None,
                "datagrams_in": ps.datagrams,
                "datagram_rate_hz": ps.datagrams / span if span > 0 else None,
                "steps_acked": ls.steps_acked,
                "steps_missed": ls.steps_missed,
                "lost_at_step": ls.lost_at_step,
                "retransmits": ls.retransmits,
                "diverged_at_step": ls.diverged_at_step,
                "measurements": {
                    "on_time": ls.on_time,
                    "early": ls.early,
                    "late": ls.late,
                    "late_applied": ls.late_applied,
                    "age_ms_mean": ls.age_sum_us / ls.age_count / 1e3 if ls.age_count else None,
                    "age_ms_max": ls.age_max_us / 1e3 if ls.age_count else None,  # by its clock
                    "duplicate": ls.duplicate,
                    "wrong_orders": ls.wrong_orders,
                    "steps_incomplete": ls.steps_incomplete,
                },
                "rejected": {name: getattr(ps, name) for name in REJECTIONS},
            }
        return out

    def _evaluate(self, est: np.ndarray, wall_s: float) -> RunResult:
        """The same safety monitors as the in-process engine, on the evaluation channel."""
        sc, n, n_steps = self.sc, self.n, self.n_steps
        t_all = np.arange(n_steps) * sc.dt_s
        h = np.asarray(sc.formation.H)
        series = RunSeries.allocate(n_steps, n)
        series.t_s[:] = t_all
        series.pos_desired_m[:] = np.einsum("nl,kal->kna", h, self.fusion.lead_all[:, :, 0, :])
        d_min = reference_min_distance_m(sc.ref_xy_m)
        series.certificate_m[:] = certificate_margin_m(  # on the plan's time (a "hold")
            self.traj.q_derivatives_many(self.fusion.plan_time_s)[:, 0], d_min
        )
        # missing truth is a violation (inf), except a lost vehicle's from its loss on (NaN:
        # the monitor leaves it out)
        missing = np.isnan(self.truth).any(axis=(2, 3)) | np.isnan(self.w2).any(axis=2)
        monitor = SafetyMonitor.for_scenario(sc, d_min, self.traj.total_time_s)
        for t_s, _, kind, a in self._lost_events(missing):
            monitor.note_change(kind, a, t_s)
        gone = monitor.lost_mask(t_all)  # (K, N)
        pos_true = np.nan_to_num(self.truth[:, :, 0, :], nan=np.inf)
        pos_true[gone] = np.nan
        series.pos_true_m[:] = pos_true
        series.pos_est_m[:] = est[:, :, 0, :].transpose(0, 2, 1)
        w2 = np.nan_to_num(self.w2, nan=0.0)
        singular = np.zeros((n_steps, n), dtype=bool)
        run = self.steps_run
        diverged = self.diverged
        for a in range(0, run, 250):
            b = min(a + 250, run)
            if diverged and b == run and b % 250:
                self._flag_divergence(monitor, diverged)  # the engine flags it mid-block
            monitor_block(sc, monitor, series, w2, singular, a, b)
        if diverged and not run % 250:
            self._flag_divergence(monitor, diverged)
        series.rotor_speed_rad_s[:] = np.sqrt(np.maximum(w2, 0.0))
        est_max, est_rms = estimation_error_summary(
            series.estimation_error_m[:run], gone[:run] | monitor.lost_mask(t_all[:run])
        )
        return RunResult(
            total_time_s=self.traj.total_time_s,
            dt_s=sc.dt_s,
            n_steps=n_steps,
            steps_run=run,
            noise_free=False,
            first_violation=monitor.first,
            safety=monitor.summary(),
            wall_time_s=wall_s,
            max_estimation_error_m=est_max,
            rms_estimation_error_m=est_rms,
            series=series.truncate(run),
            latency=None if self.line is None else self.line.report(self.fusion),
            changes=[c.to_dict() for c in self.fusion.changes],
            lost=self.lost_ids(),
        )

    def _lost_events(self, missing: np.ndarray) -> list[tuple[float, int, str, int]]:
        """(t_s, order, kind, agent index) of every stretch a vehicle was out of the checks,
        in time order: each silence of its link, from the first of the rows it took with it
        (a vehicle that stops leaves the step before without its ω²) until it was heard again
        (if the fusion center never declared it lost meanwhile), and the fusion center's own
        losses and rejoins, as the in-process engine marks them."""
        dt = self.sc.dt_s
        events = []
        for i, ls in self.links.items():
            a = i - 1
            for s0, s1 in ls.silences:
                start = s0
                while start > 0 and missing[start - 1, a]:
                    start -= 1
                events.append((start * dt, 0, "lost", a))
                end = self.n_steps if s1 is None else s1
                declared = any(
                    c.agent_id == i and c.kind == "lost" and s0 <= c.step <= end
                    for c in self.fusion.changes
                )
                if s1 is not None and not declared:
                    events.append((s1 * dt, 1, "rejoined", a))
        for c in self.fusion.changes:
            events.append((c.t_s, 0 if c.kind == "lost" else 1, c.kind, c.agent_id - 1))
        return sorted(events)

    def _flag_divergence(self, monitor: SafetyMonitor, diverged: dict[int, int]) -> None:
        """The first divergence reported: its step, and the lowest agent id at that step (the
        in-process engine's choice; lockstep's run ended at that step)."""
        k = min(diverged.values())
        agent = min(i for i, s in diverged.items() if s == k)
        monitor.flag_divergence(k * self.sc.dt_s, agent - 1)


def _neighbour_ids(graph, i: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Agent i's (0-based) in- and out-neighbours in ``graph``, as agent ids."""
    ins = tuple(j + 1 for j in graph.in_neighbours[i])
    outs = tuple(a + 1 for a, nbrs in enumerate(graph.in_neighbours) if i in nbrs)
    return ins, outs
