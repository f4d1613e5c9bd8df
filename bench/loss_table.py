"""How estimation and tracking errors grow with measurement loss, on the default scenario at T*.

Loss is emulated at the fusion center, as a lossy link would deliver it: at each step each
vehicle's measurement datagram is lost with probability p (a seeded generator of its own, one
draw per vehicle per step, so every loss level sees the same sensor noise and disturbances),
and a lost datagram loses every row of that vehicle (the filter's mask). Everything else is
the in-process engine's loop (`gcs.engine`'s vehicles, fusion center and safety monitors); the
engine has no hook to drop rows, so the loop is written out here, without observers.

Columns: delivered = fraction of measurement datagrams the filter got; est max / est rms =
max and RMS over agents and steps of ‖r̂ − r‖; track max = max ‖r − r_d‖ (δ = 0.5 m); ratios
are against the 0 % row of the same run. Safety: the paper's conditions and the collision
checks over the whole run, and the first violation if any.

Run: .venv/bin/python bench/loss_table.py [--T SECONDS] [--levels 0,0.05,0.2,0.5] [--seed S]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gcs.engine import RunSeries, _NumbaVehicles, monitor_block, n_steps_for
from gcs.fusion import FusionCenter
from gcs.mission import plan_mission
from gcs.planning.plan import plan_for_time
from gcs.safety import SafetyMonitor, certificate_margin_m, reference_min_distance_m
from gcs.scenario import Scenario, load_scenario
from vehicle_sim.onboard import vehicle_generators
from vehicle_sim.state import hover_state

LEVELS = (0.0, 0.05, 0.2, 0.5)


def fly_with_loss(scenario: Scenario, trajectory, loss: float, loss_seed: int) -> dict[str, object]:
    """Fly the mission with each vehicle's datagram lost with probability ``loss`` per step."""
    dt_s = scenario.dt_s
    n = scenario.n_agents
    h = np.asarray(scenario.formation.H)
    n_steps = n_steps_for(trajectory.total_time_s, dt_s, 0.0)
    sigma = scenario.noise.measurement_sigma
    sigma_d = scenario.noise.disturbance_accel_sigma_m_s2
    vehicles = _NumbaVehicles(scenario, vehicle_generators(scenario.seed, n))
    loss_rng = np.random.default_rng(loss_seed)
    fusion = FusionCenter(scenario, trajectory, n_steps)
    t_all = np.arange(n_steps) * dt_s
    desired_all = np.einsum("nl,kal->kna", h, fusion.lead_all[:, :, 0, :])
    d_min = reference_min_distance_m(scenario.ref_xy_m)
    monitor = SafetyMonitor(
        n_agents=n,
        delta_m=scenario.safety.delta_m,
        omega_max_rad_s=scenario.safety.omega_max_rad_s,
        vehicle_radius_m=scenario.safety.vehicle_radius_m,
        d_min_m=d_min,
    )
    series = RunSeries.allocate(n_steps, n)
    series.t_s[:] = t_all
    series.pos_desired_m[:] = desired_all
    series.certificate_m[:] = certificate_margin_m(
        trajectory.q_derivatives_many(t_all)[:, 0], d_min
    )
    w2 = np.zeros((n_steps, n, 4))
    singular = np.zeros((n_steps, n), dtype=bool)
    rows_of = [np.asarray(r) for r in fusion.rows]
    x = hover_state(desired_all[0], scenario.quad)
    delivered = 0
    block0 = 0
    steps_run = n_steps
    wall0 = time.perf_counter()
    for k in range(n_steps):
        truth = vehicles.truth(x)
        if not np.isfinite(truth).all():
            monitor.flag_divergence(k * dt_s, int(np.argmax(~np.isfinite(truth).all(axis=(1, 2)))))
            steps_run = k
            break
        meas = vehicles.sense(truth, sigma, sigma_d)
        lost = loss_rng.random(n) < loss  # one datagram per vehicle per step
        mask = np.ones(fusion.n_rows, dtype=bool)
        for i in np.flatnonzero(lost):
            mask[rows_of[i]] = False
        delivered += n - int(lost.sum())
        out = fusion.step(k, meas.transpose(2, 0, 1), mask)
        x_next, ctrl = vehicles.act(x, out, sigma_d)
        series.pos_true_m[k] = x[:, :3]
        series.pos_est_m[k] = out.estimate[:, 0, :].T
        w2[k] = ctrl.rotor_speed_sq
        singular[k] = ctrl.singular
        x = x_next
        if k + 1 - block0 == 250 or k + 1 == n_steps:
            monitor_block(scenario, monitor, series, w2, singular, block0, k + 1)
            block0 = k + 1
    if block0 < steps_run:
        monitor_block(scenario, monitor, series, w2, singular, block0, steps_run)
    wall_s = time.perf_counter() - wall0
    est = series.estimation_error_m[:steps_run]
    trk = series.tracking_error_m[:steps_run]
    v = monitor.first
    return {
        "loss": loss,
        "delivered": delivered / max(1, steps_run * n),
        "est_max_m": float(est.max()),
        "est_rms_m": float(np.sqrt((est**2).mean())),
        "track_max_m": float(trk.max()),
        "feasible": v is None and steps_run == n_steps,
        "first_violation": None if v is None else v.describe(),
        "steps": steps_run,
        "wall_s": wall_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=float, default=None, help="total time (default: T* search)")
    ap.add_argument("--levels", default=",".join(str(x) for x in LEVELS))
    ap.add_argument("--seed", type=int, default=1, help="seed of the loss draws")
    args = ap.parse_args()
    levels = [float(x) for x in args.levels.split(",")]
    sc = load_scenario(None)
    t0 = time.perf_counter()
    plan = plan_mission(sc, args.T)
    if plan.total_time_s is None:
        raise SystemExit("no feasible T* on the default scenario")
    how = "given" if plan.tstar is None else f"T* search, {time.perf_counter() - t0:.1f} s"
    traj = plan_for_time(plan.path, sc, plan.total_time_s).trajectory
    print(f"default scenario, T = {plan.total_time_s:.3f} s ({how}), loss seed {args.seed}")
    rows = [fly_with_loss(sc, traj, p, args.seed) for p in levels]
    base = rows[0]
    print(
        "| loss | delivered | est max (m) | est rms (m) | track max (m) | est rms × 0 % "
        "| track max × 0 % | safe | first violation | wall (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {100 * r['loss']:.0f} % | {100 * r['delivered']:.1f} % | {r['est_max_m']:.4f} "
            f"| {r['est_rms_m']:.4f} | {r['track_max_m']:.4f} "
            f"| {r['est_rms_m'] / base['est_rms_m']:.2f} "
            f"| {r['track_max_m'] / base['track_max_m']:.2f} "
            f"| {'yes' if r['feasible'] else 'NO'} | {r['first_violation'] or '—'} "
            f"| {r['wall_s']:.1f} |"
        )


if __name__ == "__main__":
    main()
