"""The engine's closed loop compiled whole, for the stretches where no Python is needed.

Once the filter's covariance is held (estimator.filters, `freeze_rtol`) and every measurement
row arrives, a step of the in-process engine is four compiled pieces and nothing else:
the vehicles' `observe` (vehicle_sim.numba_swarm), the fixed-gain filter update
(`estimator.filters.stacked_posterior`), the setpoints (`gcs.fusion.setpoints_kernel`) and the
vehicles' `act`. `CompiledLoop.fly` runs many such steps in one call: the per-step Python
around them (argument checks, dispatch, result objects), about two thirds of a step at N = 8,
is paid once per block instead. The pieces are the very functions the per-step path calls, in
the same order, so the numbers are bit-identical (tests/test_compiled_loop.py).

It is used only when nothing watches individual steps: no observers, no emulated loss.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from estimator.errors import FilterError
from estimator.filters import stacked_posterior
from estimator.network import N_ORDERS
from gcs.fusion import WIRE_LIMITS, FusionCenter, first_beyond_wire, setpoints_kernel
from vehicle_sim.numba_swarm import SwarmKernels, act_kernel, observe_kernel
from vehicle_sim.state import EULER

#: `_fly` outcomes
_DONE, _GONE, _NON_FINITE, _ESCAPED = 0, 1, 2, 3


@njit(cache=True)
def _fly(
    k0, k1, x, xt, lead_all, stacked, alpha, observe_args, act_args, sig, sig_d, dt, e0,
    limits, pos_true, pos_est, euler, w2, singular,
):  # pragma: no cover - compiled  # fmt: skip
    """Steps k0 … k1−1 (k0 ≥ 1). Returns (status, step reached, state, posterior, and the last
    step's previous posterior, input and measurements, and the agent beyond the wire).
    On _GONE the step reached was not flown and no generator was advanced for it; on
    _NON_FINITE its posterior was not kept; on _ESCAPED (a setpoint or own estimate beyond the
    wire's `limits`, as `first_beyond_wire` says for the per-step path) it was not flown either
    and the run ends there. observe_args, act_args: `SwarmKernels`'s."""
    n = x.shape[0]
    n_orders = observe_args[6].size
    m0 = observe_args[4].size
    xt_prev = xt
    ut = np.zeros((3, N_ORDERS * 3))
    yt = np.zeros((3, n_orders * m0))
    for k in range(k0, k1):
        truth, meas, dist, gone, any_gone = observe_kernel(x, *observe_args, sig, sig_d)
        if any_gone:
            return _GONE, k, x, xt, xt_prev, ut, yt, -1
        # the filter's layouts: u (3, order·3 + leader), y (3, order·m0 + row)
        lead_prev = lead_all[k - 1]
        u_k = np.empty((3, N_ORDERS * 3))
        for a in range(3):
            for o in range(N_ORDERS):
                for j in range(3):
                    u_k[a, o * 3 + j] = lead_prev[a, o, j]
        y_k = np.empty((3, n_orders * m0))
        for a in range(3):
            for o in range(n_orders):
                for r in range(m0):
                    y_k[a, o * m0 + r] = meas[o, r, a]
        post = stacked_posterior(xt, u_k, y_k, stacked)
        if not np.isfinite(post).all():
            return _NON_FINITE, k, x, xt, xt_prev, ut, yt, -1
        est = post.reshape((3, N_ORDERS, n))
        ref, own = setpoints_kernel(est, lead_all[k], alpha)
        escaped = first_beyond_wire(ref, own[0], own[1], limits)
        if escaped >= 0:
            return _ESCAPED, k, x, xt, xt_prev, ut, yt, escaped
        x_next, w2_k, sing_k = act_kernel(x, ref, own[0], own[1], *act_args, dist, dt)
        for i in range(n):
            for a in range(3):
                pos_true[k, i, a] = x[i, a]
                pos_est[k, i, a] = est[a, 0, i]
                euler[k, i, a] = x[i, e0 + a]
            for r in range(4):
                w2[k, i, r] = w2_k[i, r]
            singular[k, i] = sing_k[i]
        xt_prev, ut, yt = xt, u_k, y_k
        xt = post
        x = x_next
    return _DONE, k1, x, xt, xt_prev, ut, yt, -1


class CompiledLoop:
    """Flies stretches of one engine run in compiled code; bound to the run's vehicles, fusion
    center and output arrays (series of `gcs.engine.RunSeries`, rotor speeds squared w2 and the
    singular flags, written in place)."""

    def __init__(
        self,
        kernels: SwarmKernels,
        fusion: FusionCenter,
        sigma: float,
        sigma_d: float,
        pos_true_m: np.ndarray,
        pos_est_m: np.ndarray,
        euler_rad: np.ndarray,
        w2: np.ndarray,
        singular: np.ndarray,
    ) -> None:
        self.kernels = kernels
        self.fusion = fusion
        self.sigma, self.sigma_d = float(sigma), float(sigma_d)
        self._out = (pos_true_m, pos_est_m, euler_rad, w2, singular)

    def fly(self, k0: int, k1: int, x: np.ndarray) -> tuple[int, np.ndarray, int | None]:
        """Fly steps k0 … k1−1 if the filter's gain is fixed for all rows; returns the first step
        not flown (k0 when none was), the state there, and the 0-based agent whose setpoint or
        estimate of that step the wire could not carry (None if none: the per-step path then
        carries on from that step exactly as if it had flown the ones before; else the closed
        loop diverged there and the run ends)."""
        fusion = self.fusion
        state = fusion.filter.fixed_gain_state()
        if state is None or k0 < 1 or k1 <= k0:
            return k0, x, None
        kn = self.kernels
        status, k, x, xt, xt_prev, ut, yt, escaped = _fly(
            k0, k1, x, state[1], fusion.lead_all, state[0], fusion.alpha, kn.observe_args,
            kn.act_args, self.sigma, self.sigma_d, kn.dt_s, EULER.start, WIRE_LIMITS, *self._out,
        )  # fmt: skip
        if k > k0:
            fusion.filter.commit_fixed_steps(k - k0, xt_prev, ut, yt, xt)
            fusion.advance_to(k)
        if status == _NON_FINITE:
            raise FilterError("the estimate became non-finite (covariance or state overflow)")
        return k, x, (int(escaped) if status == _ESCAPED else None)
