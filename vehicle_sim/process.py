"""One simulated quadcopter as its own process, speaking MAVLink 2 over UDP.

Lockstep protocol, step k (docs/wire.md):
  fusion center → vehicle: [SET_POSITION_TARGET_LOCAL_NED + MQS_SETPOINT_HIGHER_ORDER +
                            ODOMETRY of step k−1 (k ≥ 1)] + MQS_TICK(k)
  vehicle: integrate x_{k−1} → x_k on that setpoint (step 4 of docs/conventions.md), then for
           the tick: send its truth x_k to its out-neighbours' truth ports (and to the log's
           truth port), wait for its in-neighbours' truth of step k, sense (step 1), and reply
  vehicle → fusion center: [measurement frames…, HEARTBEAT (1 Hz sim time), MQS_TICK_ACK(k)]

The vehicle never runs ahead: it only integrates when the fusion center's setpoint arrives.
If nothing comes from the fusion center for `setpoint_timeout_s` (wall time), it holds its
position on its own clock (HOLD mode, reported in its HEARTBEAT) until setpoints resume.

The process runs the same `vehicle_sim.onboard` code as the in-process engine, for a batch of
one vehicle, with its own generator, so both engines give the same numbers.
"""

from __future__ import annotations

import signal
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from estimator.gains import OuterLoopGains
from mavwire import codec
from mavwire.domain import (
    FlightMode,
    LeaderMeasurement,
    RelativeMeasurement,
    Setpoint,
    StateEstimate,
    Tick,
    TickAck,
    Truth,
    VehiclePose,
    VehicleStatus,
)
from mavwire.endpoint import Address, UdpEndpoint
from mavwire.generated import mqs as mav
from mavwire.inbox import decode_inbound
from mavwire.link import Link
from mavwire.signing import SigningKey
from vehicle_sim.controller import YawGains
from vehicle_sim.dynamics import output_derivatives
from vehicle_sim.onboard import act, sense, vehicle_generators
from vehicle_sim.params import QuadParams
from vehicle_sim.state import EULER, hover_state

GCS_SYSID = 250
HEARTBEAT_PERIOD_S = 1.0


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
    setpoint_timeout_s: float = 2.0
    truth_timeout_s: float = 5.0
    backend: str = "numba"  # "numpy": the reference path (same numbers, slower)

    @property
    def is_leader(self) -> bool:
        return self.agent_id <= 3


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
    rotor_speed_sq: np.ndarray | None = None  # (4,) of the last control step, rad²/s²
    rotor_t_us: int = 0


class VehicleProcess:
    """The vehicle's loop; `run()` until SIGTERM/SIGINT."""

    def __init__(self, cfg: VehicleConfig) -> None:
        self.cfg = cfg
        self.rng = vehicle_generators(cfg.seed, cfg.n_agents)[cfg.agent_id - 1]
        self.link = Link(UdpEndpoint(cfg.bind_host, 0), cfg.agent_id, 1, cfg.key)
        truth_port = cfg.truth_addrs[cfg.agent_id][1]
        self.truth_link = Link(
            UdpEndpoint(cfg.bind_host, truth_port), cfg.agent_id, 1, cfg.key, link_id=1
        )
        x = hover_state(np.array([cfg.start_pos_m]), cfg.params)
        self.st = VehicleState(
            x=x,
            ref=np.vstack([np.asarray(cfg.start_pos_m, dtype=float), np.zeros((4, 3))]),
            fb_pos_m=np.asarray(cfg.start_pos_m, dtype=float),
            fb_vel_m_s=np.zeros(3),
        )
        self.running = True
        self.dt_us = int(round(cfg.dt_s * 1e6))
        self.steps_per_heartbeat = max(1, int(round(HEARTBEAT_PERIOD_S / cfg.dt_s)))

    # --- the loop --------------------------------------------------------------------------

    def run(self) -> int:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._stop)
        next_hb = 0.0
        try:
            while self.running:
                now = time.monotonic()
                if self.st.step < 0 and now >= next_hb:
                    # before the first tick: announce ourselves so the fusion center routes to us
                    self.link.send([self._heartbeat()], self.cfg.gcs_addr)
                    next_hb = now + 0.2
                if not self.link.wait(0.05):
                    self._watchdog()
                    continue
                self._handle(self.link.receive())
        finally:
            self.link.close()
            self.truth_link.close()
        return 0

    def _stop(self, *_: object) -> None:
        self.running = False

    def _watchdog(self) -> None:
        st = self.st
        if st.step < 0 or st.mode == FlightMode.HOLD:
            return
        if time.monotonic() - st.last_fc_wall_s > self.cfg.setpoint_timeout_s:
            st.mode = FlightMode.HOLD
            print(
                f"vehicle {self.cfg.agent_id}: no setpoint for {self.cfg.setpoint_timeout_s:g} s"
                " — holding position",
                file=sys.stderr,
                flush=True,
            )
            self._hold()

    def _hold(self) -> None:
        """Hold the last position on the vehicle's own clock while the fusion center is silent.

        Without the fusion center a follower has no estimate; holding flies on the onboard
        inertial truth (the stand-in for an onboard estimator), at real time.
        """
        st = self.st
        hold_ref = np.vstack([st.x[0, :3], np.zeros((4, 3))])
        next_t = time.monotonic()
        while self.running and st.mode == FlightMode.HOLD:
            out = act(
                st.x,
                hold_ref[None],
                st.x[:, :3],
                st.x[:, 3:6],
                self.cfg.params,
                self.cfg.gains,
                self.cfg.yaw_gains,
                self.cfg.dt_s,
                0.0,
                [np.random.default_rng(0)],  # hold draws do not touch the run's generator
            )
            st.x = out.next_state
            next_t += self.cfg.dt_s
            if self.link.wait(max(0.0, next_t - time.monotonic())):
                frames = self.link.receive()
                if frames:
                    st.mode = FlightMode.GUIDED
                    st.last_fc_wall_s = time.monotonic()
                    self._handle(frames)
                    return

    # --- messages --------------------------------------------------------------------------

    def _pose(self) -> VehiclePose:
        return VehiclePose(self.st.x[0, :3].copy(), float(self.st.x[0, EULER][2]))

    def _heartbeat(self):
        return codec.encode_heartbeat(VehicleStatus(self.cfg.agent_id, self.st.armed, self.st.mode))

    def _handle(self, frames) -> None:
        cfg, st = self.cfg, self.st
        dec = decode_inbound(frames, own_id=cfg.agent_id, pose=self._pose())
        setpoint: Setpoint | None = None
        estimate: StateEstimate | None = None
        tick: Tick | None = None
        for inbound, obj in dec.items:
            if inbound.sysid != GCS_SYSID and not isinstance(obj, Setpoint):
                continue
            if isinstance(obj, Setpoint) and obj.agent_id == cfg.agent_id:
                setpoint = obj
            elif isinstance(obj, StateEstimate):
                estimate = obj
            elif isinstance(obj, Tick) and obj.target_id in (0, cfg.agent_id):
                tick = obj
        if setpoint is None and estimate is None and tick is None:
            return
        st.last_fc_wall_s = time.monotonic()
        if setpoint is not None:
            st.ref = setpoint.merged_into(st.ref)
        if estimate is not None:
            st.fb_pos_m = estimate.pos_m.copy()
            st.fb_vel_m_s = estimate.vel_m_s.copy()
        if setpoint is not None and st.step >= 0:
            # step 4 of step k−1: controller, rotor speeds, disturbance, RK4
            out = act(
                st.x,
                st.ref[None],
                st.fb_pos_m[None],
                st.fb_vel_m_s[None],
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

    def _on_tick(self, tick: Tick) -> None:
        cfg, st = self.cfg, self.st
        st.step = tick.step
        truth = output_derivatives(st.x, cfg.params)[0]  # (4, 3)
        own = Truth(cfg.agent_id, tick.t_us, truth)
        msg = codec.encode_truth(own)
        for j in cfg.out_neighbour_ids:
            self.truth_link.send([msg], cfg.truth_addrs[j])
        if cfg.truth_log_addr is not None:
            # evaluation only (the fusion center's filter never reads this port): the truth,
            # and the previous step's required ω² per rotor (rad²/s², ≤ 0 when infeasible)
            log = [msg]
            if st.rotor_speed_sq is not None:
                log.append(
                    mav.MAVLink_actuator_output_status_message(
                        st.rotor_t_us, 0b1111, [*map(float, st.rotor_speed_sq), *[0.0] * 28]
                    )
                )
            self.truth_link.send(log, cfg.truth_log_addr)
        frames = []
        if cfg.is_leader:
            z = sense(truth, None, cfg.orders, cfg.measurement_sigma, self.rng)
            frames += codec.encode_leader_measurement(
                LeaderMeasurement(cfg.agent_id, tick.t_us, cfg.orders, z[:, 0, :])
            )
        else:
            nbr = self._neighbour_truth(tick.t_us)
            if nbr is None:
                return  # a neighbour's truth never came: no measurement this step (counted)
            z = sense(truth, nbr, cfg.orders, cfg.measurement_sigma, self.rng)
            for r, j in enumerate(cfg.in_neighbour_ids):
                frames.append(
                    codec.encode_relative_measurement(
                        RelativeMeasurement(cfg.agent_id, j, tick.t_us, cfg.orders, z[:, r, :])
                    )
                )
        if tick.step % self.steps_per_heartbeat == 0:
            frames.append(self._heartbeat())
        frames.append(codec.encode_tick_ack(TickAck(cfg.agent_id, tick.step, tick.t_us)))
        self.link.send(frames, cfg.gcs_addr)

    def _neighbour_truth(self, t_us: int) -> np.ndarray | None:
        """The in-neighbours' truth of time t_us, (k, 4, 3) in the listed order."""
        cfg, st = self.cfg, self.st
        want = set(cfg.in_neighbour_ids)
        deadline = time.monotonic() + cfg.truth_timeout_s
        while True:
            for inbound in self.truth_link.receive():
                if inbound.msg.get_type() != "MQS_TRUTH":
                    continue
                t = codec.decode_truth(inbound.msg)
                st.truths.setdefault(t.t_us, {})[inbound.sysid] = t.derivs
            have = st.truths.get(t_us, {})
            if want <= have.keys():
                out = np.stack([have[j] for j in cfg.in_neighbour_ids])
                for old in [t for t in st.truths if t <= t_us]:
                    del st.truths[old]
                return out
            left = deadline - time.monotonic()
            if left <= 0 or not self.running:
                return None
            self.truth_link.wait(min(left, 0.05))


def run_vehicle(cfg: VehicleConfig) -> int:
    """Run a vehicle process until it is told to stop."""
    return VehicleProcess(cfg).run()
