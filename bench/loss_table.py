"""How estimation and tracking errors grow with measurement loss, on the default scenario at T*.

Two ways. `--engine fast` (default): loss is emulated at the fusion center, as a lossy link
would deliver it: at each step each vehicle's measurement datagram is lost with probability p
(a seeded generator of its own, one draw per vehicle per step, so every loss level sees the
same sensor noise and disturbances), and a lost datagram loses every row of that vehicle (the
filter's mask), through `run_mission`'s `delivery` hook; everything else is the in-process
engine's run.
`--engine sitl`: the multi-process lockstep SITL, signed, with `--link-faults loss=p,seed=S` on
every radio link (`mavwire.faults`): the uplinks lose measurement datagrams, the downlink's
lost ticks are sent again (they cost wall time, not data). Delivered is then 1 − the fraction
of steps filtered without all of a vehicle's rows.

Columns: delivered = fraction of measurement datagrams the filter got; est max / est rms =
max and RMS over agents and steps of ‖r̂ − r‖; track max = max ‖r − r_d‖ (δ = 0.5 m); ratios
are against the 0 % row of the same run. Safety: the paper's conditions and the collision
checks over the whole run, and the first violation if any.

Run: .venv/bin/python bench/loss_table.py [--engine fast|sitl] [--T SECONDS]
     [--levels 0,0.05,0.2,0.5] [--seed S]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gcs.engine import run_mission
from gcs.mission import plan_mission
from gcs.planning.plan import plan_for_time
from gcs.scenario import Scenario, load_scenario

LEVELS = (0.0, 0.05, 0.2, 0.5)


class DatagramLoss:
    """`run_mission`'s delivery hook: each step, each vehicle's measurement datagram is lost
    with probability ``loss`` (one draw per vehicle from its own seeded generator), and a lost
    datagram loses all of that vehicle's rows."""

    def __init__(self, scenario: Scenario, loss: float, seed: int) -> None:
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss={loss} must be a probability in [0, 1)")
        self.rows_of = [np.asarray(scenario.graph.rows_of(i)) for i in range(scenario.n_agents)]
        self.loss = loss
        self.rng = np.random.default_rng(seed)
        self.sent = 0
        self.delivered = 0

    def __call__(self, step: int, mask: np.ndarray) -> np.ndarray:
        lost = self.rng.random(len(self.rows_of)) < self.loss
        for i in np.flatnonzero(lost):
            mask[self.rows_of[i]] = False
        self.sent += len(lost)
        self.delivered += len(lost) - int(lost.sum())
        return mask


def fly_with_loss(scenario: Scenario, trajectory, loss: float, loss_seed: int) -> dict[str, object]:
    """Fly the mission with each vehicle's datagram lost with probability ``loss`` per step."""
    hook = DatagramLoss(scenario, loss, loss_seed)
    run = run_mission(scenario, trajectory, delivery=hook)
    s = run.series
    v = run.first_violation
    return {
        "loss": loss,
        "delivered": hook.delivered / max(1, hook.sent),
        "est_max_m": float(s.estimation_error_m.max()),
        "est_rms_m": float(np.sqrt((s.estimation_error_m**2).mean())),
        "track_max_m": float(s.tracking_error_m.max()),
        "feasible": run.feasible,
        "first_violation": None if v is None else v.describe(),
        "steps": run.steps_run,
        "wall_s": run.wall_time_s,
    }


def fly_sitl_with_loss(
    scenario: Scenario, total_time_s: float, loss: float, loss_seed: int
) -> dict[str, object]:
    """The lockstep SITL with every radio link losing datagrams with probability ``loss``."""
    from gcs.sitl.launcher import launch_sitl
    from mavwire.faults import FaultSpec
    from mavwire.signing import SigningKey

    spec = FaultSpec(loss=loss, seed=loss_seed)
    out = launch_sitl(
        scenario, total_time_s, key=SigningKey.generate(), timeout_s=3600, link_faults=spec
    )
    run = out.summary["run"]
    est = out.estimates[:, :, 0, :].transpose(0, 2, 1)
    err = np.linalg.norm(est - out.truth[:, :, 0, :], axis=2)
    links = out.summary["links"].values()
    n_steps = est.shape[0]
    missing = sum(ls["measurements"]["steps_incomplete"] for ls in links)
    v = run["first_violation"]
    return {
        "loss": loss,
        "delivered": 1.0 - missing / (n_steps * len(links)),
        "est_max_m": float(err.max()),
        "est_rms_m": float(np.sqrt((err**2).mean())),
        "track_max_m": float(max(run["safety"]["max_tracking_error_m"])),
        "feasible": run["feasible"],
        "first_violation": None if v is None else f"{v['condition']} by agent {v['agent_id']}",
        "steps": run["steps_run"],
        "wall_s": out.wall_time_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=float, default=None, help="total time (default: T* search)")
    ap.add_argument("--levels", default=",".join(str(x) for x in LEVELS))
    ap.add_argument("--seed", type=int, default=1, help="seed of the loss draws")
    ap.add_argument("--engine", choices=("fast", "sitl"), default="fast")
    args = ap.parse_args()
    levels = [float(x) for x in args.levels.split(",")]
    sc = load_scenario(None)
    t0 = time.perf_counter()
    plan = plan_mission(sc, args.T)
    if plan.total_time_s is None:
        raise SystemExit("no feasible T* on the default scenario")
    how = "given" if plan.tstar is None else f"T* search, {time.perf_counter() - t0:.1f} s"
    traj = plan_for_time(plan.path, sc, plan.total_time_s).trajectory
    print(
        f"default scenario, T = {plan.total_time_s:.3f} s ({how}), loss seed {args.seed}, "
        f"engine {args.engine}"
    )
    if args.engine == "sitl":
        rows = [fly_sitl_with_loss(sc, plan.total_time_s, p, args.seed) for p in levels]
    else:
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
