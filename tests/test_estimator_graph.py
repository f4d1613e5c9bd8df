"""Measurement graph: proximity sets, explicit sets, C0's rows, and every malformed input."""

import numpy as np
import pytest

from estimator.errors import GraphError
from estimator.graph import build_graph, proximity_in_neighbours, unanchored_agents

REF_XY_M = np.array(
    [
        [-4.33, -2.5],
        [4.33, -2.5],
        [0.0, 5.0],
        [-2.0, -1.2],
        [-0.2, -1.6],
        [1.9, -0.9],
        [-0.9, 0.7],
        [0.6, 2.3],
    ]
)


def test_proximity_matches_nearest_distances_and_paper_example() -> None:
    sets = proximity_in_neighbours(REF_XY_M, 3)
    assert sets[:3] == ((), (), ())
    # As in the paper: agent 4 measures agents 1, 5 and 7.
    assert sorted(j + 1 for j in sets[3]) == [1, 5, 7]
    for i in range(3, 8):
        d = np.linalg.norm(REF_XY_M - REF_XY_M[i], axis=1)
        d[i] = np.inf
        assert max(d[list(sets[i])]) <= min(np.delete(d, list(sets[i]) + [i])) + 1e-12


def test_c0_rows_follow_the_convention() -> None:
    g = build_graph(REF_XY_M)
    assert g.n_rows == 3 + 3 * 5 == g.c0.shape[0]  # 3(N − 2) rows, as in the paper
    np.testing.assert_array_equal(g.c0[:3, :3], np.eye(3))
    np.testing.assert_array_equal(g.c0[:3, 3:], 0.0)
    for r, (i, j) in enumerate(g.edges):
        expect = np.zeros(8)
        expect[j], expect[i] = 1.0, -1.0
        np.testing.assert_array_equal(g.c0[3 + r], expect)
    # C0 applied to positions gives r_j − r_i, row by row, agent by agent.
    pos = np.random.default_rng(0).standard_normal(8)
    for i in range(8):
        rows = g.rows_of(i)
        got = g.c0_rows_of(i) @ pos
        want = [pos[i]] if i < 3 else [pos[j] - pos[i] for j in g.in_neighbours[i]]
        np.testing.assert_allclose(got, want)
        assert len(rows) == (1 if i < 3 else 3)
    assert np.linalg.matrix_rank(g.c0) == 8


def test_explicit_sets_sequence_mapping_and_any_count() -> None:
    sets = [[0, 4, 6], [3, 1], [4], [3, 5, 2, 7], [6]]
    g = build_graph(REF_XY_M, sets)
    g2 = build_graph(REF_XY_M, {3 + k: s for k, s in enumerate(sets)})
    g3 = build_graph(REF_XY_M, [[], [], []] + sets)
    assert g.in_neighbours == g2.in_neighbours == g3.in_neighbours
    assert g.n_rows == 3 + sum(len(s) for s in sets)
    assert g.edges[0] == (3, 0) and g.edges[3] == (4, 3) and g.edges[4] == (4, 1)
    np.testing.assert_array_equal(g.c0, g2.c0)


@pytest.mark.parametrize(
    ("sets", "match"),
    [
        ([[3, 0, 1], [0], [0], [0], [0]], "follower 4 lists itself"),
        ([[0, 9], [0], [0], [0], [0]], "follower 4: in-neighbour index 9 is unknown"),
        ([[0], [1, 1], [0], [0], [0]], "follower 5 lists in-neighbour agent 2 twice"),
        ([[0], [], [0], [0], [0]], "follower 5 has no in-neighbours"),
        ([[0], [0]], "one set per follower"),
        ([[0], [0], [0], [0], [1.5]], "follower 8: in-neighbour 1.5"),
        ({3: [0], 4: [0], 5: [0], 6: [0]}, r"no set for followers \(agent ids\) \[8\]"),
        ({1: [0], 3: [0], 4: [0], 5: [0], 6: [0], 7: [0]}, "key 1 \\(agent 2\\) is not a follower"),
        ([[1], [], [], [0], [0], [0], [0], [0]], "leader 1 must have no in-neighbours"),
    ],
)
def test_bad_sets_raise(sets: object, match: str) -> None:
    with pytest.raises(GraphError, match=match):
        build_graph(REF_XY_M, sets)  # type: ignore[arg-type]


def test_unlocalizable_followers_are_named() -> None:
    # Followers 7 and 8 only measure each other.
    sets = [[0, 1], [3], [4, 2], [7], [6]]
    with pytest.raises(GraphError, match=r"\[7, 8\] have no chain"):
        build_graph(REF_XY_M, sets)
    g = build_graph(REF_XY_M, sets, require_localizable=False)
    assert unanchored_agents(8, g.edges) == (6, 7)
    assert np.linalg.matrix_rank(g.c0) == 7
    # A follower that nobody anchors for it but that an anchored follower measures is fine.
    ok = build_graph(REF_XY_M, [[0, 6], [3], [4, 2], [7], [6]])
    assert unanchored_agents(8, ok.edges) == ()


def test_proximity_can_fail_localizability_with_a_clear_error() -> None:
    far = np.vstack([REF_XY_M[:3], [[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [0.1, 0.1]]])
    with pytest.raises(GraphError, match=r"\[4, 5, 6, 7\]"):
        build_graph(far, n_neighbours=3)
    with pytest.raises(GraphError, match="n_neighbours must be in 1..6"):
        build_graph(far, n_neighbours=7)
    with pytest.raises(GraphError, match="shape"):
        build_graph(np.zeros((4, 3)))
