"""Grid A*: optimal on hand-checked grids and against Dijkstra; clearance kept; clear errors."""

import math

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from gcs.errors import PlanningError
from gcs.planning.astar import (
    astar_grid,
    neighbour_offsets,
    plan_grid_path,
    prune_line_of_sight,
    segment_is_clear,
)
from gcs.planning.obstacles import Box, Cylinder, clearance_m

SQ2 = math.sqrt(2.0)


def _grid(rows: list[str]) -> np.ndarray:
    """'.' free, '#' blocked; row index = first axis."""
    return np.array([[c == "." for c in row] for row in rows])


def _check_path(free, result, start, goal):
    cells = result.cells
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
    assert all(free[tuple(c)] for c in cells)
    steps = np.diff(cells, axis=0)
    assert np.all(np.abs(steps) <= 1) and np.all(np.abs(steps).sum(axis=1) >= 1)
    assert result.cost_cells == pytest.approx(np.linalg.norm(steps, axis=1).sum())


def test_open_grid_cost_is_the_octile_distance():
    free = np.ones((7, 9), dtype=bool)
    result = astar_grid(free, (0, 0), (6, 2))
    _check_path(free, result, (0, 0), (6, 2))
    assert result.cost_cells == pytest.approx(4 + 2 * SQ2)


def test_wall_with_a_gap_hand_checked():
    free = _grid(
        [
            ".....",
            ".....",
            "####.",
            ".....",
            ".....",
        ]
    )
    # From (0,0) to (4,0) through the only gap (2,4): to it 2 diagonals + 2 straight moves,
    # then the mirror image back: 4 + 4√2 cells, not the 4 of the straight line.
    result = astar_grid(free, (0, 0), (4, 0))
    _check_path(free, result, (0, 0), (4, 0))
    assert result.cost_cells == pytest.approx(4 + 4 * SQ2)
    assert [2, 4] in result.cells.tolist()


def test_diagonal_squeeze_between_blocked_corners_is_allowed():
    free = _grid(
        [
            ".#",
            "#.",
        ]
    )
    assert astar_grid(free, (0, 0), (1, 1)).cost_cells == pytest.approx(SQ2)


def _dijkstra_cost(free: np.ndarray, start, goal) -> float:
    idx = np.arange(free.size).reshape(free.shape)
    rows, cols, w = [], [], []
    for off in neighbour_offsets(free.ndim):
        src = [slice(max(0, -o), n - max(0, o)) for o, n in zip(off, free.shape, strict=True)]
        dst = [slice(max(0, o), n - max(0, -o)) for o, n in zip(off, free.shape, strict=True)]
        ok = free[tuple(src)] & free[tuple(dst)]
        rows.append(idx[tuple(src)][ok])
        cols.append(idx[tuple(dst)][ok])
        w.append(np.full(ok.sum(), np.linalg.norm(off)))
    graph = coo_matrix(
        (np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
        shape=(free.size, free.size),
    ).tocsr()
    return float(dijkstra(graph, indices=idx[start])[idx[goal]])


@pytest.mark.parametrize(("shape", "seed"), [((25, 30), 1), ((30, 20), 2), ((9, 10, 8), 3)])
def test_astar_cost_equals_dijkstra_on_random_grids(shape, seed):
    rng = np.random.default_rng(seed)
    free = rng.random(shape) > 0.3
    start, goal = (0,) * len(shape), tuple(n - 1 for n in shape)
    free[start] = free[goal] = True
    ref = _dijkstra_cost(free, start, goal)
    if not np.isfinite(ref):
        with pytest.raises(PlanningError, match="no path"):
            astar_grid(free, start, goal)
        return
    result = astar_grid(free, start, goal)
    _check_path(free, result, start, goal)
    assert result.cost_cells == pytest.approx(ref, rel=1e-12)


def test_blocked_and_disconnected_grids_raise_with_the_reason():
    free = _grid(["..#..", "..#..", "..#.."])
    with pytest.raises(PlanningError, match="no path: the 6 free cells reachable"):
        astar_grid(free, (0, 0), (0, 4))
    with pytest.raises(PlanningError, match="start cell .* blocked"):
        astar_grid(free, (0, 2), (0, 4))
    with pytest.raises(PlanningError, match="goal cell .* outside"):
        astar_grid(free, (0, 0), (0, 9))


def test_signed_distances_of_box_and_cylinder():
    box = Box(min_m=(0.0, 0.0, 0.0), max_m=(2.0, 4.0, 6.0))
    pts = np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 3.0], [3.0, 5.0, 3.0], [1.0, 2.0, 7.5]])
    np.testing.assert_allclose(box.distance_m(pts), [-1.0, 1.0, SQ2, 1.5])
    cyl = Cylinder(center_xy_m=(0.0, 0.0), radius_m=2.0, z_min_m=0.0, z_max_m=10.0)
    pts = np.array([[0.0, 0.0, 5.0], [3.0, 4.0, 5.0], [0.5, 0.0, 9.0], [5.0, 0.0, 14.0]])
    np.testing.assert_allclose(cyl.distance_m(pts), [-2.0, 3.0, -1.0, 5.0])


def test_signed_distance_is_1_lipschitz():
    obstacles = (
        Box(min_m=(-1.0, -2.0, 0.0), max_m=(3.0, 1.0, 4.0)),
        Cylinder(center_xy_m=(5.0, 5.0), radius_m=1.5, z_min_m=-1.0, z_max_m=2.0),
    )
    rng = np.random.default_rng(11)
    p, q = rng.uniform(-5, 10, (2, 2000, 3))
    gap = np.abs(clearance_m(obstacles, p) - clearance_m(obstacles, q))
    assert np.all(gap <= np.linalg.norm(p - q, axis=1) + 1e-12)


OBSTACLES = (
    Box(min_m=(20.0, -30.0, 0.0), max_m=(25.0, 10.0, 30.0), name="wall"),
    Cylinder(center_xy_m=(45.0, 15.0), radius_m=4.0, z_min_m=0.0, z_max_m=30.0, name="post"),
)
LO, HI = np.array([-10.0, -30.0, 0.0]), np.array([70.0, 40.0, 20.0])


def _min_clearance_along(points_m: np.ndarray, step_m: float = 0.02) -> float:
    dense = [
        a + np.linspace(0, 1, max(2, int(np.linalg.norm(b - a) / step_m)))[:, None] * (b - a)
        for a, b in zip(points_m[:-1], points_m[1:], strict=True)
    ]
    return float(clearance_m(OBSTACLES, np.vstack(dense)).min())


@pytest.mark.parametrize("z_goal", [10.0, 12.0])
def test_planned_path_keeps_the_inflated_clearance(z_goal):
    start, goal = np.array([0.0, 0.0, 10.0]), np.array([60.0, 5.0, z_goal])
    res = 1.0 if z_goal == 10.0 else 2.0
    path = plan_grid_path(start, goal, LO, HI, res, OBSTACLES, clearance_req_m=3.0)
    assert path.planar is (z_goal == 10.0)
    np.testing.assert_array_equal(path.waypoints_m[0], start)
    np.testing.assert_array_equal(path.waypoints_m[-1], goal)
    assert _min_clearance_along(path.grid_path_m) >= 3.0
    assert _min_clearance_along(path.waypoints_m) >= 3.0
    assert len(path.waypoints_m) >= 3  # the wall forces a turn
    assert len(path.waypoints_m) < len(path.grid_path_m)
    # Pruning never lengthens the path.
    length = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum()  # noqa: E731
    assert length(path.waypoints_m) <= length(path.grid_path_m) + 1e-9


def test_pruning_a_straight_grid_path_leaves_its_ends():
    line = np.column_stack([np.arange(10.0), np.zeros(10), np.full(10, 5.0)])
    np.testing.assert_array_equal(prune_line_of_sight(line, (), 1.0, 0.25), line[[0, -1]])


def test_segment_check_sees_an_obstacle_between_clear_endpoints():
    thin = (Box(min_m=(4.9, -1.0, -1.0), max_m=(5.1, 1.0, 1.0)),)
    a, b = np.array([0.0, 0.0, 0.0]), np.array([10.0, 0.0, 0.0])
    assert not segment_is_clear(a, b, thin, 0.5, 0.25)
    assert segment_is_clear(a + [0, 3, 0], b + [0, 3, 0], thin, 1.5, 0.25)


def test_blocked_start_and_disconnected_space_raise_planning_errors():
    with pytest.raises(PlanningError, match=r"start .* from obstacles\[0\] \(box 'wall'\)"):
        plan_grid_path(
            np.array([17.0, 0.0, 10.0]), np.array([60.0, 5.0, 10.0]), LO, HI, 1.0, OBSTACLES, 3.0
        )
    barrier = (Box(min_m=(20.0, -40.0, -5.0), max_m=(25.0, 50.0, 30.0), name="barrier"),)
    with pytest.raises(PlanningError, match="no path"):
        plan_grid_path(
            np.array([0.0, 0.0, 10.0]), np.array([60.0, 5.0, 10.0]), LO, HI, 1.0, barrier, 1.0
        )
    with pytest.raises(PlanningError, match="outside the bounds"):
        plan_grid_path(
            np.array([0.0, 0.0, 30.0]), np.array([60.0, 5.0, 10.0]), LO, HI, 1.0, OBSTACLES, 1.0
        )


def test_pruning_jumps_to_the_farthest_visible_point_past_an_occlusion():
    """A detour p0→p1→p2→p3→p4 whose p0→p2 chord is blocked: p0 still sees p4 directly."""
    post = (Box(min_m=(0.8, 1.0, -1.0), max_m=(1.2, 2.0, 1.0)),)
    path = np.array([[0, 0, 0], [0, 3, 0], [2, 3, 0], [2, 0, 0], [10, 0, 0]], dtype=float)
    assert not segment_is_clear(path[0], path[2], post, 0.5, 0.05)
    np.testing.assert_array_equal(prune_line_of_sight(path, post, 0.5, 0.05), path[[0, 4]])
