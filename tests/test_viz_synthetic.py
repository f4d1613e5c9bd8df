"""A small synthetic run for the visualisation tests, built without the engine, and checks that
it is the run it claims to be (so the other viz tests rest on a sound input).

The formation translates rigidly (Q = I) through three waypoints with the paper's quintic β;
true positions scatter about the desired ones, estimates about the true ones (seeded).
"""

import numpy as np

from gcs.engine import RunSeries
from gcs.planning.obstacles import Box, Cylinder
from gcs.safety import reference_min_distance_m
from gcs.viz.inputs import SceneInfo, VizInputs
from gcs.viz.live import min_pairwise_distance_m

REF_XY_M = np.array(
    [[0.0, 0.0], [8.0, 0.0], [4.0, 7.0], [4.0, 2.0], [3.0, 3.5], [5.0, 3.5], [4.0, 5.0], [2.5, 1.5]]
)
WAYPOINTS_M = np.array([[0.0, 0.0, 5.0], [20.0, 0.0, 5.0], [20.0, 15.0, 6.0]])


def alpha_of(ref_xy_m: np.ndarray) -> np.ndarray:
    """The paper's eq. (alpha): barycentric weights of the followers in the leader triangle."""
    m = np.vstack([ref_xy_m[:3].T, np.ones(3)])
    rhs = np.vstack([ref_xy_m[3:].T, np.ones(len(ref_xy_m) - 3)])
    return np.linalg.solve(m, rhs).T


def proximity_edges(ref_xy_m: np.ndarray, k: int = 3) -> tuple[tuple[int, int], ...]:
    out = []
    for i in range(3, len(ref_xy_m)):
        d = np.linalg.norm(ref_xy_m - ref_xy_m[i], axis=1)
        d[i] = np.inf
        out.extend((i, int(j)) for j in np.argsort(d, kind="stable")[:k])
    return tuple(out)


def synthetic_scene(total_time_s: float = 4.0, dt_s: float = 0.01) -> SceneInfo:
    return SceneInfo(
        ref_xy_m=REF_XY_M,
        alpha=alpha_of(REF_XY_M),
        edges=proximity_edges(REF_XY_M),
        obstacles=(
            Box((8.0, 4.0, 0.0), (12.0, 9.0, 10.0), "block"),
            Cylinder((26.0, 6.0), 2.0, 0.0, 12.0, "tower"),
        ),
        waypoints_m=WAYPOINTS_M,
        delta_m=0.5,
        omega_max_rad_s=750.0,
        vehicle_radius_m=0.2,
        d_min_m=reference_min_distance_m(REF_XY_M),
        dt_s=dt_s,
        total_time_s=total_time_s,
    )


def formation_point_m(scene: SceneInfo, t_s: np.ndarray) -> np.ndarray:
    """d(t) (K, 3) through the waypoints with β(τ) = 6τ⁵ − 15τ⁴ + 10τ³ per segment."""
    starts = scene.segment_start_s
    seg = np.clip(np.searchsorted(starts, t_s, side="right") - 1, 0, len(starts) - 2)
    tau = np.clip((t_s - starts[seg]) / (starts[seg + 1] - starts[seg]), 0.0, 1.0)
    beta = 6 * tau**5 - 15 * tau**4 + 10 * tau**3
    wp = scene.waypoints_m
    return wp[seg] + beta[:, None] * (wp[seg + 1] - wp[seg])


def synthetic_inputs(seed: int = 7, total_time_s: float = 4.0, with_std: bool = True) -> VizInputs:
    scene = synthetic_scene(total_time_s)
    rng = np.random.default_rng(seed)
    n = scene.n_agents
    k = int(round(total_time_s / scene.dt_s)) + 1
    t = np.arange(k) * scene.dt_s
    ref = np.column_stack([REF_XY_M, np.zeros(n)])
    desired = ref[None] + formation_point_m(scene, t)[:, None, :]
    true = desired + 0.05 * rng.standard_normal((k, n, 3))
    est = true + 0.02 * rng.standard_normal((k, n, 3))
    std = np.full((k, n, 3), 0.02)
    series = RunSeries(
        t_s=t,
        pos_true_m=true,
        pos_desired_m=desired,
        pos_est_m=est,
        rotor_speed_rad_s=620.6 + 5.0 * rng.standard_normal((k, n, 4)),
        euler_rad=0.02 * rng.standard_normal((k, n, 3)),
        tracking_error_m=np.linalg.norm(true - desired, axis=2),
        estimation_error_m=np.linalg.norm(est - true, axis=2),
        min_separation_m=min_pairwise_distance_m(true),
        obstacle_clearance_m=np.full(k, 3.0),
        certificate_m=np.full(k, scene.d_min_m),  # Q = I: σ_min = 1
    )
    return VizInputs(scene, series, pos_std_m=std if with_std else None)


def test_followers_are_barycentric_combinations_of_leaders():
    inputs = synthetic_inputs()
    alpha = inputs.scene.alpha
    assert np.allclose(alpha.sum(axis=1), 1.0)
    assert np.all(alpha > 0)  # inside the leader triangle
    d = inputs.series.pos_desired_m
    assert np.allclose(np.einsum("fl,klc->kfc", alpha, d[:, :3]), d[:, 3:])


def test_formation_reaches_every_waypoint_at_its_time():
    scene = synthetic_scene()
    d = formation_point_m(scene, scene.segment_start_s)
    assert np.allclose(d, scene.waypoints_m)
