"""Planning speed on the embedded default scenario, as ratios against baselines run here.

Rows:
- A* (pure Python, heapq) on the default plane grid vs scipy's compiled Dijkstra on the same
  occupancy graph (graph build included in neither);
- a new trajectory for another T (what each T* bisection step costs) vs a cold A*;
- the vectorised leader reference over a whole run's samples vs a loop of single calls;
- one leader reference per closed-loop step with Q = I (scalar path) vs a turning Q.

Run: .venv/bin/python bench/bench_planning.py
"""

from __future__ import annotations

import time

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from gcs.planning.astar import astar_grid, build_occupancy, neighbour_offsets
from gcs.planning.plan import plan_for_time, plan_path
from gcs.planning.trajectory import build_leader_trajectory, heading_q
from gcs.scenario import load_scenario


def best_of(fn, repeat: int = 5) -> float:
    """Smallest wall time of `repeat` calls (s)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def dijkstra_graph(free: np.ndarray):
    idx = np.arange(free.size).reshape(free.shape)
    rows, cols, w = [], [], []
    for off in neighbour_offsets(free.ndim):
        src = tuple(slice(max(0, -o), n - max(0, o)) for o, n in zip(off, free.shape, strict=True))
        dst = tuple(slice(max(0, o), n - max(0, -o)) for o, n in zip(off, free.shape, strict=True))
        ok = free[src] & free[dst]
        rows.append(idx[src][ok])
        cols.append(idx[dst][ok])
        w.append(np.full(int(ok.sum()), float(np.linalg.norm(off))))
    n = free.size
    graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), (n, n))
    return graph.tocsr(), idx


def main() -> None:
    scenario = load_scenario(None)
    path = plan_path(scenario)
    spec = scenario.planning
    occ = build_occupancy(
        spec.start_m,
        spec.goal_m,
        spec.bounds_min_m,
        spec.bounds_max_m,
        spec.grid_resolution_m,
        scenario.obstacles,
        path.inflation_radius_m,
    )
    free, start, goal = occ.search_grid, occ.start_idx[:2], occ.goal_idx[:2]
    graph, idx = dijkstra_graph(free)

    astar_s = best_of(lambda: astar_grid(free, start, goal))
    dijkstra_s = best_of(lambda: dijkstra(graph, indices=idx[start]))
    a_cost = astar_grid(free, start, goal).cost_cells
    d_cost = float(dijkstra(graph, indices=idx[start])[idx[goal]])

    def cold_plan():
        return plan_path(load_scenario(None))  # a new scenario object misses the cache

    cold_s = best_of(cold_plan, repeat=3)
    new_t_s = best_of(lambda: plan_for_time(path, scenario, 321.0), repeat=20)

    traj = plan_for_time(path, scenario, 300.0).trajectory
    t = np.arange(0.0, 300.0, scenario.dt_s)
    many_s = best_of(lambda: traj.leader_reference_many(t), repeat=3)
    sample = t[:: max(1, t.size // 3000)]
    loop_s = best_of(lambda: [traj.leader_reference(tk) for tk in sample], repeat=3)
    loop_full_s = loop_s * t.size / sample.size

    # One call per closed-loop step: the scalar path (constant Q) vs the general one (turning Q).
    turning = build_leader_trajectory(
        path.waypoints_m, 300.0, scenario.ref_xy_m[:3], heading_q(path.waypoints_m)
    )
    n_calls = 2000
    step_s = best_of(lambda: [traj.leader_reference(tk) for tk in t[:n_calls]]) / n_calls
    step_turn_s = best_of(lambda: [turning.leader_reference(tk) for tk in t[:n_calls]]) / n_calls

    print(
        f"default scenario: grid {free.shape}, {int(free.sum())} free nodes, "
        f"{path.n_expanded} expanded, {len(path.waypoints_m)} waypoints, "
        f"{path.length_m:.1f} m; A* cost {a_cost:.4f} = Dijkstra {d_cost:.4f} cells"
    )
    print(f"{'measure':<48}{'time':>12}{'baseline':>12}{'ratio':>9}")
    rows = [
        ("A* (python) vs Dijkstra (scipy, whole grid)", astar_s, dijkstra_s),
        ("trajectory for a new T vs load + cold A* plan", new_t_s, cold_s),
        (f"leader_reference_many ({t.size} samples) vs loop", many_s, loop_full_s),
        ("leader_reference per call, Q = I vs heading Q", step_s, step_turn_s),
    ]
    for name, value, base in rows:
        print(f"{name:<48}{value * 1e3:>10.3f}ms{base * 1e3:>10.3f}ms{value / base:>9.3f}")


if __name__ == "__main__":
    main()
