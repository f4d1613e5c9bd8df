"""Formation: α weights of eq. (2), W, L, L0, H and the desired-position map."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.errors import EstimatorError, FormationError
from estimator.formation import build_formation, desired_positions

# The embedded default scenario's reference configuration (m).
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


def test_alpha_reproduces_reference_and_sums_to_one() -> None:
    f = build_formation(REF_XY_M)
    assert f.alpha.shape == (5, 3)
    np.testing.assert_allclose(f.alpha.sum(axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(f.alpha @ REF_XY_M[:3], REF_XY_M[3:], atol=1e-12)
    assert np.all(f.alpha > 0.0)  # followers inside the leaders' triangle


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-50, 50), min_size=6, max_size=6),
    st.lists(st.floats(0.05, 1.0), min_size=3 * 6, max_size=3 * 6),
)
def test_alpha_property_random_triangles(corners: list[float], bary: list[float]) -> None:
    lead = np.array(corners).reshape(3, 2)
    e1, e2 = lead[1] - lead[0], lead[2] - lead[0]
    if abs(e1[0] * e2[1] - e1[1] * e2[0]) < 1.0:
        return  # (near-)degenerate triangle: covered by the error test
    w = np.array(bary).reshape(6, 3)
    w /= w.sum(axis=1, keepdims=True)
    ref = np.vstack([lead, w @ lead])
    f = build_formation(ref)
    np.testing.assert_allclose(f.alpha, w, atol=1e-8)
    np.testing.assert_allclose(f.alpha @ ref[:3], ref[3:], atol=1e-9)


def test_matrices_h_leader_rows_identity_and_h_solves_l() -> None:
    f = build_formation(REF_XY_M)
    n = f.n_agents
    np.testing.assert_array_equal(f.W[:3], 0.0)
    np.testing.assert_array_equal(f.W[3:, 3:], 0.0)
    np.testing.assert_array_equal(f.W[3:, :3], f.alpha)
    np.testing.assert_array_equal(f.L, f.W - np.eye(n))
    np.testing.assert_array_equal(f.L0, np.vstack([np.eye(3), np.zeros((n - 3, 3))]))
    np.testing.assert_allclose(f.H[:3], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(f.H[3:], f.alpha, atol=1e-14)
    np.testing.assert_allclose(f.L @ f.H + f.L0, 0.0, atol=1e-14)


def test_desired_positions_match_kron_form_and_deformation() -> None:
    f = build_formation(REF_XY_M)
    rng = np.random.default_rng(3)
    lead = rng.standard_normal((3, 5, 3))
    des = desired_positions(f, lead)
    assert des.shape == (3, 5, 8)
    np.testing.assert_allclose(des[:, :, :3], lead, atol=1e-14)
    # Y_d = (I_3 ⊗ H) S_L with S_L = vec([r_1d r_2d r_3d]^T), order 0.
    s_l = lead[:, 0, :].reshape(9)
    np.testing.assert_allclose(np.kron(np.eye(3), f.H) @ s_l, des[:, 0, :].reshape(24))
    # A homogeneous map of the leaders moves every follower by the same map.
    q = np.array([[1.2, 0.3, 0.0], [-0.2, 0.9, 0.0], [0.1, -0.4, 1.0]])
    d = np.array([5.0, -2.0, 10.0])
    ref3 = np.hstack([REF_XY_M, np.zeros((8, 1))])
    lead_pos = (ref3[:3] @ q.T + d).T[:, None, :]
    np.testing.assert_allclose(desired_positions(f, lead_pos)[:, 0, :].T, ref3 @ q.T + d)


@pytest.mark.parametrize(
    "leaders",
    [
        [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]],  # collinear
        [[0.0, 0.0], [0.0, 0.0], [1.0, 3.0]],  # coincident
        [[0.0, 0.0], [1000.0, 0.0], [500.0, 1e-7]],  # collinear to round-off
    ],
)
def test_singular_leaders_raise(leaders: list[list[float]]) -> None:
    ref = np.vstack([leaders, [[0.3, 0.1]]])
    with pytest.raises(FormationError, match="leaders 1, 2, 3"):
        build_formation(ref)


def test_follower_outside_triangle_raises_unless_allowed() -> None:
    ref = REF_XY_M.copy()
    ref[5] = [6.0, 6.0]
    with pytest.raises(FormationError, match="follower 6 .*outside"):
        build_formation(ref)
    f = build_formation(ref, allow_negative_alpha=True)
    assert np.any(f.alpha[2] < 0)
    np.testing.assert_allclose(f.alpha[2] @ ref[:3], ref[5], atol=1e-12)


def test_bad_shapes_and_values_raise() -> None:
    with pytest.raises(FormationError, match=r"shape \(N, 2\)"):
        build_formation(np.zeros((5, 3)))
    with pytest.raises(FormationError, match="at least the 3 leaders"):
        build_formation(np.zeros((2, 2)))
    bad = REF_XY_M.copy()
    bad[4, 1] = np.nan
    with pytest.raises(FormationError, match="agent 5"):
        build_formation(bad)
    dup = REF_XY_M.copy()
    dup[7] = dup[6]
    with pytest.raises(FormationError, match="agents 7 and 8"):
        build_formation(dup)
    with pytest.raises(FormationError, match="lead must have shape"):
        desired_positions(build_formation(REF_XY_M), np.zeros((3, 5, 4)))
    assert issubclass(FormationError, EstimatorError) and issubclass(EstimatorError, ValueError)
