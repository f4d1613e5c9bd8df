"""One simulated quadcopter as its own process, speaking MAVLink 2 over UDP.

Lockstep protocol, step k (docs/wire.md):
  fusion center → vehicle: [SET_POSITION_TARGET_LOCAL_NED + MQS_SETPOINT_HIGHER_ORDER +
                            ODOMETRY of step k−1 (k ≥ 1)] + MQS_TICK(k)
  vehicle: integrate x_{k−1} → x_k on that setpoint (step 4 of docs/conventions.md), then for
           the tick: send its truth x_k to its out-neighbours' truth ports (and to the log's
           truth port), wait for its in-neighbours' truth of step k, sense (step 1), and reply
  vehicle → fusion center: [measurement frames…, HEARTBEAT (1 Hz sim time), MQS_TICK_ACK(k)]

The vehicle never runs ahead: it only integrates when the fusion center's setpoint arrives.
If nothing comes from the fusion center for `setpoint_timeout_s` (wall time: sim time stands
still in lockstep), it holds its position on its own clock (HOLD mode, reported in its
HEARTBEAT and on stderr) until setpoints resume.

Real time (`clock="realtime"`): from the fusion center's MQS_TICK(0) the vehicle free-runs on
the wall clock × speedup (never behind the fusion center's clock, which every answer's tick
names), flying each step on the newest setpoint and estimate computed for a step not after
it (carried to its own step by their derivatives; a vehicle the OS held up finds the ones it
missed queued) and sensing with the newest neighbour truth (a neighbour whose truth is older
than MAX_EXTRAPOLATION_S is not measured); the watchdog's timeout is sim time (wall ×
speedup), and an estimate older than it counts as none.

Standalone (`mqs vehicle --standalone`, no fusion center, flown by a third-party ground station)
lives in `vehicle_sim.standalone`.

The process runs the same `vehicle_sim.onboard` code as the in-process engine, for a batch of
one vehicle, with its own generator, so both engines give the same numbers.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from estimator.gains import OuterLoopGains
from mavwire import codec
from mavwire.clock import RealTimeClock
from mavwire.domain import (
    FlightMode,
    LeaderMeasurement,
    Neighbours,
    RelativeMeasurement,
    Setpoint,
    SimSpeedup,
    StateEstimate,
    Tick,
    TickAck,
    Truth,
    VehiclePose,
    VehicleStatus,
)
from mavwire.endpoint import Address, UdpEndpoint
from mavwire.errors import WireError
from mavwire.faults import FaultSpec, faulty, wait_readable
from mavwire.generated import mqs as mav
from mavwire.ids import GCS_SYSID
from mavwire.inbox import decode_inbound, inbound_of_batch
from mavwire.link import Link
from mavwire.profiling import profiled
from mavwire.signing import SigningKey
from mavwire.status import EXIT_DIVERGED, encode_diverged
from vehicle_sim.controller import YawGains
from vehicle_sim.dead_reckoning import InertialHistory, carry_estimate, taylor
from vehicle_sim.dynamics import output_derivatives
from vehicle_sim.errors import VehicleError
from vehicle_sim.onboard import act, sense, vehicle_generators
from vehicle_sim.params import QuadParams
from vehicle_sim.state import EULER, hover_state

HEARTBEAT_PERIOD_S = 1.0
CLOCKS = ("lockstep", "realtime")
# Setpoint watchdog defaults. Lockstep: above the fusion center's 5 s step timeout, so a fusion
# center slowed by a loaded machine is never mistaken for a dead one (holding would break the
# lockstep's determinism). Real time: 2 s of sim time.
LOCKSTEP_HOLD_AFTER_S = 10.0
REALTIME_HOLD_AFTER_S = 2.0
# Real time: a setpoint, estimate or neighbour truth older than this is held, not extrapolated.
MAX_EXTRAPOLATION_S = 0.25
TRUTH_LOG_BATCH = 100  # steps of evaluation truth per datagram (~250 bytes a step)
# Real time: a vehicle sends a step's measurement once the fusion center answered its last one
# (a setpoint at least as new), or this many steps after it anyway: the measurement rate then
# follows what the fusion center can process, instead of queueing frames it would find late.
MAX_UNANSWERED_STEPS = 5
MAX_CATCH_UP_STEPS = 100  # further behind the wall clock than this: skip ahead (counted)
MAX_DUE_ANSWERS = 4 * MAX_CATCH_UP_STEPS  # answers kept queued for steps not yet flown


class ProcessConfigError(VehicleError):
    """A vehicle process setting is not valid."""


@dataclass(frozen=True)
class VehicleConfig:
    """Everything a vehicle process needs; built by the launcher or `mqs vehicle`."""

    agent_id: int
    n_agents: int
    in_neighbour_ids: tuple[int, ...]  # () for a leader
    out_neighbour_ids: tuple[int, ...]  # who measures this vehicle
    params: QuadParams
    gains: OuterLoopGains
    yaw_gains: YawGains
    snap_feedforward: bool
    dt_s: float
    orders: tuple[int, ...]
    measurement_sigma: float
    disturbance_sigma_m_s2: float
    seed: int
    start_pos_m: tuple[float, float, float]
    gcs_addr: Address
    truth_addrs: dict[int, Address]  # agent id → truth port of every vehicle
    truth_log_addr: Address | None = None
    bind_host: str = "127.0.0.1"
    key: SigningKey | None = None
    setpoint_timeout_s: float | None = None  # None: LOCKSTEP_HOLD_AFTER_S / REALTIME_HOLD_AFTER_S
    truth_timeout_s: float = 5.0
    backend: str = "numba"  # "numpy": the reference path (same numbers, slower)
    clock: str = "lockstep"  # or "realtime": free-run on the wall clock × speedup
    speedup: float = 1.0
    link_faults: FaultSpec | None = None  # faults of this vehicle's uplink (mavwire.faults)
    # lockstep on one host: the truth channel (neighbours and evaluation) through this
    # shared-memory board (mavwire.truth_board) instead of MQS_TRUTH datagrams
    truth_board: str | None = None
    # real time: carry a late setpoint along its derivatives and the fusion center's late
    # estimate of this vehicle by dead reckoning (`[latency] compensate`); False: fly as sent
    latency_compensation: bool = True
    # lockstep with `[latency]`: the fusion center's answers are valid for earlier steps; they
    # take the exact path, which carries them (the compiled step flies same-step answers)
    delayed_answers: bool = False
    # with delayed_answers: how many steps of inertial data to keep (the longest delay)
    max_delay_steps: int = 0
    # lockstep, a scenario's [[faults]] vehicle_loss: the process kills itself (SIGKILL) when
    # the tick of this step arrives, so that it dies at the same step in every run
    dies_at_step: int | None = None
    # every vehicle's planned death step (agent id -> step): a dead in-neighbour's truth is
    # not waited for after it (the fusion center does not wait for the dead either)
    planned_deaths: dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ProcessConfigError(f"VehicleConfig.clock={self.clock!r}; valid: {CLOCKS}")
        if self.truth_board is not None and self.clock != "lockstep":
            raise ProcessConfigError(
                f"VehicleConfig.truth_board={self.truth_board!r} needs clock='lockstep' "
                f"(real time sends its truth as datagrams), got clock={self.clock!r}"
            )
        if not (isinstance(self.speedup, int | float) and 0 < self.speedup < float("inf")):
            raise ProcessConfigError(
                f"VehicleConfig.speedup={self.speedup!r}; valid: a finite number > 0"
            )
        if self.setpoint_timeout_s is not None and not self.setpoint_timeout_s > 0:
            raise ProcessConfigError(
                f"VehicleConfig.setpoint_timeout_s={self.setpoint_timeout_s!r}; valid: > 0 s"
            )

    @property
    def is_leader(self) -> bool:
        return self.agent_id <= 3

    @property
    def hold_after_s(self) -> float:
        """The setpoint watchdog's timeout: wall seconds in lockstep (sim time stands still
        while the fusion center is silent), sim seconds in real time."""
        if self.setpoint_timeout_s is not None:
            return self.setpoint_timeout_s
        return LOCKSTEP_HOLD_AFTER_S if self.clock == "lockstep" else REALTIME_HOLD_AFTER_S

    @property
    def hold_after_wall_s(self) -> float:
        """Wall seconds without a setpoint before the vehicle holds position (real time: the
        sim-time timeout scaled by 1/speedup)."""
        if self.clock == "lockstep":
            return self.hold_after_s
        return self.hold_after_s / self.speedup


@dataclass
class VehicleState:
    """What the vehicle process keeps between steps (one vehicle, batch of one)."""

    x: np.ndarray  # (1, 14)
    ref: np.ndarray  # (5, 3) current setpoint, ENU
    fb_pos_m: np.ndarray  # (3,) position it flies on (estimate from the fusion center)
    fb_vel_m_s: np.ndarray
    mode: FlightMode = FlightMode.GUIDED
    armed: bool = True
    step: int = -1
    last_fc_wall_s: float = field(default_factory=time.monotonic)
    truths: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)  # t_us → {id: (4,3)}
    silent: set[int] = field(default_factory=set)  # in-neighbours whose truth stopped coming
    rotor_speed_sq: np.ndarray | None = None  # (4,) of the last control step, rad²/s²
    rotor_t_us: int = 0
    # real time: when the setpoint and estimate flown on were valid, the neighbours' latest truth
    ref_t_us: int = -1
    est_t_us: int = -1
    # real time: the fusion center's answers received but not yet due, in stamp order. A
    # vehicle the OS held up finds them queued and, catching up, flies each from its own step,
    # as it would have on time (flying every missed step on the newest would be open loop).
    refs_due: deque = field(default_factory=deque)  # (t_us, (5, 3) setpoint)
    ests_due: deque = field(default_factory=deque)  # (t_us, pos_m, vel_m_s)
    ref_rx: np.ndarray | None = None  # newest setpoint received (the next one merges into it)
    ref_rx_t_us: int = -1  # stamps of the newest setpoint and estimate received
    est_rx_t_us: int = -1
    neighbours: dict[int, tuple[int, np.ndarray]] = field(default_factory=dict)
    hold_ref: np.ndarray | None = None
    stale_frames: int = 0  # setpoints/estimates older than what the vehicle already had
    last_sent_t_us: int = -(2**62)  # real time: stamp of the last measurement sent
    held_back_steps: int = 0  # real time: measurements not sent (fusion center behind)
    unsensed_steps: int = 0  # steps without a measurement (a neighbour's truth never came)
    stale_neighbour_rows: int = 0  # real time: rows not measured (that neighbour's truth late)


class Diverged(VehicleError):
    """The vehicle's state is beyond what the wire can carry: its closed loop diverged."""

    def __init__(self, step: int, values: np.ndarray, what: str = "output derivatives") -> None:
        super().__init__(f"diverged at step {step}: {what} {values.tolist()}")
        self.step = step


# a state the wire cannot carry (mavwire.codec's limits on position … jerk)
_TRUTH_LIMIT = np.asarray(codec.ABSURD_LIMIT[:4])[:, None]


class VehicleProcess:
    """The vehicle's loop; `run()` until SIGTERM/SIGINT (status 0), or until its state
    diverges (it reports so to the fusion center; status `EXIT_DIVERGED`)."""

    def __init__(self, cfg: VehicleConfig) -> None:
        self.cfg = cfg
        self.rng = vehicle_generators(cfg.seed, cfg.n_agents)[cfg.agent_id - 1]
        endpoint = faulty(UdpEndpoint(cfg.bind_host, 0), cfg.link_faults)
        self.link = Link(endpoint, cfg.agent_id, 1, cfg.key)
        truth_port = cfg.truth_addrs[cfg.agent_id][1]
        self.truth_link = Link(
            UdpEndpoint(cfg.bind_host, truth_port), cfg.agent_id, 1, cfg.key, link_id=1,
            accept_sysids=cfg.in_neighbour_ids,
        )  # fmt: skip
        x = hover_state(np.array([cfg.start_pos_m]), cfg.params)
        self.st = VehicleState(
            x=x,
            ref=np.vstack([np.asarray(cfg.start_pos_m, dtype=float), np.zeros((4, 3))]),
            fb_pos_m=np.asarray(cfg.start_pos_m, dtype=float),
            fb_vel_m_s=np.zeros(3),
        )
        # who this vehicle measures and who measures it: the start's, until the fusion center
        # re-selects them (MQS_NEIGHBOURS)
        self.in_ids: tuple[int, ...] = cfg.in_neighbour_ids
        self.out_ids: tuple[int, ...] = cfg.out_neighbour_ids
        self.out_addrs = [cfg.truth_addrs[j] for j in cfg.out_neighbour_ids]
        # real time: the inertial data of the steps a late estimate is carried over
        self.inertial = InertialHistory(round(MAX_EXTRAPOLATION_S / cfg.dt_s), 1)
        self.speedups: list[tuple[int, float]] = []  # real time: (step, new speed-up) told
        self.lockstep_inertial = InertialHistory(cfg.max_delay_steps, 1)
        self.board = None
        if cfg.truth_board is not None:
            from mavwire.truth_board import TruthBoard

            self.board = TruthBoard(cfg.truth_board, cfg.n_agents)
        if cfg.backend == "numba":  # the in-process engine's numba path uses the same twin
            from vehicle_sim.numba_backend import output_derivatives_fast as outputs
        else:
            outputs = output_derivatives
        self._outputs = outputs
        self.running = True
        self.dt_us = int(round(cfg.dt_s * 1e6))
        self.steps_per_heartbeat = max(1, int(round(HEARTBEAT_PERIOD_S / cfg.dt_s)))
        self.fast = self._fast_kernels()
        if self.fast is not None and self.board is not None:
            self.fast.bind_board(self.board.all_rows())
        self._is_running = lambda: self.running
        self.emits = 0  # real time: wake-ups that sent truth and a measurement
        self.longest_catch_up = 0  # real time: most steps flown in one wake-up (1: on time)
        self.next_hb_wall_s = 0.0

    # --- the loop --------------------------------------------------------------------------

    def run(self) -> int:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._stop)
        try:
            if self.cfg.clock == "realtime":
                profiled(f"vehicle-{self.cfg.agent_id}", self._run_realtime)
                st = self.st
                self._say(
                    f"real time: {st.step} steps, {self.emits} wake-ups "
                    f"(at most {self.longest_catch_up} steps in one), "
                    f"{st.held_back_steps} measurements held back (fusion center behind), "
                    f"{st.unsensed_steps} without neighbour truth, "
                    f"{st.stale_neighbour_rows} rows with a neighbour's truth too old, "
                    f"{st.stale_frames} stale frames"
                )
            else:
                profiled(f"vehicle-{self.cfg.agent_id}", self._run_lockstep)
        except Diverged as exc:
            self._say(f"{exc}; told the fusion center, stopping")
            self.link.send([encode_diverged(exc.step)], self.cfg.gcs_addr)
            flush = getattr(self.link.endpoint, "flush", None)
            if flush is not None:
                flush()  # a faulty uplink's queue: the report must not be discarded
            return EXIT_DIVERGED
        finally:
            self.close()
            stats = getattr(self.link.endpoint, "stats", None)
            if stats is not None:
                self._say(f"uplink faults injected: {vars(stats())}")
        return 0

    def close(self) -> None:
        """Close the vehicle's links and unmap its truth board (a run does when it ends)."""
        self.link.close()
        self.truth_link.close()
        self.close_board()

    def close_board(self) -> None:
        """Unmap the truth board (the compiled step's view of it first)."""
        if self.board is not None:
            if self.fast is not None:
                self.fast.bind_board(None)
            self.board.close()

    def _check_truth(self, truth: np.ndarray, step: int) -> None:
        if not (np.abs(truth) <= _TRUTH_LIMIT).all():  # False for NaN too
            raise Diverged(step, truth)

    def _run_lockstep(self) -> None:
        self._warm_up()  # numba's first calls load code: not inside step 0, where all wait
        next_hb = 0.0
        while self.running:
            now = time.monotonic()
            if self.st.step < 0 and now >= next_hb:
                # before the first tick: announce ourselves so the fusion center routes to us
                self.link.send([self._heartbeat()], self.cfg.gcs_addr)
                next_hb = now + 0.2
            if not self._receive_lockstep(0.05):
                self._watchdog()

    def _stop(self, *_: object) -> None:
        self.running = False

    def _say(self, text: str) -> None:
        print(f"vehicle {self.cfg.agent_id}: {text}", file=sys.stderr, flush=True)

    def _enter_hold(self) -> None:
        """HOLD: fly to where the vehicle is now, on its onboard inertial truth (the stand-in
        for an onboard estimator: without the fusion center a follower has no estimate)."""
        st = self.st
        st.mode = FlightMode.HOLD
        st.hold_ref = np.vstack([st.x[0, :3], np.zeros((4, 3))])
        cfg = self.cfg
        what = "wall" if cfg.clock == "lockstep" else f"sim ({cfg.hold_after_wall_s:g} s wall)"
        self._say(
            f"no setpoint for {cfg.hold_after_s:g} s {what} — holding position (HOLD) "
            f"at step {st.step}"
        )
        self.link.send([self._heartbeat()], self.cfg.gcs_addr)

    def _leave_hold(self) -> None:
        self.st.mode = FlightMode.GUIDED
        self._say(f"setpoints resumed — GUIDED at step {self.st.step}")

    def _hold_act(self, rng: np.random.Generator) -> None:
        st = self.st
        out = act(
            st.x,
            st.hold_ref[None],
            st.x[:, :3],
            st.x[:, 3:6],
            self.cfg.params,
            self.cfg.gains,
            self.cfg.yaw_gains,
            self.cfg.dt_s,
            self.cfg.disturbance_sigma_m_s2,
            [rng],
            backend=self.cfg.backend,
        )
        st.x = out.next_state
        st.rotor_speed_sq = out.control.rotor_speed_sq[0]

    def _watchdog(self) -> None:
        st = self.st
        if st.step < 0 or st.mode == FlightMode.HOLD:
            return
        if time.monotonic() - st.last_fc_wall_s > self.cfg.hold_after_wall_s:
            self._enter_hold()
            self._hold()

    def _hold(self) -> None:
        """Lockstep: hold on the vehicle's own clock (wall × speedup) while the fusion center
        is silent, with a HEARTBEAT (mode HOLD) every second, until its setpoints resume."""
        st, cfg = self.st, self.cfg
        step_wall_s = cfg.dt_s / cfg.speedup
        hold_rng = np.random.default_rng(0)  # hold draws do not touch the run's generator
        next_t = next_hb = time.monotonic()
        while self.running and st.mode == FlightMode.HOLD:
            self._hold_act(hold_rng)
            now = time.monotonic()
            if now >= next_hb:
                self.link.send([self._heartbeat()], cfg.gcs_addr)
                next_hb = now + HEARTBEAT_PERIOD_S
            next_t += step_wall_s
            if self.link.wait(max(0.0, next_t - time.monotonic())):
                frames = self.link.receive()
                if any(
                    f.sysid == GCS_SYSID and f.msg.get_type() in _FC_STEP_FRAMES for f in frames
                ):
                    st.last_fc_wall_s = time.monotonic()
                    self._leave_hold()
                    self._handle(frames)
                    return

    # --- real time ---------------------------------------------------------------------------

    def _await_start(self) -> bool:
        """Announce ourselves until the fusion center's MQS_TICK(0) says the run starts."""
        next_hb = 0.0
        while self.running:
            now = time.monotonic()
            if now >= next_hb:
                self.link.send([self._heartbeat()], self.cfg.gcs_addr)
                next_hb = now + 0.2
            if self.link.wait(0.05):
                for f in self.link.receive():
                    if f.sysid == GCS_SYSID and f.msg.get_type() == "MQS_TICK":
                        return True
        return False

    def _run_realtime(self) -> None:
        """Free-run on the wall clock × speedup from the fusion center's start tick.

        Each step k: integrate to x_k with the latest setpoint and estimate (carried to t_k by
        their own derivatives), send the truth to the out-neighbours and the evaluation port,
        sense with the latest neighbour truth (carried to t_k likewise) and send the
        measurements stamped t_k. If the process falls behind, it integrates every missed step
        but senses only the newest (the others are lost frames for the fusion center).
        """
        cfg, st = self.cfg, self.st
        self._warm_up()
        if not self._await_start():
            return
        clock = RealTimeClock(self.dt_us, cfg.speedup)
        self.rt_clock = clock
        st.step = 0
        st.last_fc_wall_s = time.monotonic()
        self.next_hb_wall_s = 0.0
        self._rt_truth_log([self._truth_frames()])
        self._rt_emit()
        while self.running:
            k_now = clock.current_step()
            if k_now > st.step:
                log = []
                # bounded catch-up: a starved vehicle lags the clock rather than stopping
                # to answer signals and frames
                k_now = min(k_now, st.step + MAX_CATCH_UP_STEPS)
                self.longest_catch_up = max(self.longest_catch_up, k_now - st.step)
                while st.step < k_now:
                    self._rt_advance()
                    log.append(self._truth_frames())
                self._rt_truth_log(log)
                self._rt_emit()
                # no setpoint for the timeout, or only a stale one (a fusion center that fell
                # behind): flying on an estimate that old would be open loop
                stale_s = (st.step * self.dt_us - min(st.ref_rx_t_us, st.est_rx_t_us)) * 1e-6
                if st.mode == FlightMode.GUIDED and (
                    time.monotonic() - st.last_fc_wall_s > cfg.hold_after_wall_s
                    or (st.ref_rx_t_us >= 0 and stale_s > cfg.hold_after_s)
                ):
                    self._enter_hold()
            elif time.monotonic() >= self.next_hb_wall_s:
                self._rt_keepalive()
            timeout = max(0.0, clock.wall_until_step_s(st.step + 1))
            # a faulty uplink's delayed datagrams leave on time meanwhile
            wait_readable([self.link.endpoint, self.truth_link.endpoint], timeout)
            self._rt_receive()

    def _rt_keepalive(self) -> None:
        """Waiting at its step (the fusion center slowed its clock and set it back, maybe for
        many seconds): a heartbeat a second keeps it heard, so it is not taken for lost."""
        self.link.send([self._heartbeat()], self.cfg.gcs_addr)
        self.next_hb_wall_s = time.monotonic() + HEARTBEAT_PERIOD_S

    def _warm_up(self) -> None:
        """Call every per-step kernel once on copies, before announcing ourselves: numba loads
        its compiled code on the first call, which takes up to seconds on a loaded machine,
        and in real time that would be seconds of lost steps."""
        cfg, st = self.cfg, self.st
        rng = np.random.default_rng(0)  # not the run's generator
        act(
            st.x.copy(),
            st.ref[None],
            st.x[:, :3],
            st.x[:, 3:6],
            cfg.params,
            cfg.gains,
            cfg.yaw_gains,
            cfg.dt_s,
            cfg.disturbance_sigma_m_s2,
            [rng],
            snap_feedforward=cfg.snap_feedforward,
            backend=cfg.backend,
        )
        truth = self._outputs(st.x, cfg.params)[0]
        sense(truth, None if cfg.is_leader else truth[None], cfg.orders, 0.0, rng)
        taylor(truth, 0.0)
        if self.fast is not None:
            self.fast.warm_up(st.x, self.board)

    def _rt_advance(self) -> None:
        """Step 4 from x_k to x_{k+1} (k = st.step) on the latest setpoint and estimate."""
        cfg, st = self.cfg, self.st
        t_us = st.step * self.dt_us
        self._rt_apply_due(t_us)
        acc_jerk = self._outputs(st.x, cfg.params)[:, 2:4]  # this step's inertial data
        if st.mode == FlightMode.HOLD or st.ref_t_us < 0 or st.est_t_us < 0:
            if st.hold_ref is None:
                st.hold_ref = st.ref.copy()
            self._hold_act(self.rng)
        else:
            ref, pos, vel = self._rt_flown(t_us)
            out = act(
                st.x,
                ref[None],
                pos[None],
                vel[None],
                cfg.params,
                cfg.gains,
                cfg.yaw_gains,
                cfg.dt_s,
                cfg.disturbance_sigma_m_s2,
                [self.rng],
                snap_feedforward=cfg.snap_feedforward,
                backend=cfg.backend,
            )
            st.x = out.next_state
            st.rotor_speed_sq = out.control.rotor_speed_sq[0]
        self.inertial.push(acc_jerk)
        st.rotor_t_us = t_us
        st.step += 1

    def _rt_flown(self, t_us: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The setpoint and own estimate to fly at t_us: the newest ones, valid earlier,
        carried to t_us (at most MAX_EXTRAPOLATION_S): the setpoint along its derivatives,
        the estimate by dead reckoning on this vehicle's own acceleration and jerk of each
        step since (`vehicle_sim.dead_reckoning`). Uncompensated: as they were sent."""
        st = self.st
        if not self.cfg.latency_compensation:
            return st.ref, st.fb_pos_m, st.fb_vel_m_s
        ref = taylor(st.ref, _age_s(t_us, st.ref_t_us))
        kept = self.inertial.recent()
        age = min(round(_age_s(t_us, st.est_t_us) * 1e6 / self.dt_us), len(kept))
        pos, vel = carry_estimate(
            st.fb_pos_m[None], st.fb_vel_m_s[None], kept, np.array([age]), self.cfg.dt_s
        )
        return ref, pos[0], vel[0]

    def _rt_apply_due(self, t_us: int) -> None:
        """Take up the newest queued setpoint and estimate stamped at or before ``t_us``."""
        st = self.st
        while st.refs_due and st.refs_due[0][0] <= t_us:
            st.ref_t_us, st.ref = st.refs_due.popleft()
        while st.ests_due and st.ests_due[0][0] <= t_us:
            st.est_t_us, st.fb_pos_m, st.fb_vel_m_s = st.ests_due.popleft()

    def _truth_frames(self) -> list:
        """Evaluation frames of the current step: MQS_TRUTH, and the ω² that produced it."""
        st = self.st
        truth = self._outputs(st.x, self.cfg.params)[0]
        self._check_truth(truth, st.step)  # beyond the wire's range: report it, do not crash
        frames = [codec.encode_truth(Truth(self.cfg.agent_id, st.step * self.dt_us, truth))]
        if st.rotor_speed_sq is not None:
            frames.append(
                mav.MAVLink_actuator_output_status_message(
                    st.rotor_t_us, 0b1111, [*map(float, st.rotor_speed_sq), *[0.0] * 28]
                )
            )
        return frames

    def _rt_truth_log(self, per_step: list[list]) -> None:
        if self.cfg.truth_log_addr is None:
            return
        for a in range(0, len(per_step), TRUTH_LOG_BATCH):
            batch = [f for frames in per_step[a : a + TRUTH_LOG_BATCH] for f in frames]
            self.truth_link.send(batch, self.cfg.truth_log_addr)

    def _rt_emit(self) -> None:
        """Truth to the out-neighbours, then this step's measurement to the fusion center."""
        cfg, st = self.cfg, self.st
        self.emits += 1
        t_us = st.step * self.dt_us
        truth = self._outputs(st.x, cfg.params)[0]
        self._check_truth(truth, st.step)
        if self.out_ids:
            msg = codec.encode_truth(Truth(cfg.agent_id, t_us, truth))
            self.truth_link.send_many([msg], self.out_addrs)
        frames = []
        answered = st.ref_rx_t_us >= st.last_sent_t_us
        if not answered and t_us - st.last_sent_t_us < MAX_UNANSWERED_STEPS * self.dt_us:
            st.held_back_steps += 1
        elif cfg.is_leader:
            z = sense(truth, None, cfg.orders, cfg.measurement_sigma, self.rng)
            frames += codec.encode_leader_measurement(
                LeaderMeasurement(cfg.agent_id, t_us, cfg.orders, z[:, 0, :])
            )
            st.last_sent_t_us = t_us
        elif all(j in st.neighbours for j in self.in_ids):
            nbr = np.stack(
                [
                    taylor(st.neighbours[j][1], _age_s(t_us, st.neighbours[j][0]))
                    for j in self.in_ids
                ]
            )
            z = sense(truth, nbr, cfg.orders, cfg.measurement_sigma, self.rng)
            # a neighbour whose truth stopped coming (its process held up) is not measured:
            # its truth carried further than MAX_EXTRAPOLATION_S would be reported as where
            # it is now, and the filter would pull its estimate back there
            stale = [t_us - st.neighbours[j][0] > MAX_EXTRAPOLATION_S * 1e6 for j in self.in_ids]
            st.stale_neighbour_rows += sum(stale)
            try:
                for r, j in enumerate(self.in_ids):
                    if stale[r]:
                        continue
                    frames.append(
                        codec.encode_relative_measurement(
                            RelativeMeasurement(cfg.agent_id, j, t_us, cfg.orders, z[:, r, :])
                        )
                    )
            except WireError as exc:  # a neighbour's carried-forward truth left the wire's range
                raise Diverged(st.step, z, "relative measurement beyond the wire's range") from exc
            st.last_sent_t_us = t_us
        else:
            st.unsensed_steps += 1
        now = time.monotonic()
        if now >= self.next_hb_wall_s:
            frames.append(self._heartbeat())
            self.next_hb_wall_s = now + HEARTBEAT_PERIOD_S
        if frames:
            self.link.send(frames, cfg.gcs_addr)

    def _rt_receive(self) -> None:
        """Queue the setpoints and estimates in stamp order (older than the newest received:
        stale, counted), keep the newest neighbour truth, follow the fusion center's clock."""
        cfg, st = self.cfg, self.st
        # each neighbour sends one truth datagram a step, in order: only its newest matters
        newest = {addr: data for data, addr in self.truth_link.endpoint.recv_all()}
        for addr, data in newest.items():
            for f in self.truth_link.parse_datagram(data, addr):
                if f.msg.get_type() != "MQS_TRUTH" or f.sysid not in self.in_ids:
                    continue
                t = codec.decode_truth(f.msg)
                if t.t_us >= st.neighbours.get(f.sysid, (-1, None))[0]:
                    st.neighbours[f.sysid] = (t.t_us, t.derivs)
        frames = self.link.receive()
        if not frames:
            return
        dec = decode_inbound(frames, own_id=cfg.agent_id, pose=self._pose())
        fresh = False
        clock_step, speedup = None, None
        for inbound, obj in dec.items:
            if inbound.sysid != GCS_SYSID:
                continue
            if isinstance(obj, Setpoint) and obj.agent_id == cfg.agent_id:
                if obj.t_us < st.ref_rx_t_us:
                    st.stale_frames += 1
                    continue
                st.ref_rx = obj.merged_into(st.ref if st.ref_rx is None else st.ref_rx)
                st.ref_rx_t_us = obj.t_us
                _queue(st.refs_due, (obj.t_us, st.ref_rx))
                fresh = True
            elif isinstance(obj, Tick):
                clock_step = obj.step if clock_step is None else max(clock_step, obj.step)
            elif isinstance(obj, SimSpeedup) and obj.target_id == cfg.agent_id:
                speedup = obj.speedup
            elif isinstance(obj, Neighbours) and obj.target_id == cfg.agent_id:
                self._use_neighbours(obj)
            elif isinstance(obj, StateEstimate):
                if obj.t_us < st.est_rx_t_us:
                    st.stale_frames += 1
                    continue
                st.est_rx_t_us = obj.t_us
                _queue(st.ests_due, (obj.t_us, obj.pos_m.copy(), obj.vel_m_s.copy()))
        if speedup is not None and speedup != self.rt_clock.speedup:
            # the fusion center slowed its clock down: run at its pace, from its step (a
            # vehicle ahead of it waits there; it never flies a step twice)
            self.rt_clock.set_speedup(speedup, at_step=clock_step)
            self.speedups.append((st.step, speedup))
        elif clock_step is not None:
            # the fusion center's clock was in this step when it sent this: never lag it
            self.rt_clock.follow(clock_step)
        if fresh:
            st.last_fc_wall_s = time.monotonic()
            stale_s = (st.step * self.dt_us - min(st.ref_rx_t_us, st.est_rx_t_us)) * 1e-6
            if st.mode == FlightMode.HOLD and stale_s <= cfg.hold_after_s:
                self._leave_hold()

    # --- messages --------------------------------------------------------------------------

    def _pose(self) -> VehiclePose:
        return VehiclePose(self.st.x[0, :3].copy(), float(self.st.x[0, EULER][2]))

    def _heartbeat(self):
        return codec.encode_heartbeat(VehicleStatus(self.cfg.agent_id, self.st.armed, self.st.mode))

    def _fast_kernels(self):
        """The compiled lockstep step (vehicle_sim.fast_step), where it gives the exact path's
        numbers: the numba backend, lockstep, and a follower's bundle the codec takes as one."""
        cfg = self.cfg
        if cfg.backend != "numba" or cfg.clock != "lockstep" or cfg.delayed_answers:
            return None
        ids = self.in_ids
        if not cfg.is_leader and (not ids or cfg.agent_id in ids or len(set(ids)) < len(ids)):
            return None
        from vehicle_sim.fast_step import VehicleKernels

        return VehicleKernels(
            cfg.agent_id, ids, cfg.is_leader, cfg.params, cfg.gains, cfg.yaw_gains,
            cfg.snap_feedforward, cfg.dt_s, cfg.orders, cfg.measurement_sigma,
            cfg.disturbance_sigma_m_s2, self.rng, self.steps_per_heartbeat,
        )  # fmt: skip

    def _receive_lockstep(self, wait_s: float = 0.0) -> bool:
        """A lockstep wake-up, after waiting at most ``wait_s`` for a datagram (False: none
        came): the fusion center's common datagram takes the compiled step (`_fast_step` of
        the parsed batch), anything else the exact path (`_handle`), with the same frames."""
        link = self.link
        if wait_s > 0 and not link.wait(wait_s):
            return False
        datagrams = link.endpoint.recv_all()
        for j, died in self.cfg.planned_deaths.items():  # its last truth was of that step
            if died <= self.st.step and j in self.in_ids:
                self.st.silent.add(j)
        dies = self.cfg.dies_at_step
        if (
            self.fast is None
            or len(datagrams) != 1
            or (dies is not None and self.st.step + 1 >= dies)
        ):
            self._handle([f for data, addr in datagrams for f in link.parse_datagram(data, addr)])
            return True
        batch = link.parse_batch(datagrams)
        if batch.slow or not self._fast_step(batch):
            self._handle(inbound_of_batch(batch, datagrams[0][0], self.cfg.key is not None))
        return True

    def _fast_step(self, batch) -> bool:
        """`_handle` + `_on_tick` of the fusion center's common datagram in compiled code
        (vehicle_sim.fast_step); False, with nothing done, for any other batch."""
        st, fast = self.st, self.fast
        hb = fast.heartbeat(st.armed, st.mode)
        rotor_t_us = st.step * self.dt_us
        try_sense = self.board is not None and not st.silent  # else `_neighbour_truth` decides
        status, step, t_us, with_hb = fast.advance(
            batch.table, batch.payloads, st.step, st.x, hb, rotor_t_us, try_sense
        )
        if status == 0:
            return False
        self._after_advance(status, step, t_us, with_hb, hb, rotor_t_us)
        return True

    def _after_advance(self, status, step, t_us, with_hb, hb, rotor_t_us) -> None:
        """The compiled step's outcome into the vehicle's state, then what is left of the
        step: the truth (published, or sent), a follower's sensing once its in-neighbours'
        truth is in, the answer."""
        cfg, fast = self.cfg, self.fast
        self._took_step(step, rotor_t_us)
        truth = fast.truth
        if status == 2:
            raise Diverged(step, truth.copy())
        if self.board is not None:
            self.board.publish(cfg.agent_id, step)  # advance filled the slot
        else:
            self._send_truth(t_us, truth)
        if status == 4:  # a follower whose in-neighbours are not all in yet
            if not self._fast_neighbours(step, t_us, truth):
                return
            status = 1 if fast.sense_relative(hb, with_hb, step, t_us) else 3
        if status == 3:  # beyond what the codec encodes: its encoder decides (refuses)
            if cfg.is_leader:
                frames = self._leader_frames(t_us, fast.z)
            else:
                ids = self.in_ids
                frames = codec.encode_relative_payloads(cfg.agent_id, ids, t_us, cfg.orders, fast.z)
            self._send_step(step, t_us, frames)
            return
        self.link.send_payloads(fast.msgids[with_hb], fast.buf, fast.offsets[with_hb], cfg.gcs_addr)

    def _took_step(self, step: int, rotor_t_us: int) -> None:
        """The vehicle's state after the compiled step ``step`` (flown on the rotor speeds of
        ``rotor_t_us``): its arrays are the kernels' (`VehicleKernels` views)."""
        st, fast = self.st, self.fast
        st.last_fc_wall_s = time.monotonic()
        st.ref, st.x, st.rotor_speed_sq = fast.ref, fast.x, fast.w2
        st.fb_pos_m, st.fb_vel_m_s = fast.est[0], fast.est[1]
        st.rotor_t_us = rotor_t_us
        st.step = step

    def _fast_neighbours(self, step: int, t_us: int, truth: np.ndarray) -> bool:
        """Every in-neighbour's truth of ``step`` into ``fast.nbr`` (True), as
        `_neighbour_truth` waits for it; when one is missing, the exact path measures the
        others and sends the step (False)."""
        cfg, st, fast = self.cfg, self.st, self.fast
        if self.board is not None and not st.silent:  # advance read those already in
            if self.board.wait_truths_into(
                fast.nbr_ids, step, fast.nbr, fast.present, cfg.truth_timeout_s, self._is_running
            ):
                return True
            ids = self.in_ids
            have = {j: fast.nbr[r].copy() for r, j in enumerate(ids) if fast.present[r]}
            self._note_missing(set(ids) - have.keys())
        else:
            have = self._neighbour_truth(step, t_us)
            if len(have) == len(self.in_ids):
                fast.nbr[:] = [have[j] for j in self.in_ids]
                return True
        self._send_step(step, t_us, self._relative_frames(t_us, truth, have))
        return False

    def _handle(self, frames) -> None:
        cfg, st = self.cfg, self.st
        dec = decode_inbound(frames, own_id=cfg.agent_id, pose=self._pose())
        setpoint: Setpoint | None = None
        estimate: StateEstimate | None = None
        tick: Tick | None = None
        for inbound, obj in dec.items:
            if inbound.sysid != GCS_SYSID and not isinstance(obj, Setpoint):
                continue
            # the newest of each (a late or repeated datagram may share the batch)
            if isinstance(obj, Setpoint) and obj.agent_id == cfg.agent_id:
                if setpoint is None or obj.t_us >= setpoint.t_us:
                    setpoint = obj
            elif isinstance(obj, StateEstimate):
                if estimate is None or obj.t_us >= estimate.t_us:
                    estimate = obj
            elif isinstance(obj, Tick) and obj.target_id in (0, cfg.agent_id):
                if tick is None or obj.step >= tick.step:
                    tick = obj
            elif isinstance(obj, Neighbours) and obj.target_id == cfg.agent_id:
                self._use_neighbours(obj)
        if setpoint is None and estimate is None and tick is None:
            return
        st.last_fc_wall_s = time.monotonic()
        if tick is not None and tick.step <= st.step:
            # a step already flown, sent again (our ack was lost) or duplicated: acknowledge
            # it once more, never integrate or sense twice (a lost measurement stays lost)
            if tick.step == st.step:
                ack = codec.encode_tick_ack(TickAck(cfg.agent_id, tick.step, tick.t_us))
                self.link.send([ack], cfg.gcs_addr)
            return
        if setpoint is not None:
            st.ref = setpoint.merged_into(st.ref)
            st.ref_t_us = setpoint.t_us
        if estimate is not None:
            st.fb_pos_m = estimate.pos_m.copy()
            st.fb_vel_m_s = estimate.vel_m_s.copy()
            st.est_t_us = estimate.t_us
        if setpoint is not None and st.step >= 0:
            # step 4 of step k−1: controller, rotor speeds, disturbance, RK4
            ref, pos, vel = st.ref, st.fb_pos_m, st.fb_vel_m_s
            if cfg.delayed_answers:
                ref, pos, vel = self._lockstep_carried()
            out = act(
                st.x,
                ref[None],
                pos[None],
                vel[None],
                cfg.params,
                cfg.gains,
                cfg.yaw_gains,
                cfg.dt_s,
                cfg.disturbance_sigma_m_s2,
                [self.rng],
                snap_feedforward=cfg.snap_feedforward,
                backend=cfg.backend,
            )
            st.x = out.next_state
            st.rotor_speed_sq = out.control.rotor_speed_sq[0]
            st.rotor_t_us = st.step * self.dt_us
        if tick is not None:
            self._on_tick(tick)

    def _use_neighbours(self, nb: Neighbours) -> None:
        """The fusion center re-selected the graph: measure these in-neighbours from the next
        step on, or send the truth to these out-neighbours. The compiled step is bound to the
        start's in-neighbours: the exact path (same numbers) flies from then on."""
        cfg = self.cfg
        if nb.relation in (Neighbours.OUT, Neighbours.OUT_MORE):
            ids = nb.ids if nb.relation == Neighbours.OUT else self.out_ids + nb.ids
            if ids != self.out_ids:
                self.out_ids = ids
                self.out_addrs = [cfg.truth_addrs[j] for j in ids]
            return
        if cfg.is_leader or nb.ids == self.in_ids:
            return
        self._say(f"in-neighbours now {list(nb.ids)} (were {list(self.in_ids)})")
        self.in_ids = nb.ids
        self.truth_link.accept_only(nb.ids)
        self.st.silent &= set(nb.ids)
        if self.fast is not None:
            self.fast.bind_board(None)
            self.fast = None

    def _lockstep_carried(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A `[latency]` lockstep run: the answer flown at this step was valid some steps ago
        (the fusion center delays it as its links would): carried to now as the in-process
        engine carries it (`gcs.latency.DelayLine.flown`), on this vehicle's own inertial
        data of each step since; uncompensated, as it came."""
        cfg, st = self.cfg, self.st
        acc_jerk = self._outputs(st.x, cfg.params)[:, 2:4]
        if not cfg.latency_compensation:
            self.lockstep_inertial.push(acc_jerk)
            return st.ref, st.fb_pos_m, st.fb_vel_m_s
        now_us = st.step * self.dt_us
        ref = taylor(st.ref, (now_us - st.ref_t_us) * 1e-6)
        age = (now_us - st.est_t_us) // self.dt_us
        kept = self.lockstep_inertial.recent()
        if not 0 <= age <= len(kept):
            raise VehicleError(
                f"vehicle {cfg.agent_id}: an estimate {age} steps old at step {st.step}, beyond "
                f"the {len(kept)} steps of inertial data kept"
            )
        pos, vel = carry_estimate(
            st.fb_pos_m[None], st.fb_vel_m_s[None], kept, np.array([age]), cfg.dt_s
        )
        self.lockstep_inertial.push(acc_jerk)
        return ref, pos[0], vel[0]

    def _on_tick(self, tick: Tick) -> None:
        cfg, st = self.cfg, self.st
        st.step = tick.step
        truth = self._outputs(st.x, cfg.params)[0]  # (4, 3)
        self._check_truth(truth, tick.step)
        self._publish_truth(tick.step, tick.t_us, truth)
        if cfg.dies_at_step is not None and tick.step >= cfg.dies_at_step:
            # where it is now is known; it measures and flies no more
            self._say(f"[[faults]] vehicle_loss at step {tick.step}: killing this process")
            os.kill(os.getpid(), signal.SIGKILL)
        if cfg.is_leader:
            z = sense(truth, None, cfg.orders, cfg.measurement_sigma, self.rng)
            frames = self._leader_frames(tick.t_us, z)
        else:
            have = self._neighbour_truth(tick.step, tick.t_us)
            frames = self._relative_frames(tick.t_us, truth, have)
        self._send_step(tick.step, tick.t_us, frames)

    def _publish_truth(self, step: int, t_us: int, truth: np.ndarray) -> None:
        if self.board is not None:
            # same host: to the out-neighbours and the evaluation at once, no datagram
            st = self.st
            self.board.write(self.cfg.agent_id, step, truth, st.rotor_t_us, st.rotor_speed_sq)
        else:
            self._send_truth(t_us, truth)

    def _leader_frames(self, t_us: int, z: np.ndarray) -> list:
        cfg = self.cfg
        return codec.encode_leader_measurement_payloads(
            LeaderMeasurement(cfg.agent_id, t_us, cfg.orders, z[:, 0, :])
        )

    def _relative_frames(self, t_us: int, truth: np.ndarray, have: dict[int, np.ndarray]) -> list:
        """Measure the in-neighbours whose truth came (all of them, unless one died)."""
        cfg = self.cfg
        ids = [j for j in self.in_ids if j in have]
        if not ids:
            return []
        nbr = np.stack([have[j] for j in ids])
        z = sense(truth, nbr, cfg.orders, cfg.measurement_sigma, self.rng)
        return codec.encode_relative_payloads(cfg.agent_id, ids, t_us, cfg.orders, z)

    def _send_step(self, step: int, t_us: int, frames: list) -> None:
        """The step's measurement frames, the HEARTBEAT (1 Hz sim time), the MQS_TICK_ACK."""
        cfg = self.cfg
        if step % self.steps_per_heartbeat == 0:
            frames.append(self._heartbeat())
        frames.append(codec.encode_tick_ack_payload(TickAck(cfg.agent_id, step, t_us)))
        self.link.send(frames, cfg.gcs_addr)

    def _send_truth(self, t_us: int, truth: np.ndarray) -> None:
        """The truth channel as datagrams: MQS_TRUTH to the out-neighbours, and with the ω²
        to the evaluation port."""
        cfg, st = self.cfg, self.st
        msg = codec.encode_truth(Truth(cfg.agent_id, t_us, truth))
        self.truth_link.send_many([msg], self.out_addrs)  # one signed datagram for all
        if cfg.truth_log_addr is not None:
            # evaluation only (the fusion center's filter never reads this port): the truth,
            # and the previous step's required ω² per rotor (rad²/s², ≤ 0 when infeasible);
            # every step, since the run's log and live view follow the flight step by step
            log = [msg]
            if st.rotor_speed_sq is not None:
                log.append(
                    mav.MAVLink_actuator_output_status_message(
                        st.rotor_t_us, 0b1111, [*map(float, st.rotor_speed_sq), *[0.0] * 28]
                    )
                )
            self.truth_link.send(log, cfg.truth_log_addr)

    def _neighbour_truth(self, step: int, t_us: int) -> dict[int, np.ndarray]:
        """The in-neighbours' truth of step `step` (time t_us) that came, {agent id: (4, 3)}.

        Waits for every in-neighbour not known to be silent, at most `truth_timeout_s`; one
        that misses that deadline is silent from then on (a dead vehicle must not stall its
        out-neighbours every step) until its truth comes again. With every vehicle alive this is
        all in-neighbours, so a lockstep step senses exactly as the in-process engine does.
        """
        cfg, st = self.cfg, self.st
        if self.board is not None:
            want = [j for j in self.in_ids if j not in st.silent]
            have = self.board.wait_truths(want, step, cfg.truth_timeout_s, lambda: self.running)
            # a silent neighbour's truth is looked for without waiting: it may have come back
            for j in st.silent - set(want):
                t = self.board.truth(j, step)
                if t is not None:
                    have[j] = t
            st.silent -= have.keys()
            self._note_missing(set(want) - have.keys())
            return have
        deadline = time.monotonic() + cfg.truth_timeout_s
        while True:
            for inbound in self.truth_link.receive():
                if inbound.msg.get_type() != "MQS_TRUTH":
                    continue
                t = codec.decode_truth(inbound.msg)
                st.truths.setdefault(t.t_us, {})[inbound.sysid] = t.derivs
            have = st.truths.get(t_us, {})
            st.silent -= have.keys()
            want = set(self.in_ids) - st.silent
            if want <= have.keys() or time.monotonic() >= deadline or not self.running:
                self._note_missing(want - have.keys())
                for old in [t for t in st.truths if t <= t_us]:
                    del st.truths[old]
                return dict(have)
            self.truth_link.wait(max(0.0, min(deadline - time.monotonic(), 0.05)))

    def _note_missing(self, missing: set[int]) -> None:
        """In-neighbours whose truth did not come within the timeout: silent from now on."""
        if missing:
            self.st.silent |= missing
            self._say(
                f"no truth from in-neighbour(s) {sorted(missing)} for "
                f"{self.cfg.truth_timeout_s:g} s; measuring the others"
            )


_FC_STEP_FRAMES = ("SET_POSITION_TARGET_LOCAL_NED", "MQS_TICK")


def _queue(due: deque, item: tuple) -> None:
    """Queue a received answer after the ones not yet due; one with the same stamp as the
    last queued (a duplicate, or an estimate resent) replaces it."""
    if due and due[-1][0] == item[0]:
        due[-1] = item
    else:
        due.append(item)
    if len(due) > MAX_DUE_ANSWERS:  # a vehicle held up that long flies on the newer ones
        due.popleft()


def _age_s(now_us: int, then_us: int) -> float:
    """How far (s) to carry a value of time then_us to now_us, bounded by MAX_EXTRAPOLATION_S."""
    return min(max(now_us - then_us, 0), int(MAX_EXTRAPOLATION_S * 1e6)) * 1e-6
