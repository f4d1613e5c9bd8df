"""What a vehicle does each step, in the one order both engines share (docs/conventions.md).

`sense` is step 1 (measurement noise drawn first), `act` is step 4 (controller, rotor speeds,
disturbance drawn second, RK4). The in-process engine calls them for every vehicle of the
batch; a vehicle process calls them for its one vehicle. Everything a vehicle receives over the
wire arrives rounded to the wire's float32; so does the neighbours' truth it measures against.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from estimator.gains import OuterLoopGains
from mavwire.codec import to_wire_precision
from vehicle_sim.controller import ControlOutput, YawGains, control
from vehicle_sim.dynamics import rk4_step
from vehicle_sim.params import QuadParams
from vehicle_sim.sensors import draw_disturbance, measure_absolute, measure_relative


def vehicle_generators(seed: int, n_agents: int) -> list[np.random.Generator]:
    """One generator per vehicle from the scenario seed (docs/conventions.md); a vehicle
    process keeps `vehicle_generators(seed, N)[agent_id - 1]`."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n_agents)]


def sense(
    own_truth: np.ndarray,
    neighbour_truth: np.ndarray | None,
    orders: Sequence[int],
    sigma: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """One vehicle's measurement (len(orders), rows, 3), rounded to wire precision.

    Leaders (neighbour_truth None) measure their own absolute orders; followers measure
    r_j − r_i to each in-neighbour, whose truth (k, 4, 3) came over the truth channel as
    float32. Sensors see every truth at that precision, the vehicle's own included, so that one
    rule holds for all (and the compiled swarm sensor gives the same bits).
    """
    own = to_wire_precision(own_truth)
    if neighbour_truth is None:
        z = measure_absolute(own, tuple(orders), sigma, rng)
    else:
        z = measure_relative(own, to_wire_precision(neighbour_truth), tuple(orders), sigma, rng)
    return to_wire_precision(z)


@dataclass(frozen=True)
class Actuation:
    """The result of step 4 for a batch: the next state and what the controller did."""

    next_state: np.ndarray  # (B, 14)
    control: ControlOutput


def act(
    x: np.ndarray,
    ref: np.ndarray,
    fb_pos_m: np.ndarray,
    fb_vel_m_s: np.ndarray,
    params: QuadParams,
    gains: OuterLoopGains,
    yaw_gains: YawGains,
    dt_s: float,
    disturbance_sigma_m_s2: float,
    rngs: Sequence[np.random.Generator],
    *,
    snap_feedforward: bool = False,
    substeps: int = 1,
    backend: str = "numpy",
) -> Actuation:
    """Controller on the told setpoint and estimate, then one RK4 step with the disturbance.

    x (B,14), ref (B,5,3), fb_pos_m / fb_vel_m_s (B,3); rngs has one generator per vehicle.
    backend "numpy" is the reference; "numba" runs the compiled twins of the same functions
    (`vehicle_sim.numba_backend`, equal to numpy to ≤ 1e-12 and bit-equal in our tests).
    """
    if backend == "numba":
        from vehicle_sim.numba_backend import control_fast as ctl
        from vehicle_sim.numba_backend import rk4_step_fast as rk4
    else:
        ctl, rk4 = control, rk4_step
    ctrl = ctl(
        x, ref, fb_pos_m, fb_vel_m_s, params, gains, yaw_gains, snap_feedforward=snap_feedforward
    )
    dist = np.stack([draw_disturbance(disturbance_sigma_m_s2, rng) for rng in rngs])
    if backend == "numba":
        nxt = rk4(x, ctrl.u_tilde, params, dt_s, disturbance_accel_m_s2=dist)
    else:
        nxt = rk4(x, ctrl.u_tilde, params, dt_s, disturbance_accel_m_s2=dist, substeps=substeps)
    return Actuation(nxt, ctrl)
