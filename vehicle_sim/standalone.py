"""One quadcopter without a fusion center, flown by any MAVLink ground station.

`mqs vehicle --standalone`: a third-party station that knows only common.xml (MAVProxy,
QGroundControl, MAVSDK, a pymavlink script) sees it (HEARTBEAT, positions, attitude, landed
state, the ArduCopter mode numbers), arms it, switches modes, takes off, moves it with
SET_POSITION_TARGET_LOCAL_NED or DO_REPOSITION and lands it; `Autopilot` is the vehicle side
of that conversation and `StandaloneVehicle` its process loop on the wall clock. It flies the
same `vehicle_sim.onboard` code as a swarm vehicle (`vehicle_sim.process`), with GPS-like
feedback of its own state.
"""

from __future__ import annotations

import signal
import sys
import time
from dataclasses import dataclass

import numpy as np

from estimator.gains import OuterLoopGains
from mavwire import codec, frame_kernels
from mavwire.clock import RealTimeClock
from mavwire.domain import (
    ArmCommand,
    Attitude,
    CommandAck,
    FlightMode,
    LandCommand,
    LeaderMeasurement,
    RepositionCommand,
    RequestMessage,
    SetModeCommand,
    Setpoint,
    TakeoffCommand,
    VehicleCommand,
    VehiclePose,
    VehicleStatus,
)
from mavwire.endpoint import Address, UdpEndpoint
from mavwire.errors import UnsupportedError
from mavwire.frames import GeodeticOrigin
from mavwire.generated import mqs as mav
from mavwire.ids import GCS_SYSID
from mavwire.inbox import decode_inbound
from mavwire.link import Link
from mavwire.signing import SigningKey
from vehicle_sim.controller import YawGains
from vehicle_sim.dynamics import output_derivatives
from vehicle_sim.onboard import act
from vehicle_sim.params import QuadParams
from vehicle_sim.process import HEARTBEAT_PERIOD_S, MAX_CATCH_UP_STEPS, ProcessConfigError
from vehicle_sim.state import EULER, POS, RATES, THRUST, THRUST_RATE, VEL, hover_state

TELEMETRY_HZ = 10.0
LANDED_HEIGHT_M = 0.02  # at or below this height, with a reference on the ground: touched down
LAND_SPEED_M_S = 0.5  # LAND's descent (ArduCopter's LAND_SPEED default, 50 cm/s)
ACCEPTED = mav.MAV_RESULT_ACCEPTED
DENIED = mav.MAV_RESULT_DENIED
UNSUPPORTED = mav.MAV_RESULT_UNSUPPORTED


_FLIGHT_COMMANDS = (ArmCommand, TakeoffCommand, SetModeCommand, LandCommand, RepositionCommand)


class StandaloneError(ProcessConfigError):
    """A standalone vehicle's setting is not valid."""


@dataclass(frozen=True)
class StandaloneConfig:
    """A vehicle flown by a third-party ground station (MAVProxy, QGroundControl, a script).

    No fusion center, no truth channel: it flies on its own inertial truth (the stand-in for an
    onboard estimator, since nothing else estimates it). It starts landed and disarmed in HOLD
    at ``start_xy_m`` (ENU, z = 0 on the ground) and steps on the wall clock × ``speedup``.
    Telemetry goes to ``station_addr`` and to every address a frame was accepted from.
    """

    agent_id: int
    params: QuadParams
    gains: OuterLoopGains
    yaw_gains: YawGains
    dt_s: float
    station_addr: Address
    origin: GeodeticOrigin
    start_xy_m: tuple[float, float] = (0.0, 0.0)
    bind_host: str = "127.0.0.1"
    bind_port: int = 0
    key: SigningKey | None = None
    speedup: float = 1.0
    telemetry_hz: float = TELEMETRY_HZ  # wall clock; HEARTBEAT is 1 Hz wall
    backend: str = "numba"

    def __post_init__(self) -> None:
        if not 1 <= self.agent_id <= 255 or self.agent_id == GCS_SYSID:
            raise StandaloneError(
                f"StandaloneConfig.agent_id={self.agent_id}; valid: 1..255 except {GCS_SYSID} "
                "(the fusion center's sysid)"
            )
        for name in ("dt_s", "speedup", "telemetry_hz"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise StandaloneError(f"StandaloneConfig.{name}={v!r}; valid: a finite number > 0")
        if not 0 <= self.bind_port <= 65535:
            raise StandaloneError(f"StandaloneConfig.bind_port={self.bind_port}; valid: 0..65535")
        if not all(np.isfinite(self.start_xy_m)) or len(self.start_xy_m) != 2:
            raise StandaloneError(
                f"StandaloneConfig.start_xy_m={self.start_xy_m!r}; valid: two finite metres"
            )


class Autopilot:
    """The standalone vehicle's flight logic, free of I/O: commands, setpoints, ground, steps.

    - Landed: on the ground (z = 0, level, at rest, rotors idle: thrust 0), whatever it is told.
    - Takeoff (armed, landed, in HOLD or GUIDED: ArduCopter takes a user takeoff in LOITER and
      GUIDED): rotors spin up to hover thrust, the reference becomes the ground point at the
      takeoff height; the paper's controller flies it there. In HOLD it then holds there.
    - HOLD: the reference is where the vehicle was when HOLD began (or its takeoff point), at
      rest; setpoints ignored.
    - GUIDED: SET_POSITION_TARGET_LOCAL_NED per axis: the components it gives replace the
      reference; orders above the lowest given one that it ignores get no feed-forward (0);
      orders below it (e.g. position under a velocity-only setpoint) integrate from where the
      vehicle was, so a velocity command moves the reference. DO_REPOSITION (armed, airborne;
      in GUIDED, or from any mode with its CHANGE_MODE flag, which switches to GUIDED): the
      reference becomes the target, at rest.
    - LAND (NAV_LAND, or the mode LAND): the reference descends at LAND_SPEED_M_S from where
      the vehicle is to the ground below it; setpoints ignored. At touchdown the vehicle
      disarms and is back in HOLD, as it started (ArduCopter's LAND disarms too; HOLD lets a
      station without custom modes arm and take off again). On the ground LAND disarms at
      once. Another mode ends the landing, holding where the vehicle is.
    - Touchdown: at or below LANDED_HEIGHT_M with the reference on the ground, or any ground
      contact while disarmed; below ground is clamped (z = 0, no downward velocity).
    - A forced disarm in the air stops the rotors: the vehicle falls to the ground.
    Yaw targets are not tracked: the paper's yaw loop regulates ψ to 0 (ENU east).
    """

    def __init__(self, cfg: StandaloneConfig) -> None:
        self.cfg = cfg
        self.step = 0  # steps integrated; the state is that of t = step · dt
        self.armed = False
        self.mode = FlightMode.HOLD
        self.landed = True
        self.x = hover_state(np.array([[*cfg.start_xy_m, 0.0]]), cfg.params)
        self.ref = np.zeros((5, 3))
        self.lowest = np.zeros(3, dtype=int)  # lowest order the station drives, per axis
        self.rng = np.random.default_rng(0)  # disturbance-free (σ = 0): never shifts a result
        self._rest_on_ground()

    # --- state -------------------------------------------------------------------------------

    @property
    def t_us(self) -> int:
        return self.step * int(round(self.cfg.dt_s * 1e6))

    def pose(self) -> VehiclePose:
        return VehiclePose(self.x[0, POS].copy(), float(self.x[0, EULER][2]))

    def truth(self) -> np.ndarray:
        """Position … jerk (4, 3) ENU; on the ground the ground holds it: all but position 0."""
        if self.landed:
            return np.vstack([self.x[0, POS], np.zeros((3, 3))])
        return output_derivatives(self.x, self.cfg.params)[0]

    def _rest_on_ground(self) -> None:
        x = self.x[0]
        x[POS.stop - 1] = 0.0
        x[VEL] = 0.0
        x[EULER.start : EULER.start + 2] = 0.0  # level; heading kept
        x[RATES] = 0.0
        x[THRUST] = 0.0  # rotors idle
        x[THRUST_RATE] = 0.0
        self.landed = True
        self._hold_here()

    def _hold_here(self) -> None:
        self.ref = np.vstack([self.x[0, POS], np.zeros((4, 3))])
        self.lowest[:] = 0

    # --- commands and setpoints ------------------------------------------------------------

    def command(self, cmd: VehicleCommand) -> int:
        """Apply a command; the MAV_RESULT to acknowledge it with."""
        if isinstance(cmd, ArmCommand):
            if cmd.arm:
                self.armed = True
                return ACCEPTED
            if not self.landed and not cmd.force:
                return DENIED  # disarming in the air needs the force flag (it falls)
            self.armed = False
            if not self.landed:
                self.x[0, THRUST] = 0.0
                self.x[0, THRUST_RATE] = 0.0
            return ACCEPTED
        if isinstance(cmd, TakeoffCommand):
            if not self.armed or self.mode == FlightMode.LAND or not self.landed:
                return DENIED  # needs: armed, HOLD or GUIDED, on the ground
            self.landed = False
            self.x[0, THRUST] = self.cfg.params.hover_thrust_n  # spin up
            self.ref = np.vstack([[*self.x[0, :2], cmd.height_m], np.zeros((4, 3))])
            self.lowest[:] = 0
            return ACCEPTED
        if isinstance(cmd, RepositionCommand):
            if not self.armed or self.landed:
                return DENIED  # needs: armed, airborne
            if self.mode != FlightMode.GUIDED:
                if not cmd.change_mode:
                    return DENIED  # HOLD and LAND ignore targets unless told to leave them
                self.mode = FlightMode.GUIDED
            self.ref = np.vstack([cmd.pos_m, np.zeros((4, 3))])
            self.lowest[:] = 0
            return ACCEPTED
        if isinstance(cmd, LandCommand):
            return self._land()
        if isinstance(cmd, SetModeCommand):
            if cmd.mode == FlightMode.LAND:
                return self._land()
            entering_hold = cmd.mode == FlightMode.HOLD and self.mode != FlightMode.HOLD
            if entering_hold or self.mode == FlightMode.LAND:
                self._hold_here()  # entering HOLD, or leaving LAND: stop where it is
            self.mode = cmd.mode
            return ACCEPTED
        return UNSUPPORTED

    def _land(self) -> int:
        if self.landed:
            self.armed = False  # already down: the landing is over
            self.mode = FlightMode.HOLD
            return ACCEPTED
        if self.mode != FlightMode.LAND:  # a repeated NAV_LAND goes on with the same descent
            self.mode = FlightMode.LAND
            self.ref = np.zeros((5, 3))
            self.ref[0] = self.x[0, POS]
            self.ref[1, 2] = -LAND_SPEED_M_S
            self.lowest[:] = (0, 0, 1)  # the height integrates the descent rate
        return ACCEPTED

    def setpoint(self, sp: Setpoint) -> bool:
        """Apply a setpoint; False (ignored) unless armed, airborne and GUIDED."""
        if self.mode != FlightMode.GUIDED or self.landed or not self.armed:
            return False
        valid = sp.ref_valid
        ref = sp.merged_into(self.ref)
        for a in range(3):
            given = np.flatnonzero(valid[:, a])
            if given.size == 0:
                continue
            low = int(given[0])
            ref[low + 1 :, a] = np.where(valid[low + 1 :, a], ref[low + 1 :, a], 0.0)
            if low > 0 and self.lowest[a] == 0:
                # a rate command starts from where the vehicle is, not from an old target
                ref[0, a] = self.x[0, a]
                if low > 1:
                    ref[1, a] = self.x[0, VEL.start + a]
            self.lowest[a] = low
        self.ref = ref
        return True

    # --- one step ----------------------------------------------------------------------------

    def warm_up(self) -> None:
        """Fly one step on scratch copies, so the compiled controller and integrator are
        loaded (compiled, on a cold cache: seconds) before the vehicle first talks: a ground
        station's first command must not silence its HEARTBEAT. Touches no state and draws
        from a scratch generator."""
        cfg = self.cfg
        x, ref = self.x.copy(), self.ref.copy()  # the same array kinds `advance` passes
        act(
            x, ref[None], x[:, POS], x[:, VEL], cfg.params, cfg.gains, cfg.yaw_gains, cfg.dt_s,
            0.0, [np.random.default_rng(0)], backend=cfg.backend,
        )  # fmt: skip

    def advance(self) -> None:
        """Integrate one Δt (on the ground: stay)."""
        cfg = self.cfg
        dt = cfg.dt_s
        if not self.landed:
            if self.armed:
                for a in range(3):
                    for o in range(int(self.lowest[a]) - 1, -1, -1):
                        self.ref[o, a] += self.ref[o + 1, a] * dt
                if self.mode == FlightMode.LAND and self.ref[0, 2] <= 0.0:
                    self.ref[:2, 2] = 0.0  # the descent reached the ground: it stops there
                    self.lowest[2] = 0
                out = act(
                    self.x,
                    self.ref[None],
                    self.x[:, POS],
                    self.x[:, VEL],
                    cfg.params,
                    cfg.gains,
                    cfg.yaw_gains,
                    dt,
                    0.0,
                    [self.rng],
                    backend=cfg.backend,
                )
                self.x = out.next_state
            else:  # rotors stopped in the air: ballistic
                x = self.x[0]
                x[VEL.stop - 1] -= cfg.params.gravity_m_s2 * dt
                x[POS] += x[VEL] * dt
            self._ground_contact()
        self.step += 1

    def _ground_contact(self) -> None:
        x = self.x[0]
        z = x[POS.stop - 1]
        if z <= 0.0:
            x[POS.stop - 1] = 0.0
            x[VEL.stop - 1] = max(0.0, x[VEL.stop - 1])
        if z <= LANDED_HEIGHT_M and (not self.armed or self.ref[0, 2] <= LANDED_HEIGHT_M):
            self._rest_on_ground()
            if self.mode == FlightMode.LAND:
                self.armed = False  # the landing is over: disarmed, in HOLD as at the start
                self.mode = FlightMode.HOLD

    # --- telemetry ---------------------------------------------------------------------------

    def heartbeat(self) -> mav.MAVLink_message:
        return codec.encode_heartbeat(VehicleStatus(self.cfg.agent_id, self.armed, self.mode))

    def landed_state(self) -> int:
        """MAV_LANDED_STATE: ON_GROUND when landed, LANDING while LAND descends, else IN_AIR."""
        if self.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode == FlightMode.LAND:
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def telemetry(self) -> list[mav.MAVLink_message]:
        """LOCAL_POSITION_NED (+ its higher-order companion), GLOBAL_POSITION_INT, ATTITUDE,
        EXTENDED_SYS_STATE."""
        cfg, t_us = self.cfg, self.t_us
        d = self.truth()
        yaw = float(self.x[0, EULER][2])
        frames = codec.encode_leader_measurement(
            LeaderMeasurement(cfg.agent_id, t_us, (0, 1, 2, 3), d)
        )
        frames.append(codec.encode_global_position(cfg.origin, t_us, d[0], d[1], yaw))
        frames.append(
            codec.encode_attitude(Attitude(cfg.agent_id, t_us, self.x[0, EULER], self.x[0, RATES]))
        )
        frames.append(codec.encode_extended_sys_state(self.landed_state()))
        return frames


class StandaloneVehicle:
    """The standalone vehicle's I/O loop: real-time steps, commands, acks, telemetry."""

    def __init__(self, cfg: StandaloneConfig, time_fn=time.monotonic) -> None:
        self.cfg = cfg
        self.pilot = Autopilot(cfg)
        # compiled code loaded before the socket exists (the flight's, and the scan of the
        # first datagram a station sends): nobody hears a vehicle silent while it compiles
        self.pilot.warm_up()
        frame_kernels.precompile()
        self.link = Link(UdpEndpoint(cfg.bind_host, cfg.bind_port), cfg.agent_id, 1, cfg.key)
        self.stations: set[Address] = {cfg.station_addr}
        self.time_fn = time_fn
        self.running = True
        self.skipped_steps = 0
        self._said: set[tuple] = set()  # refusals already printed (kind, command)

    @property
    def address(self) -> Address:
        return self.link.endpoint.address

    def stop(self, *_: object) -> None:
        self.running = False

    def run(self) -> int:
        cfg, pilot = self.cfg, self.pilot
        clock = RealTimeClock(int(round(cfg.dt_s * 1e6)), cfg.speedup, self.time_fn)
        next_hb = next_tel = self.time_fn()
        try:
            while self.running:
                k_now = clock.current_step()
                if k_now - pilot.step > MAX_CATCH_UP_STEPS:
                    # the machine fell far behind: jump sim time rather than spiral
                    self.skipped_steps += k_now - pilot.step - 1
                    pilot.step = k_now - 1
                while pilot.step < k_now:
                    pilot.advance()
                now = self.time_fn()
                if now >= next_hb:
                    self._broadcast([pilot.heartbeat()])
                    next_hb = now + HEARTBEAT_PERIOD_S
                if now >= next_tel:
                    self._broadcast(pilot.telemetry())
                    next_tel = now + 1.0 / cfg.telemetry_hz
                wait = min(clock.wall_until_step_s(pilot.step + 1), next_hb - now, next_tel - now)
                if self.link.wait(max(0.0, wait)):
                    self.handle(self.link.receive())
        finally:
            self.link.close()
        return 0

    def _broadcast(self, msgs: list) -> None:
        for addr in self.stations:
            self.link.send(msgs, addr)

    def handle(self, frames) -> None:
        """Commands (answered with COMMAND_ACK to the sender) and setpoints addressed to us."""
        cfg, pilot = self.cfg, self.pilot
        dec = decode_inbound(frames, pose=pilot.pose(), origin=cfg.origin)
        for inbound, obj in dec.items:
            self.stations.add(inbound.addr)
            if isinstance(obj, _FLIGHT_COMMANDS):
                if obj.target_id == cfg.agent_id:
                    self._ack(inbound, pilot.command(obj), obj)
            elif isinstance(obj, RequestMessage):
                if obj.target_id == cfg.agent_id:
                    self._answer(inbound, obj)
            elif isinstance(obj, Setpoint) and obj.agent_id == cfg.agent_id:
                pilot.setpoint(obj)
        for inbound, err in dec.rejected:
            self.stations.add(inbound.addr)
            msg = inbound.msg
            if getattr(msg, "target_system", cfg.agent_id) != cfg.agent_id:
                continue
            if msg.get_type() == "HEARTBEAT":
                continue  # a station's own heartbeat: its presence, not a command to us
            said = (msg.get_type(), getattr(msg, "command", None))
            if said not in self._said:  # once per kind: stations repeat what they ask
                self._said.add(said)
                print(f"vehicle {cfg.agent_id}: refused {msg.get_type()}: {err}", file=sys.stderr)
            if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
                result = UNSUPPORTED if isinstance(err, UnsupportedError) else DENIED
                self._ack(inbound, result, None)

    def _answer(self, inbound, req: RequestMessage) -> None:
        """A REQUEST_MESSAGE (or GET_HOME_POSITION, REQUEST_AUTOPILOT_CAPABILITIES): its
        COMMAND_ACK, then the message, to the station that asked; UNSUPPORTED for a message
        this vehicle does not send."""
        cfg, pilot = self.cfg, self.pilot
        makers = {
            mav.MAVLINK_MSG_ID_HOME_POSITION: lambda: codec.encode_home_position(
                cfg.origin, pilot.t_us
            ),
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda: codec.encode_autopilot_version(
                cfg.agent_id
            ),
            mav.MAVLINK_MSG_ID_SYS_STATUS: codec.encode_sys_status,
            mav.MAVLINK_MSG_ID_HEARTBEAT: pilot.heartbeat,
        }
        make = makers.get(req.message_id)
        self._ack(inbound, UNSUPPORTED if make is None else ACCEPTED, None)
        if make is not None:
            self.link.send([make()], inbound.addr)

    def _ack(self, inbound, result: int, cmd: object) -> None:
        msg = inbound.msg
        # SET_MODE has no command field: ArduPilot acks it with the message's id instead
        command = msg.get_msgId() if msg.get_type() == "SET_MODE" else msg.command
        ack = CommandAck(self.cfg.agent_id, inbound.sysid, command, result)
        self.link.send([codec.encode_command_ack(ack)], inbound.addr)
        if cmd is not None:
            verdict = "accepted" if result == ACCEPTED else f"refused (MAV_RESULT {result})"
            print(f"vehicle {self.cfg.agent_id}: {cmd} {verdict}", file=sys.stderr, flush=True)


def run_standalone(cfg: StandaloneConfig) -> int:
    """Run a standalone vehicle until SIGTERM/SIGINT."""
    v = StandaloneVehicle(cfg)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, v.stop)
    print(f"vehicle {cfg.agent_id} standalone on {v.address[0]}:{v.address[1]}", flush=True)
    return v.run()
