"""Vehicle-side step cost: truth derivatives + sensors + controller + rotor speeds + RK4.

Prints a table of µs per closed-loop step for a batch of N vehicles, three ways, each as a
ratio against a plain per-vehicle Python loop (batch of one per call) run in the same process:

- ``loop``: per vehicle, ``output_derivatives``, ``measure_*``/``draw_disturbance``,
  ``control``, ``rotor_speeds``, ``rk4_step`` (the reference, batch 1);
- ``numpy``: the same functions over the whole batch, sensing via ``sense_swarm``;
- ``numba``: the compiled backend for truth, controller and RK4, sensing via
  ``SwarmSensorFast`` (same draws from the same per-vehicle generators).

Then a 640 s mission at N = 8 (64 000 steps) of the vehicle side alone, and numba's compile
time measured on fresh, uncached copies of the kernels. Run: ``python bench/bench_vehicle.py``
(``--quick`` for fewer repetitions, ``--full-numpy`` to also fly the mission with numpy).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from numba import njit

from estimator.gains import OuterLoopGains
from vehicle_sim import numba_backend as nb
from vehicle_sim import numba_sensing
from vehicle_sim import state as st
from vehicle_sim.controller import YawGains, control
from vehicle_sim.dynamics import output_derivatives, rk4_step
from vehicle_sim.numba_sensing import SwarmSensorFast
from vehicle_sim.params import QuadParams
from vehicle_sim.rotors import rotor_speeds
from vehicle_sim.sensors import draw_disturbance, measure_absolute, measure_relative
from vehicle_sim.swarm_sensing import SensingPlan, sense_swarm

PARAMS = QuadParams()
GAINS = OuterLoopGains()
YAW = YawGains()
DT_S = 0.01
ORDERS = (0, 1, 2, 3)
SIGMA = 0.1


class Swarm:
    """N vehicles hovering on a line, followers measuring their three predecessors."""

    def __init__(self, n: int, seed: int = 0) -> None:
        self.n = n
        pos = np.zeros((n, 3))
        pos[:, 0] = np.arange(n) * 2.0
        pos[:, 2] = 10.0
        self.x = st.hover_state(pos, PARAMS)
        self.ref = np.zeros((n, 5, 3))
        self.ref[:, 0] = pos + 0.05  # a small offset so the controller works
        edges = [(i, j) for i in range(3, n) for j in (i - 3, i - 2, i - 1)]
        self.plan = SensingPlan(n, tuple(edges), ORDERS)
        self.nbrs = [[j for (f, j) in edges if f == i] for i in range(n)]
        self.rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]
        self.fast_sensor = SwarmSensorFast(self.plan, self.rngs)  # built once per run


def step_loop(sw: Swarm) -> None:
    truth = np.concatenate([output_derivatives(sw.x[i : i + 1], PARAMS) for i in range(sw.n)])
    new = np.empty_like(sw.x)
    for i in range(sw.n):
        rng = sw.rngs[i]
        if i < 3:
            measure_absolute(truth[i], ORDERS, SIGMA, rng)
        else:
            measure_relative(truth[i], truth[sw.nbrs[i]], ORDERS, SIGMA, rng)
        d = draw_disturbance(SIGMA, rng)[None, :]
        xi = sw.x[i : i + 1]
        out = control(xi, sw.ref[i : i + 1], xi[:, st.POS], xi[:, st.VEL], PARAMS, GAINS, YAW)
        rotor_speeds(out.rotor_speed_sq)
        new[i] = rk4_step(xi, out.u_tilde, PARAMS, DT_S, d)[0]
    sw.x = new


def step_numpy(sw: Swarm) -> None:
    truth = output_derivatives(sw.x, PARAMS)
    _, dist = sense_swarm(sw.plan, truth, SIGMA, SIGMA, sw.rngs)
    out = control(sw.x, sw.ref, sw.x[:, st.POS], sw.x[:, st.VEL], PARAMS, GAINS, YAW)
    rotor_speeds(out.rotor_speed_sq)
    sw.x = rk4_step(sw.x, out.u_tilde, PARAMS, DT_S, dist)


def step_numba(sw: Swarm) -> None:
    truth = nb.output_derivatives_fast(sw.x, PARAMS)
    _, dist = sw.fast_sensor.sense(truth, SIGMA, SIGMA)
    out = nb.control_fast(sw.x, sw.ref, sw.x[:, st.POS], sw.x[:, st.VEL], PARAMS, GAINS, YAW)
    rotor_speeds(out.rotor_speed_sq)
    sw.x = nb.rk4_step_fast(sw.x, out.u_tilde, PARAMS, DT_S, dist)


def time_per_step(step, n: int, reps: int) -> float:
    """Best-of-3 mean seconds per step over ``reps`` steps (setup excluded)."""
    best = np.inf
    sw = Swarm(n)
    for _ in range(3):
        step(sw)  # warm-up (and numba cache load)
        t0 = time.perf_counter()
        for _ in range(reps):
            step(sw)
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def compile_seconds() -> float:
    """Compile fresh, uncached copies of the kernels on the bench's argument types."""
    sw = Swarm(8)
    pp = nb.pack_params(PARAMS)
    kg = np.array([GAINS.k1_jerk, GAINS.k2_acc, GAINS.k3_vel, GAINS.k4_pos])
    t0 = time.perf_counter()
    deriv = njit(nb._deriv_one.py_func)
    rk4 = njit(nb.rk4_kernel.py_func)
    ctrl = njit(nb.control_kernel.py_func)
    outs = njit(nb.outputs_kernel.py_func)
    deriv(sw.x[0], np.zeros(4), pp, 0.0, 0.0, 0.0, np.empty(14))
    ctrl(sw.x, sw.ref, sw.x[:, :3], sw.x[:, 3:6], pp, kg, 10.0, 35.0, False, 1e-3)
    rk4(sw.x, np.zeros((8, 4)), pp, np.zeros((8, 3)), True, DT_S, 1)
    outs(sw.x, pp)
    plan = sw.plan
    sense = njit(numba_sensing.sense_kernel.py_func)
    sense(
        sw.fast_sensor._rngs,
        plan.offsets,
        plan.row_owner,
        plan.row_target,
        np.array(plan.orders),
        plan.meas_index,
        plan.dist_index,
        np.zeros((8, 4, 3)),
        0.1,
        0.1,
        3,
    )
    return time.perf_counter() - t0


def mission_seconds(step, n: int, steps: int) -> float:
    sw = Swarm(n)
    step(sw)
    t0 = time.perf_counter()
    for _ in range(steps):
        step(sw)
    elapsed = time.perf_counter() - t0
    assert np.all(np.isfinite(sw.x)), "the swarm diverged"
    return elapsed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--full-numpy", action="store_true", help="also fly the mission with numpy")
    args = ap.parse_args()
    targets_us = {8: 150.0, 1024: 2000.0}
    print("vehicle step = truth + sensors + controller + rotor speeds + RK4 (Δt = 0.01 s)")
    print(f"{'N':>6} {'backend':>8} {'µs/step':>10} {'vs loop':>9} {'target µs':>10}")
    for n in (8, 64, 1024):
        reps = {8: 400, 64: 200, 1024: 30}[n] // (4 if args.quick else 1)
        base = time_per_step(step_loop, n, max(3, reps // (8 if n == 1024 else 2)))
        for name, fn in (("loop", None), ("numpy", step_numpy), ("numba", step_numba)):
            t = base if fn is None else time_per_step(fn, n, reps)
            target = f"{targets_us[n]:.0f}" if n in targets_us and name != "loop" else ""
            print(f"{n:>6} {name:>8} {t * 1e6:>10.1f} {base / t:>8.1f}x {target:>10}")
    steps = 64_000
    print(f"\nmission: 640 s at N = 8 ({steps} steps), vehicle side alone (target < 10 s)")
    print(f"  numba: {mission_seconds(step_numba, 8, steps):.2f} s")
    if args.full_numpy:
        print(f"  numpy: {mission_seconds(step_numpy, 8, steps):.2f} s")
    print(f"\nnumba compile time (fresh, uncached kernels): {compile_seconds():.2f} s")


if __name__ == "__main__":
    main()
