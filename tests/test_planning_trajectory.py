"""Quintic segments and leader trajectories: endpoint conditions, durations, derivatives."""

import numpy as np
import pytest

from gcs.errors import PlanningError
from gcs.planning.quintic import beta_derivatives
from gcs.planning.trajectory import build_leader_trajectory, heading_q, identity_q

LEADERS_XY = np.array([[-4.33, -2.5], [4.33, -2.5], [0.0, 5.0]])
WAYPOINTS = np.array([[0.0, 0.0, 10.0], [30.0, 0.0, 10.0], [30.0, 40.0, 12.0], [0.0, 50.0, 8.0]])


def _numeric_derivative(f, t, h):
    """Central difference of f (returns arrays) at t with step h."""
    return (f(t + h) - f(t - h)) / (2 * h)


def test_beta_endpoints_and_polynomial():
    tau = np.linspace(0.0, 1.0, 11)
    b = beta_derivatives(tau, 1.0)
    np.testing.assert_allclose(b[0], 6 * tau**5 - 15 * tau**4 + 10 * tau**3, atol=1e-15)
    assert b[0, 0] == 0.0 and b[0, -1] == 1.0
    np.testing.assert_allclose(b[1:3, [0, -1]], 0.0, atol=1e-15)
    # β is symmetric: β(1−τ) = 1 − β(τ).
    np.testing.assert_allclose(b[0][::-1], 1.0 - b[0], atol=1e-14)


@pytest.mark.parametrize("duration", [0.5, 3.0, 40.0])
def test_beta_derivatives_match_finite_differences(duration):
    tau = np.linspace(0.05, 0.95, 19)
    b = beta_derivatives(tau, duration)
    h = 1e-5 * duration
    for k in range(1, 5):
        fd = (
            beta_derivatives(tau + h / duration, duration)[k - 1]
            - beta_derivatives(tau - h / duration, duration)[k - 1]
        ) / (2 * h)
        np.testing.assert_allclose(b[k], fd, rtol=1e-6, atol=1e-9 / duration**k)


def test_beta_is_held_outside_the_segment():
    b = beta_derivatives(np.array([-0.5, 1.5]), 2.0)
    np.testing.assert_array_equal(b[0], [0.0, 1.0])
    np.testing.assert_array_equal(b[1:], 0.0)


@pytest.mark.parametrize("q_mode", ["identity", "heading"])
def test_segments_hit_waypoints_with_zero_velocity_and_acceleration(q_mode):
    q = identity_q(len(WAYPOINTS)) if q_mode == "identity" else heading_q(WAYPOINTS)
    traj = build_leader_trajectory(WAYPOINTS, 120.0, LEADERS_XY, q)
    ref = np.zeros((3, 3))
    ref[:, :2] = LEADERS_XY
    for j, t_j in enumerate(traj.segment_start_s):
        # Exactly at the waypoint time, and at the left limit of the previous segment.
        for t in (t_j, t_j - 1e-9) if j > 0 else (t_j,):
            lead = traj.leader_reference(t)
            expected = (q[j] @ ref.T) + WAYPOINTS[j][:, None]
            np.testing.assert_allclose(lead[:, 0, :], expected, atol=1e-6)
            np.testing.assert_allclose(lead[:, 1:3, :], 0.0, atol=1e-6)
    # The reference configuration is relative to Γ_1: r_{i,d}(0) = Γ_1 + Q_1 r_{i,0}.
    np.testing.assert_allclose(
        traj.leader_reference(0.0)[:, 0, :], WAYPOINTS[0][:, None] + q[0] @ ref.T, atol=1e-12
    )


def test_time_is_allocated_in_proportion_to_segment_length():
    traj = build_leader_trajectory(WAYPOINTS, 250.0, LEADERS_XY)
    lengths = np.linalg.norm(np.diff(WAYPOINTS, axis=0), axis=1)
    np.testing.assert_allclose(traj.segment_durations_s / lengths, 250.0 / lengths.sum())
    assert traj.segment_start_s[0] == 0.0 and traj.segment_start_s[-1] == 250.0
    np.testing.assert_allclose(np.diff(traj.segment_start_s), traj.segment_durations_s)
    assert traj.total_time_s == 250.0


def test_leader_derivatives_match_finite_differences_inside_segments():
    traj = build_leader_trajectory(WAYPOINTS, 90.0, LEADERS_XY, heading_q(WAYPOINTS))
    rng = np.random.default_rng(7)
    starts, ends = traj.segment_start_s[:-1], traj.segment_start_s[1:]
    for j in range(traj.n_segments):
        for t in rng.uniform(starts[j] + 0.5, ends[j] - 0.5, size=4):
            lead = traj.leader_reference(t)
            for k in range(1, 5):
                fd = _numeric_derivative(lambda s, k=k: traj.leader_reference(s)[:, k - 1], t, 1e-4)
                np.testing.assert_allclose(lead[:, k], fd, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("q_mode", ["identity", "heading"])
def test_many_equals_single_and_holds_after_the_end(q_mode):
    q = identity_q(len(WAYPOINTS)) if q_mode == "identity" else heading_q(WAYPOINTS)
    traj = build_leader_trajectory(WAYPOINTS, 60.0, LEADERS_XY, q)
    assert traj.q_is_constant is (q_mode == "identity")
    t = np.concatenate([[-1.0, 3.3, 17.0, 59.999, 75.0], traj.segment_start_s])
    many = traj.leader_reference_many(t)
    assert many.shape == (len(t), 3, 5, 3)
    for k, tk in enumerate(t):
        np.testing.assert_allclose(many[k], traj.leader_reference(tk), rtol=1e-14, atol=1e-12)
    t = np.array([-1.0, 0.0, 75.0, 60.0])
    many = traj.leader_reference_many(t)
    np.testing.assert_array_equal(many[-1], many[-2])  # held at the goal
    np.testing.assert_array_equal(many[-1][:, 1:], 0.0)
    np.testing.assert_array_equal(many[0][:, 1:], 0.0)


def test_leaders_follow_the_homogeneous_transformation():
    """r_{i,d}(t) = Q(t) r_{i,0} + d(t) at every t, and all derivatives likewise."""
    traj = build_leader_trajectory(WAYPOINTS, 80.0, LEADERS_XY, heading_q(WAYPOINTS))
    t = np.linspace(0.0, 80.0, 37)
    lead = traj.leader_reference_many(t)
    q = traj.q_derivatives_many(t)  # (K, 5, 3, 3)
    d = traj.formation_point_many(t)  # (K, 3, 5)
    expected = np.einsum("kocd,dl->kcol", q, traj.leader_ref_m.T) + d[:, :, :, None]
    np.testing.assert_allclose(lead, expected, atol=1e-10)


def test_heading_turns_the_triangle_rigidly():
    traj = build_leader_trajectory(WAYPOINTS, 80.0, LEADERS_XY, heading_q(WAYPOINTS))
    pos = traj.leader_reference_many(np.linspace(0.0, 80.0, 801))[:, :, 0, :]
    ref = np.column_stack([LEADERS_XY, np.zeros(3)])
    for a, b in ((0, 1), (1, 2), (0, 2)):
        side = np.linalg.norm(pos[:, :, a] - pos[:, :, b], axis=1)
        np.testing.assert_allclose(side, np.linalg.norm(ref[a] - ref[b]), rtol=1e-12)
    # A plain matrix blend of the 90° turn would dip to cos 45°; the angle blend stays at 1.
    assert traj.min_q_singular_value(129) == pytest.approx(1.0, abs=1e-12)
    t_mid = traj.segment_start_s[0] + traj.segment_durations_s[0] / 2
    q_mid = traj.q_of_t(t_mid)
    assert np.degrees(np.arctan2(q_mid[1, 0], q_mid[0, 0])) == pytest.approx(45.0)
    np.testing.assert_allclose(traj.q_of_t(traj.segment_start_s[1]), heading_q(WAYPOINTS)[1])


def test_rotation_and_stretch_blend_separately():
    """Q_0 = I to Q_1 = R(90°)·diag(0.5, 0.5, 1): mid-segment Q = R(45°)·diag(0.75, 0.75, 1)."""
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    q1 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([0.5, 0.5, 1.0])
    wp = WAYPOINTS[:2]
    traj = build_leader_trajectory(wp, 10.0, LEADERS_XY, np.stack([np.eye(3), q1]))
    r45 = np.array([[1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, np.sqrt(2)]]) / np.sqrt(2)
    np.testing.assert_allclose(traj.q_of_t(5.0), r45 @ np.diag([0.75, 0.75, 1.0]), atol=1e-12)
    np.testing.assert_allclose(traj.q_of_t(10.0 - 1e-12), q1, atol=1e-9)
    assert traj.min_q_singular_value() == pytest.approx(0.5)
    # Q's derivatives match finite differences of Q itself.
    for t in (2.0, 5.0, 7.5):
        dq = traj.q_derivatives(t)
        for k in range(1, 5):
            fd = _numeric_derivative(lambda x, k=k: traj.q_derivatives(x)[k - 1], t, 1e-4)
            np.testing.assert_allclose(dq[k], fd, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"total_time_s": 0.0}, "total_time_s"),
        ({"total_time_s": float("nan")}, "total_time_s"),
        ({"waypoints_m": WAYPOINTS[:1]}, "waypoints_m"),
        ({"waypoints_m": np.vstack([WAYPOINTS[:2], WAYPOINTS[1:]])}, "coincide"),
        ({"leader_ref_xy_m": LEADERS_XY[:2]}, "leader_ref_xy_m"),
        ({"q_waypoints": -identity_q(4)}, "determinant"),
        ({"q_waypoints": identity_q(3)}, "q_waypoints"),
    ],
)
def test_bad_trajectory_input_is_rejected(kwargs, match):
    args = {"waypoints_m": WAYPOINTS, "total_time_s": 10.0, "leader_ref_xy_m": LEADERS_XY}
    args.update(kwargs)
    with pytest.raises(PlanningError, match=match):
        build_leader_trajectory(**args)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_paths_are_c2_and_share_one_peak_speed(seed):
    """Position, velocity, acceleration are continuous at waypoints; with T_j ∝ L_j every leg
    peaks at the same formation-point speed 1.875 L/T (β' peaks at 30/16 at τ = 1/2)."""
    rng = np.random.default_rng(seed)
    wp = np.cumsum(rng.uniform(-20.0, 20.0, (6, 3)), axis=0)
    traj = build_leader_trajectory(wp, 200.0, LEADERS_XY, heading_q(wp))
    for t_j in traj.segment_start_s[1:-1]:
        left, right = traj.leader_reference(t_j - 1e-7), traj.leader_reference(t_j)
        np.testing.assert_allclose(left[:, :3], right[:, :3], atol=1e-5)
    mid = (traj.segment_start_s[:-1] + traj.segment_start_s[1:]) / 2
    speed = np.linalg.norm(traj.formation_point_many(mid)[:, :, 1], axis=1)
    length = np.linalg.norm(np.diff(wp, axis=0), axis=1).sum()
    np.testing.assert_allclose(speed, 1.875 * length / 200.0, rtol=1e-12)
    assert not traj.waypoints_m.flags.writeable and not traj.q_waypoints.flags.writeable
