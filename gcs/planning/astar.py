"""Grid A* for the formation point, with obstacles inflated by a clearance radius, and
line-of-sight pruning of the grid path into waypoints Γ_1..Γ_n (world frame ENU, metres).

Grid: nodes at start + k · resolution along each axis, inside the bounds, so the start is a node
and the goal is joined to its nearest node. If start and goal share their altitude the search
runs in that horizontal plane (8-connected), otherwise over the 3-D box (26-connected). Moves
cost their Euclidean length; the heuristic is the Euclidean distance to the goal (consistent),
so the returned grid path is a shortest path on that graph.

Clearance: every obstacle's signed distance is 1-Lipschitz, so a node is free when its clearance
is at least `clearance_m` plus half the longest move; then every grid edge between free nodes
keeps `clearance_m`. Pruned segments are certified by samples at spacing h with clearance at
least `clearance_m + h/2`. The bounds constrain the formation point, not the whole footprint.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass

import numpy as np

from gcs.errors import PlanningError
from gcs.planning.obstacles import Obstacle, clearance_m, describe, nearest_obstacle


def neighbour_offsets(ndim: int) -> np.ndarray:
    """All moves to the 3^ndim − 1 neighbouring cells, (M, ndim) ints in {−1, 0, 1}."""
    moves = [m for m in itertools.product((-1, 0, 1), repeat=ndim) if any(m)]
    return np.array(moves, dtype=int)


@dataclass(frozen=True)
class GridSearchResult:
    """A* outcome on a boolean grid: cells (k, ndim), cost in cell lengths, nodes expanded."""

    cells: np.ndarray
    cost_cells: float
    n_expanded: int


def astar_grid(free: np.ndarray, start: tuple[int, ...], goal: tuple[int, ...]) -> GridSearchResult:
    """Shortest path between two free cells of a boolean occupancy grid (True = free).

    Full connectivity (8 in 2-D, 26 in 3-D), move cost = Euclidean length in cells. Raises
    PlanningError if start or goal is outside the grid or blocked, or if no path exists.
    """
    free = np.asarray(free, dtype=bool)
    ndim = free.ndim
    for name, cell in (("start", start), ("goal", goal)):
        if len(cell) != ndim or any(not 0 <= c < n for c, n in zip(cell, free.shape, strict=True)):
            raise PlanningError(f"{name} cell {tuple(cell)} is outside the grid {free.shape}")
        if not free[tuple(cell)]:
            raise PlanningError(f"{name} cell {tuple(cell)} is blocked")
    # A border of blocked cells removes every bounds check from the inner loop.
    padded = np.pad(free, 1, constant_values=False)
    strides = np.array([int(np.prod(padded.shape[k + 1 :])) for k in range(ndim)])
    offsets = neighbour_offsets(ndim)
    moves = list(
        zip((offsets @ strides).tolist(), np.linalg.norm(offsets, axis=1).tolist(), strict=True)
    )
    start_flat = int((np.asarray(start) + 1) @ strides)
    goal_flat = int((np.asarray(goal) + 1) @ strides)
    coords = np.indices(padded.shape).reshape(ndim, -1).T
    h = np.linalg.norm(coords - (np.asarray(goal) + 1), axis=1).tolist()
    free_flat = padded.ravel().tolist()
    size = padded.size
    g = [math.inf] * size
    parent = [-1] * size
    closed = [False] * size
    g[start_flat] = 0.0
    heap = [(h[start_flat], h[start_flat], start_flat)]
    expanded = 0
    while heap:
        _, _, node = heapq.heappop(heap)
        if closed[node]:
            continue
        closed[node] = True
        expanded += 1
        if node == goal_flat:
            break
        g_node = g[node]
        for step, cost in moves:
            nxt = node + step
            if not free_flat[nxt] or closed[nxt]:
                continue
            g_new = g_node + cost
            if g_new < g[nxt]:
                g[nxt] = g_new
                parent[nxt] = node
                heapq.heappush(heap, (g_new + h[nxt], h[nxt], nxt))
    if not closed[goal_flat]:
        raise PlanningError(
            f"no path: the {expanded} free cells reachable from start {tuple(start)} do not "
            f"include goal {tuple(goal)} (the inflated obstacles disconnect them)"
        )
    chain = [goal_flat]
    while chain[-1] != start_flat:
        chain.append(parent[chain[-1]])
    cells = coords[np.array(chain[::-1])] - 1
    return GridSearchResult(cells=cells, cost_cells=float(g[goal_flat]), n_expanded=expanded)


def segment_is_clear(
    a_m: np.ndarray,
    b_m: np.ndarray,
    obstacles: tuple[Obstacle, ...],
    clearance_req_m: float,
    step_m: float,
) -> bool:
    """True if every point of segment a→b is at least clearance_req_m from every obstacle.

    Certified from samples at spacing ≤ step_m, each needing clearance_req_m + step_m/2.
    """
    a_m, b_m = np.asarray(a_m, float), np.asarray(b_m, float)
    n = max(2, math.ceil(float(np.linalg.norm(b_m - a_m)) / step_m) + 1)
    spacing = float(np.linalg.norm(b_m - a_m)) / (n - 1)
    pts = a_m + np.linspace(0.0, 1.0, n)[:, None] * (b_m - a_m)
    return bool(np.all(clearance_m(obstacles, pts) >= clearance_req_m + spacing / 2.0))


def visible_from(
    anchor_m: np.ndarray,
    targets_m: np.ndarray,
    obstacles: tuple[Obstacle, ...],
    clearance_req_m: float,
    step_m: float,
) -> np.ndarray:
    """For each target (K, 3), whether segment anchor→target keeps clearance_req_m; (K,) bool.

    The same certificate as `segment_is_clear`, for all targets in one vectorised pass.
    """
    anchor = np.asarray(anchor_m, dtype=float)
    targets = np.atleast_2d(np.asarray(targets_m, dtype=float))
    lengths = np.linalg.norm(targets - anchor, axis=1)
    counts = np.maximum(2, np.ceil(lengths / step_m).astype(int) + 1)
    spacing = lengths / (counts - 1)
    seg = np.repeat(np.arange(len(targets)), counts)
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
    frac = (np.arange(seg.size) - offsets[seg]) / (counts[seg] - 1)
    pts = anchor + frac[:, None] * (targets[seg] - anchor)
    margin = clearance_m(obstacles, pts) - spacing[seg] / 2.0
    return np.minimum.reduceat(margin, offsets) >= clearance_req_m


def prune_line_of_sight(
    path_m: np.ndarray,
    obstacles: tuple[Obstacle, ...],
    clearance_req_m: float,
    step_m: float,
) -> np.ndarray:
    """Waypoints (n, 3) from a grid path (k, 3): keep a point only where line of sight breaks.

    Greedy string pulling: from each kept point, jump to the farthest later path point it sees
    through a clear straight segment. Consecutive grid points are always taken as clear (the
    grid already certifies its edges), so the result is never longer than the grid path.
    """
    path = np.asarray(path_m, dtype=float)
    kept = [0]
    while kept[-1] < len(path) - 1:
        anchor = kept[-1]
        later = np.arange(anchor + 2, len(path))
        nxt = anchor + 1
        if later.size:
            seen = visible_from(path[anchor], path[later], obstacles, clearance_req_m, step_m)
            if seen.any():
                nxt = int(later[np.flatnonzero(seen)[-1]])
        kept.append(nxt)
    return path[kept]


@dataclass(frozen=True)
class GridPath:
    """A* result in metres: the grid path (k, 3), its pruned waypoints (n, 3), and the grid."""

    grid_path_m: np.ndarray
    waypoints_m: np.ndarray
    clearance_req_m: float
    resolution_m: float
    n_expanded: int
    planar: bool


def _axis_nodes(start: float, lo: float, hi: float, res: float) -> np.ndarray:
    k_lo = math.ceil((lo - start) / res - 1e-9)
    k_hi = math.floor((hi - start) / res + 1e-9)
    return start + res * np.arange(k_lo, k_hi + 1)


@dataclass(frozen=True)
class Occupancy:
    """The search grid: node positions `mesh_m` (nx, ny, nz, 3), `free` (nx, ny, nz) nodes whose
    clearance is at least `clearance_req_m + margin_m`, and start/goal node indices."""

    mesh_m: np.ndarray
    free: np.ndarray
    margin_m: float
    planar: bool
    start_idx: tuple[int, int, int]
    goal_idx: tuple[int, int, int]

    @property
    def search_grid(self) -> np.ndarray:
        """The grid A* searches: (nx, ny) in the plane, else (nx, ny, nz)."""
        return self.free[..., 0] if self.planar else self.free


def build_occupancy(
    start_m: np.ndarray,
    goal_m: np.ndarray,
    bounds_min_m: np.ndarray,
    bounds_max_m: np.ndarray,
    resolution_m: float,
    obstacles: tuple[Obstacle, ...],
    clearance_req_m: float,
) -> Occupancy:
    """Grid anchored at the start (plane if start and goal share z), free where it is safe."""
    start, goal = np.asarray(start_m, float), np.asarray(goal_m, float)
    lo, hi = np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float)
    planar = bool(start[2] == goal[2])
    axes = [_axis_nodes(start[a], lo[a], hi[a], resolution_m) for a in range(2 if planar else 3)]
    if planar:
        axes.append(np.array([start[2]]))
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    margin = resolution_m * math.sqrt(2 if planar else 3) / 2.0
    clear = clearance_m(obstacles, mesh.reshape(-1, 3)).reshape(mesh.shape[:-1])
    start_idx = tuple(int(np.argmin(np.abs(ax - start[a]))) for a, ax in enumerate(axes))
    goal_idx = tuple(int(np.argmin(np.abs(ax - goal[a]))) for a, ax in enumerate(axes))
    return Occupancy(
        mesh_m=mesh,
        free=clear >= clearance_req_m + margin,
        margin_m=margin,
        planar=planar,
        start_idx=start_idx,
        goal_idx=goal_idx,
    )


def plan_grid_path(
    start_m: np.ndarray,
    goal_m: np.ndarray,
    bounds_min_m: np.ndarray,
    bounds_max_m: np.ndarray,
    resolution_m: float,
    obstacles: tuple[Obstacle, ...],
    clearance_req_m: float,
    clearance_note: str = "",
) -> GridPath:
    """A* from start to goal (3,) keeping clearance_req_m from every obstacle, then pruning.

    `clearance_note` explains clearance_req_m in error messages (e.g. its footprint, δ and ε).
    Raises PlanningError naming the reason when start or goal is blocked or no path exists.
    """
    start, goal = np.asarray(start_m, float), np.asarray(goal_m, float)
    lo, hi = np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float)
    if not (np.isfinite(resolution_m) and resolution_m > 0):
        raise PlanningError(f"grid resolution must be > 0 m, got {resolution_m}")
    for name, p in (("start", start), ("goal", goal)):
        if np.any(p < lo) or np.any(p > hi):
            raise PlanningError(f"{name} {p.tolist()} is outside the bounds {lo} .. {hi}")
    occ = build_occupancy(start, goal, lo, hi, resolution_m, obstacles, clearance_req_m)
    need = clearance_req_m + occ.margin_m
    note = f" ({clearance_note})" if clearance_note else ""
    for name, p in (("start", start), ("goal", goal)):
        if obstacles:
            k, dist = nearest_obstacle(obstacles, p)
            if dist < need:
                raise PlanningError(
                    f"{name} {p.tolist()} is {dist:.2f} m from {describe(obstacles, k)}; the "
                    f"formation needs {clearance_req_m:.2f} m{note} plus {occ.margin_m:.2f} m "
                    "grid margin: move it, shrink the formation or refine the grid"
                )
    grid = occ.search_grid
    try:
        result = astar_grid(grid, occ.start_idx[: grid.ndim], occ.goal_idx[: grid.ndim])
    except PlanningError as exc:
        raise PlanningError(
            f"A* from {start.tolist()} to {goal.tolist()} at {resolution_m} m resolution "
            f"with obstacles inflated by {clearance_req_m:.2f} m{note}: {exc}"
        ) from None
    cells = result.cells
    if occ.planar:
        cells = np.column_stack([cells, np.zeros(len(cells), dtype=int)])
    path = occ.mesh_m[tuple(cells.T)]
    path[0] = start
    if np.linalg.norm(path[-1] - goal) > 1e-9:
        if not segment_is_clear(path[-1], goal, obstacles, clearance_req_m, resolution_m / 4):
            raise PlanningError(
                f"goal {goal.tolist()} cannot be joined to its nearest grid node "
                f"{path[-1].tolist()} with {clearance_req_m:.2f} m clearance{note}"
            )
        path = np.vstack([path, goal])
    waypoints = prune_line_of_sight(path, obstacles, clearance_req_m, resolution_m / 4)
    return GridPath(
        grid_path_m=path,
        waypoints_m=waypoints,
        clearance_req_m=float(clearance_req_m),
        resolution_m=float(resolution_m),
        n_expanded=result.n_expanded,
        planar=occ.planar,
    )
