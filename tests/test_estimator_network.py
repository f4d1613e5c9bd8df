"""Network model (eqs. 7–8), discretisation, gains, the error model (eq. 10), observability."""

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from estimator.error_model import error_model
from estimator.errors import GainError, ModelError, ObservabilityError
from estimator.formation import build_formation, desired_positions
from estimator.gains import OuterLoopGains
from estimator.graph import build_graph
from estimator.layout import lead_to_full, state_to_full
from estimator.network import build_network, discretise
from estimator.observability import check_observability, require_observable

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
N = 8


def _model(orders: tuple[int, ...] = (0, 1, 2, 3), sets: object = None, **graph_kw: object):
    f = build_formation(REF_XY_M)
    g = build_graph(REF_XY_M, sets, **graph_kw)  # type: ignore[arg-type]
    return build_network(f, g, OuterLoopGains(), orders)


def test_last_block_row_is_each_agents_own_error_dynamics() -> None:
    m = _model()
    gains = OuterLoopGains()
    rng = np.random.default_rng(7)
    state = rng.standard_normal((3, 4, N))  # r, ṙ, r̈, r⃛ of every agent
    lead = rng.standard_normal((3, 5, 3))  # r_{j,d} orders of the leaders
    snap = (m.a_sys @ state_to_full(state) + m.b_sys @ lead_to_full(lead))[9 * N :]
    k = [gains.k4_pos, gains.k3_vel, gains.k2_acc, gains.k1_jerk]
    alpha = m.formation.alpha
    for i in range(N):
        for a in range(3):
            if i < 3:
                desired = lead[a, :4, i]  # leaders track their planned trajectory
            else:  # followers track Σ α_ij r_j of the leaders' actual states
                desired = alpha[i - 3] @ state[a, :, :3].T
            want = sum(k[o] * (desired[o] - state[a, o, i]) for o in range(4))
            assert snap[a * N + i] == pytest.approx(want, rel=1e-12, abs=1e-12)
    # The first three block rows are the integrator chain.
    np.testing.assert_array_equal(
        (m.a_sys @ state_to_full(state))[: 9 * N], state_to_full(state)[3 * N :]
    )


def test_full_matrices_are_the_axis_matrices_permuted() -> None:
    m = _model()
    assert m.a_sys.shape == (12 * N, 12 * N) and m.b_sys.shape == (12 * N, 36)
    np.testing.assert_array_equal(m.c_sys, np.kron(np.eye(12), m.graph.c0))
    # Permutation from (axis, order, agent) to the paper's (order, axis, agent) order.
    perm = np.arange(12 * N).reshape(3, 4, N).transpose(1, 0, 2).reshape(-1)
    a_blk = scipy.linalg.block_diag(*[m.a_axis] * 3)
    np.testing.assert_array_equal(m.a_sys, a_blk[np.ix_(perm, perm)])
    uperm = np.arange(36).reshape(3, 4, 3).transpose(1, 0, 2).reshape(-1)
    b_blk = scipy.linalg.block_diag(*[m.b_axis] * 3)
    np.testing.assert_array_equal(m.b_sys, b_blk[np.ix_(perm, uperm)])


@pytest.mark.parametrize("orders", [(0,), (0, 1), (0, 1, 2, 3)])
def test_measured_orders(orders: tuple[int, ...]) -> None:
    m = _model(orders)
    m0 = m.graph.n_rows
    assert m.c_axis.shape == (len(orders) * m0, 4 * N)
    assert m.c_sys.shape == (3 * len(orders) * m0, 12 * N)
    state = np.random.default_rng(1).standard_normal((3, 4, N))
    y = (m.c_axis @ state[1].reshape(-1)).reshape(len(orders), m0)
    for kk, order in enumerate(orders):
        np.testing.assert_allclose(y[kk], m.graph.c0 @ state[1, order])
    assert check_observability(m).observable


def test_discretisation_euler_and_exact() -> None:
    m = _model()
    dt = 0.01
    eu = discretise(m, dt, "euler")
    np.testing.assert_array_equal(eu.f_axis, np.eye(4 * N) + m.a_axis * dt)
    np.testing.assert_array_equal(eu.g_axis, m.b_axis * dt)
    ex = discretise(m, dt, "exact")
    np.testing.assert_allclose(ex.f_axis, scipy.linalg.expm(m.a_axis * dt), atol=1e-13)
    # Exact ZOH: one step of the constant-input ODE.
    rng = np.random.default_rng(2)
    x0, u = rng.standard_normal(4 * N), rng.standard_normal(12)
    sol = solve_ivp(lambda t, x: m.a_axis @ x + m.b_axis @ u, (0, dt), x0, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ex.f_axis @ x0 + ex.g_axis @ u, sol.y[:, -1], atol=1e-10)
    # Euler is first order: its one-step error is O(Δt²), not zero.
    err = np.abs(eu.f_axis @ x0 + eu.g_axis @ u - sol.y[:, -1]).max()
    assert 1e-8 < err < 0.2


def test_error_model_matches_simulated_tracking_error() -> None:
    """E = X − (I_3 ⊗ H) S_L of the network obeys eq. (10) with input −(I_3 ⊗ H) S⃜_L."""
    m = _model()
    em = error_model(m)
    f = m.formation
    amp = np.random.default_rng(4).uniform(0.5, 2.0, (3, 3))
    w = 0.7

    def lead_at(t: float) -> np.ndarray:  # (3, 5, 3): r_d = amp sin(wt) and 4 derivatives
        return np.stack([amp * w**o * np.sin(w * t + o * np.pi / 2) for o in range(5)], axis=1)

    def net(t: float, x: np.ndarray) -> np.ndarray:
        return m.a_sys @ x + m.b_sys @ lead_to_full(lead_at(t))

    def err(t: float, e: np.ndarray) -> np.ndarray:
        return em.a @ e + em.b @ lead_at(t)[:, 4, :].reshape(9)

    x0 = state_to_full(desired_positions(f, lead_at(0.0))[:, :4, :])  # E(0) = 0, all orders
    ts = np.linspace(0.0, 6.0, 31)
    kw = dict(t_eval=ts, rtol=1e-10, atol=1e-12)
    xs = solve_ivp(net, (0, 6), x0, **kw).y
    es = solve_ivp(err, (0, 6), np.zeros(12 * N), **kw).y
    for k, t in enumerate(ts):
        e_true = xs[:, k] - state_to_full(desired_positions(f, lead_at(t))[:, :4, :])
        np.testing.assert_allclose(es[:, k], e_true, atol=1e-7)
    assert np.abs(es).max() > 1e-3  # the snap residual really drives an error
    # Per-axis form agrees with the full one.
    np.testing.assert_array_equal(em.b_axis[3 * N :], em.b[9 * N : 10 * N, :3])
    # With leader snap feed-forward the leaders' error rows vanish.
    ff = error_model(m, leader_snap_feedforward=True)
    np.testing.assert_array_equal(ff.b_axis[3 * N : 3 * N + 3], 0.0)


def test_gains_validation() -> None:
    assert OuterLoopGains().characteristic_roots().real.max() < 0
    with pytest.raises(GainError, match="not Hurwitz.*roots"):
        OuterLoopGains(k1_jerk=1.0, k2_acc=1.0, k3_vel=10.0, k4_pos=1.0)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(GainError, match="k3_vel"):
            OuterLoopGains(k3_vel=bad)
    with pytest.raises(GainError, match="k1_jerk"):
        OuterLoopGains(k1_jerk="10")  # type: ignore[arg-type]


def test_model_input_errors() -> None:
    f = build_formation(REF_XY_M)
    g = build_graph(REF_XY_M)
    for orders, match in [
        ((), "empty"),
        ((0, 4), "0..3"),
        ((0, 0), "repeats"),
        ((1, 2), "include 0"),
    ]:
        with pytest.raises(ModelError, match=match):
            build_network(f, g, OuterLoopGains(), orders)
    g7 = build_graph(REF_XY_M[:7])
    with pytest.raises(ModelError, match="graph has 7 agents"):
        build_network(f, g7, OuterLoopGains())
    m = build_network(f, g, OuterLoopGains())
    for dt in (0.0, -0.01, float("nan"), float("inf")):
        with pytest.raises(ModelError, match="dt_s"):
            discretise(m, dt)
    with pytest.raises(ModelError, match="unknown"):
        discretise(m, 0.01, "tustin")
    with pytest.raises(ModelError, match="too large for forward Euler"):
        discretise(m, 0.5, "euler")
    discretise(m, 0.5, "exact")  # the exact form is fine at any step


def test_observability_names_the_lost_agents() -> None:
    m = _model((0,), [[0, 1], [3], [4, 2], [7], [6]], require_localizable=False)
    rep = check_observability(m)
    assert not rep.observable
    assert rep.unobservable_agents == (6, 7)
    assert rep.unobservable_dim == 4  # one common shift per order
    assert "agent 7" in rep.reasons[0] and "no chain" in rep.reasons[0]
    with pytest.raises(ObservabilityError, match=r"agents \[7, 8\] cannot be localized"):
        require_observable(m)
    # Cross-check by the PBH test: A's eigenvalues are the gains' characteristic roots, and
    # rank [A − λI; C] drops by one per unobservable mode (one per root here).
    a, c = m.a_axis, m.c_axis
    drops = [
        4 * N - np.linalg.matrix_rank(np.vstack([a - lam * np.eye(4 * N), c]), tol=1e-8)
        for lam in OuterLoopGains().characteristic_roots()
    ]
    assert drops == [1, 1, 1, 1]
    full = _model((0,))
    for lam in OuterLoopGains().characteristic_roots():
        pbh = np.vstack([full.a_axis - lam * np.eye(4 * N), full.c_axis])
        assert np.linalg.matrix_rank(pbh, tol=1e-8) == 4 * N
    require_observable(_model())
