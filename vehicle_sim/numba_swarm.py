"""The whole swarm's onboard step in two compiled calls, for the in-process engine.

`observe` = true outputs, the wire's reach check, the wire rounding of the truth the
followers measure against, sensing and the wire rounding of the measurements; `act` =
controller then RK4 with the step's disturbance. They call the very kernels of
`numba_backend` and `numba_sensing` in the engine's order (docs/conventions.md), so the numbers
are bit-identical to calling those one by one; what goes is the Python between them (argument
checks, parameter packing, result objects): at N = 8 the two calls took 16 µs a step here,
the separate calls with their checks about 40 µs (measured at somewhat different loads).
Inputs are trusted: the engine builds them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit, typed

from vehicle_sim.controller import SingularityTolerance, YawGains
from vehicle_sim.numba_backend import control_kernel, outputs_kernel, pack_params, rk4_kernel
from vehicle_sim.numba_sensing import sense_kernel
from vehicle_sim.params import QuadParams
from vehicle_sim.swarm_sensing import N_LEADERS, SensingPlan


@njit(cache=True)
def _to_wire(a):  # pragma: no cover - compiled
    """float32 rounding (nearest, ties to even), as mavwire.codec.to_wire_precision."""
    return a.astype(np.float32).astype(np.float64)


@njit(cache=True)
def observe_kernel(
    x, pp, limit, rngs, offsets, owner, target, orders, meas_index, dist_index, sig, sig_d
):  # pragma: no cover - compiled
    truth = outputs_kernel(x, pp)
    n = truth.shape[0]
    gone = np.zeros(n, dtype=np.bool_)
    any_gone = False
    for i in range(n):
        for o in range(4):
            for a in range(3):
                if not abs(truth[i, o, a]) <= limit[o]:
                    gone[i] = True
                    any_gone = True
    if any_gone:  # the run ends here; nothing is sensed
        return truth, np.zeros((orders.size, owner.size, 3)), np.zeros((n, 3)), gone, True
    meas, dist = sense_kernel(
        rngs, offsets, owner, target, orders, meas_index, dist_index, _to_wire(truth), sig,
        sig_d, N_LEADERS,
    )  # fmt: skip
    return truth, _to_wire(meas), dist, gone, False


@njit(cache=True)
def act_kernel(
    x, ref, fb_pos, fb_vel, pp, kg, k_psi1, k_psi2, snap_ff, margin, dist, dt
):  # pragma: no cover
    u_tilde, _, _, _, w2, singular, _ = control_kernel(
        x, ref, fb_pos, fb_vel, pp, kg, k_psi1, k_psi2, snap_ff, margin
    )
    return rk4_kernel(x, u_tilde, pp, dist, True, dt, 1), w2, singular


class SwarmKernels:
    """The N vehicles of one run, bound to their parameters, gains and generators.

    Args:
        plan: the swarm's sensing rows.
        rngs: one generator per vehicle (advanced by every :meth:`observe`).
        params, gains (OuterLoopGains), yaw_gains, snap_feedforward, dt_s: as the scenario.
        truth_limit: per order 0..3, the largest magnitude the wire carries.
    """

    def __init__(
        self,
        plan: SensingPlan,
        rngs: Sequence[np.random.Generator],
        params: QuadParams,
        gains: object,
        yaw_gains: YawGains,
        snap_feedforward: bool,
        dt_s: float,
        truth_limit: Sequence[float],
    ) -> None:
        self._plan = plan
        pp = pack_params(params)
        kg = np.array([gains.k1_jerk, gains.k2_acc, gains.k3_vel, gains.k4_pos], dtype=float)
        limit = np.asarray(truth_limit, dtype=float)[:4].copy()
        orders = np.array(plan.orders, dtype=np.int64)
        #: `observe_kernel`'s arguments after the state, before the noise σs
        self.observe_args = (
            pp, limit, typed.List(rngs), plan.offsets, plan.row_owner, plan.row_target, orders,
            plan.meas_index, plan.dist_index,
        )  # fmt: skip
        #: `act_kernel`'s arguments after the state and setpoint, before the disturbance
        self.act_args = (
            pp, kg, float(yaw_gains.k_psi1_rate), float(yaw_gains.k_psi2_angle),
            bool(snap_feedforward), float(SingularityTolerance().min_margin),
        )  # fmt: skip
        self.dt_s = float(dt_s)

    def observe(
        self, x: np.ndarray, sigma: float, sigma_d: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
        """truth (N, 4, 3); measurements (len(orders), m0, 3) in C0 row order, wire-rounded;
        the step's disturbance (N, 3); which vehicles left the wire's range (N,) bool, and
        whether any did (then nothing is sensed and no generator is advanced)."""
        return observe_kernel(x, *self.observe_args, float(sigma), float(sigma_d))

    def act(
        self,
        x: np.ndarray,
        ref: np.ndarray,
        fb_pos_m: np.ndarray,
        fb_vel_m_s: np.ndarray,
        dist: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """next state (N, 14), required rotor speeds squared (N, 4), singular (N,)."""
        return act_kernel(x, ref, fb_pos_m, fb_vel_m_s, *self.act_args, dist, self.dt_s)
