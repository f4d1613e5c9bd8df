"""What losing one vehicle costs: each agent in turn dies mid-flight, on the default scenario.

For each agent (a `[[faults]] vehicle_loss` at `--at` × T of the no-fault T*), in-process:

- at the no-fault T*: safe among the survivors or not, the largest survivor tracking error,
  what the fusion center re-selected;
- T* with that failure planned (bisection in [0.8, 2] × the no-fault T* to a quarter of the
  scenario's tolerance, every candidate flying the loss at the same fraction of its own T);
- the same two with the re-selection off (`[membership] reselect = false`: the paper's fixed
  graph, shrunk), with `--fixed`.

A lost leader: with "hold" (the default policy) the formation comes to rest short of the
goal, so no T* is searched; the "continue" row flies on to the goal and has one. Every figure
is a run of this command; the load average is printed at the start.

Run: .venv/bin/python bench/loss_each_agent.py [--at 0.5] [--agents 1,2,...] [--fixed]
"""

from __future__ import annotations

import argparse
import os
import re
import time

import numpy as np

from gcs.engine import run_mission
from gcs.mission import plan_mission
from gcs.planning.plan import plan_for_time
from gcs.scenario import default_scenario_text, parse_scenario
from gcs.threads import one_blas_thread


def _text(agent: int | None, t_s: float, fixed: bool, policy: str = "hold") -> str:
    text = default_scenario_text()
    if fixed:
        text = re.sub(r"(?m)^reselect = true$", "reselect = false", text)
    text = re.sub(r'(?m)^lost_leader = "hold"$', f'lost_leader = "{policy}"', text)
    if agent is not None:
        text += f'\n[[faults]]\nkind = "vehicle_loss"\nagent = {agent}\nt_s = {t_s!r}\n'
    return text


def _row(agent: int, at: float, t_ref: float, fixed: bool, policy: str) -> dict:
    sc = parse_scenario(_text(agent, at * t_ref, fixed, policy), f"loss of agent {agent}")
    path = plan_mission(sc, t_ref).path
    run = run_mission(sc, plan_for_time(path, sc, t_ref).trajectory)
    track = np.array(run.safety["max_tracking_error_m"])
    track[agent - 1] = np.nan
    change = next((c for c in run.changes if c["kind"] == "lost"), None)
    t0 = time.perf_counter()
    # T* with the loss planned: each candidate T flies it at the same fraction of T, bisected
    # in [0.8, 2] × the no-fault T* (a loss can only lengthen it so much, and the default
    # bracket's first candidates, 1000 s flights, would take minutes each)
    lo, hi = 0.8 * t_ref, 2.0 * t_ref
    ok = None
    while hi - lo > sc.tstar.tolerance_s / 4:
        mid = 0.5 * (lo + hi)
        cand = parse_scenario(_text(agent, at * mid, fixed, policy), "candidate")
        r = run_mission(cand, plan_for_time(path, cand, mid).trajectory, stop_on_violation=True,
                        record=False)  # fmt: skip
        if r.feasible:
            hi, ok = mid, mid
        else:
            lo = mid
    if policy == "hold" and agent <= 3:
        return {"agent": agent, "safe": run.feasible, "track": float(np.nanmax(track)),
                "reselected": "" if change is None else change["detail"].split("; ", 1)[-1],
                "tstar": None, "search_s": 0.0}  # fmt: skip
    return {
        "agent": agent,
        "safe": run.feasible,
        "track": float(np.nanmax(track)),
        "reselected": "" if change is None else change["detail"].split("; ", 1)[-1],
        "tstar": ok if ok is not None else hi,
        "search_s": time.perf_counter() - t0,
    }


def main() -> None:
    one_blas_thread()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--at", type=float, default=0.5, help="the loss at this fraction of T")
    ap.add_argument("--agents", default="1,2,3,4,5,6,7,8")
    ap.add_argument("--fixed", action="store_true", help="also with reselect = false")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}, nproc {os.cpu_count()}")
    base = parse_scenario(_text(None, 0.0, False), "default")
    t_ref = plan_mission(base).total_time_s
    print(f"no-fault T* = {t_ref:g} s; loss at t = {args.at:g} T")
    print("| agent lost | re-select | leader policy | safe at T* | max survivor error (m) "
          "| T* with the loss (s) | search (s) | re-selected |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for agent in (int(a) for a in args.agents.split(",")):
        policies = ("hold", "continue") if agent <= 3 else ("-",)
        for fixed in (False, True) if args.fixed else (False,):
            for policy in policies:
                r = _row(agent, args.at, t_ref, fixed, "hold" if policy == "-" else policy)
                tstar = "held short of the goal" if r["tstar"] is None else f"{r['tstar']:.3f}"
                print(f"| {agent} | {'no' if fixed else 'yes'} | {policy} | "
                      f"{'yes' if r['safe'] else 'no'} | {r['track']:.4f} | {tstar} | "
                      f"{r['search_s']:.0f} | {r['reselected']} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
