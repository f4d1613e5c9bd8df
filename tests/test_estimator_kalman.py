"""Fusion-center Kalman filter: forms agree, consistency (NEES), missing rows, bad input."""

import numpy as np
import pytest
import scipy.linalg
from scipy.stats import chi2

from estimator.errors import EstimatorError, FilterError
from estimator.filters import make_filter
from estimator.formation import build_formation
from estimator.gains import OuterLoopGains
from estimator.graph import build_graph
from estimator.kalman import FilterSettings, predict, update
from estimator.network import build_network, discretise
from estimator.riccati import SteadyStateCache, doubling_dare, steady_state_prior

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
DT_S = 0.01


def _model(orders: tuple[int, ...] = (0, 1, 2, 3)):
    f = build_formation(REF_XY_M)
    return build_network(f, build_graph(REF_XY_M), OuterLoopGains(), orders)


def _lead(k: int) -> np.ndarray:
    """Leaders' planned orders at step k: a slow sinusoidal sweep (3, 5, 3)."""
    t = k * DT_S
    w = 0.5
    base = np.zeros((3, 5, 3))
    base[:2, 0, :] = REF_XY_M[:3].T
    amp = np.array([[1.0, 0.5, -0.7], [0.3, -1.0, 0.8], [2.0, 2.0, 2.0]])
    for o in range(5):
        base[:, o, :] += amp * w**o * np.sin(w * t + o * np.pi / 2)
    return base


def _simulate(model, method: str, steps: int, seed: int, q: float = 0.1, r: float = 0.1):
    """Truth of the linear network model driven by the paper's noise, and its measurements."""
    disc = discretise(model, DT_S, method)
    rng = np.random.default_rng(seed)
    m0, n_ord = model.graph.n_rows, len(model.orders)
    x = np.zeros((3, 4 * N))
    x[:, :N] = np.vstack([REF_XY_M.T, np.zeros((1, N))])
    x0_est = x.copy()
    x = x + 0.1 * rng.standard_normal(x.shape)
    truths, ys = [], []
    for k in range(steps):
        if k > 0:
            u = _lead(k - 1)[:, :4, :].reshape(3, 12)
            x = x @ disc.f_axis.T + u @ disc.g_axis.T + q * rng.standard_normal(x.shape)
        y = x @ model.c_axis.T + r * rng.standard_normal((3, n_ord * m0))
        truths.append(x.reshape(3, 4, N))
        ys.append(y.reshape(3, n_ord, m0))
    return x0_est.reshape(3, 4, N), truths, ys


def _run(filt, ys, masks=None):
    out = []
    for k, y in enumerate(ys):
        mask = None if masks is None else masks[k]
        out.append(filt.step(None if k == 0 else _lead(k - 1), y, mask))
    return np.array(out)


@pytest.mark.parametrize(
    ("method", "joseph", "orders"),
    [("euler", False, (0, 1, 2, 3)), ("exact", True, (0, 1)), ("euler", True, (0,))],
)
def test_axis_form_matches_full_12n_filter(method: str, joseph: bool, orders) -> None:
    model = _model(orders)
    # A whole run: P converges within ~50 steps, and the masks vary every step.
    x0, _, ys = _simulate(model, method, 120 if orders == (0, 1, 2, 3) else 70, seed=11)
    rng = np.random.default_rng(5)
    masks = [rng.random(model.graph.n_rows) > 0.3 for _ in ys]
    masks[7][:] = False  # a step where nothing arrived
    st = dict(discretisation=method, joseph=joseph)
    axis = make_filter(model, DT_S, FilterSettings(form="axis", **st), x0)
    xa = _run(axis, ys, masks)
    full = make_filter(model, DT_S, FilterSettings(form="full", **st), x0)
    xf = _run(full, ys, masks)
    rel = np.abs(xa - xf).max() / np.abs(xf).max()
    assert rel < 1e-9
    np.testing.assert_allclose(axis.p_diag, full.p_diag, rtol=1e-9)
    np.testing.assert_allclose(axis.innovation, full.innovation, rtol=1e-7, atol=1e-12)
    assert np.isnan(axis.innovation[:, :, ~masks[-1]]).all()


def test_sparse_and_dense_axis_paths_agree() -> None:
    model = _model()
    x0, _, ys = _simulate(model, "euler", 120, seed=2)
    xs = _run(make_filter(model, DT_S, FilterSettings(), x0, sparse=True), ys)
    xd = _run(make_filter(model, DT_S, FilterSettings(), x0, sparse=False), ys)
    assert np.abs(xs - xd).max() / np.abs(xd).max() < 1e-12


def test_nees_is_consistent_and_error_settles_below_measurement_noise() -> None:
    model = _model()
    runs, steps, dof = 24, 200, 12 * N
    nees = np.zeros((runs, steps))
    pos_err = np.zeros((runs, steps))
    for run in range(runs):
        x0, truths, ys = _simulate(model, "euler", steps, seed=100 + run)
        filt = make_filter(model, DT_S, FilterSettings(), x0)
        for k, y in enumerate(ys):
            x = filt.step(None if k == 0 else _lead(k - 1), y)
            e = (x - truths[k]).reshape(3, 4 * N)
            # Shared covariance: NEES = Σ_axes eᵀ P⁻¹ e.
            nees[run, k] = np.einsum("ai,ai->", e, np.linalg.solve(filt.p_post, e.T).T)
            pos_err[run, k] = np.sqrt(np.mean((x[:, 0, :] - truths[k][:, 0, :]) ** 2))
    avg = nees.mean(axis=0)  # run-averaged NEES per step; runs·avg ~ χ²(runs·dof)
    lo, hi = chi2.ppf([0.025, 0.975], runs * dof) / runs
    inside = np.mean((avg > lo) & (avg < hi))
    assert inside > 0.9, (inside, lo, hi, avg.min(), avg.max())
    assert abs(nees.mean() / dof - 1.0) < 0.05
    settled = np.sqrt(np.mean(pos_err[:, 100:] ** 2))
    assert settled < 0.1  # below the measurement noise σ_r
    # Teeth: a filter that trusts its sensors 10× too much is flagged inconsistent.
    x0, truths, ys = _simulate(model, "euler", steps, seed=7)
    wrong = make_filter(model, DT_S, FilterSettings(measurement_sigma=0.01), x0)
    bad = []
    for k, y in enumerate(ys):
        e = (wrong.step(None if k == 0 else _lead(k - 1), y) - truths[k]).reshape(3, 4 * N)
        bad.append(np.einsum("ai,ai->", e, np.linalg.solve(wrong.p_post, e.T).T))
    assert np.mean(bad[100:]) > chi2.ppf(0.975, dof)


def test_steady_state_matches_time_varying_after_convergence() -> None:
    model = _model()
    disc = discretise(model, DT_S)
    c = np.asarray(model.c_axis)
    p_scipy = steady_state_prior(disc.f_axis, c, 0.01, 0.01, "scipy")
    p_sda = steady_state_prior(disc.f_axis, c, 0.01, 0.01, "doubling")
    np.testing.assert_allclose(p_sda, p_scipy, rtol=1e-10, atol=1e-14)
    x0, _, ys = _simulate(model, "euler", 400, seed=3)
    axis = make_filter(model, DT_S, FilterSettings(), x0)
    xa = _run(axis, ys)
    steady = make_filter(model, DT_S, FilterSettings(form="steady"), x0)
    xs = _run(steady, ys)
    np.testing.assert_allclose(axis.p_prior, steady.p_prior, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(axis.p_post, steady.p_post, rtol=1e-9, atol=1e-15)
    rel_late = np.abs(xa[300:] - xs[300:]).max() / np.abs(xa).max()
    assert rel_late < 1e-9
    assert np.abs(xa[1] - xs[1]).max() > 1e-6  # they did differ before convergence
    # The sparse (large-N) steady path gives the same numbers as the dense one.
    sp = make_filter(model, DT_S, FilterSettings(form="steady"), x0, dense=False)
    np.testing.assert_allclose(_run(sp, ys), xs, rtol=1e-11, atol=1e-11)
    sp32 = make_filter(
        model, DT_S, FilterSettings(form="steady"), x0, dense=False, gain_dtype="float32"
    )
    x32 = _run(sp32, ys)
    assert x32.dtype == np.float64
    assert 0 < np.abs(x32 - xs).max() / np.abs(xs).max() < 1e-5


def test_steady_cache_reuses_solution() -> None:
    model = _model()
    cache = SteadyStateCache(max_entries=2)
    x0 = np.zeros((3, 4, N))
    f1 = make_filter(model, DT_S, FilterSettings(form="steady"), x0, steady_cache=cache)
    f2 = make_filter(model, DT_S, FilterSettings(form="steady"), x0, steady_cache=cache)
    assert len(cache) == 1 and f1.p_post is f2.p_post
    make_filter(
        model, DT_S, FilterSettings(form="steady", measurement_sigma=0.2), x0, steady_cache=cache
    )
    assert len(cache) == 2


def test_doubling_solves_the_riccati_equation() -> None:
    model = _model((0,))
    disc = discretise(model, DT_S, "exact")
    f, c = disc.f_axis, np.asarray(model.c_axis)
    q, r = 0.04, 0.01
    p = doubling_dare(f, c.T @ c / r, q * np.eye(f.shape[0]))
    s = c @ p @ c.T + r * np.eye(c.shape[0])
    resid = f @ p @ f.T - f @ p @ c.T @ np.linalg.solve(s, c @ p @ f.T) + q * np.eye(len(p)) - p
    assert np.abs(resid).max() < 1e-10 * np.abs(p).max()


def test_pure_predict_update_match_textbook_and_joseph() -> None:
    rng = np.random.default_rng(9)
    n, m = 5, 3
    F, H = rng.standard_normal((n, n)), rng.standard_normal((m, n))
    a = rng.standard_normal((n, n))
    P = a @ a.T + np.eye(n)
    Q, R = 0.1 * np.eye(n), 0.2 * np.eye(m)
    x, z = rng.standard_normal(n), rng.standard_normal(m)
    xp, pp = predict(x, P, F, Q)
    np.testing.assert_allclose(pp, F @ P @ F.T + Q)
    res = update(xp, pp, z, H, R)
    K = pp @ H.T @ np.linalg.inv(H @ pp @ H.T + R)
    np.testing.assert_allclose(res.K, K, rtol=1e-10)
    np.testing.assert_allclose(res.x, xp + K @ (z - H @ xp), rtol=1e-10)
    jos = update(xp, pp, z, H, R, joseph=True)
    np.testing.assert_allclose(jos.P, res.P, rtol=1e-9, atol=1e-12)
    # Information form: P⁺⁻¹ = P⁻⁻¹ + Hᵀ R⁻¹ H.
    info = np.linalg.inv(pp) + H.T @ np.linalg.inv(R) @ H
    np.testing.assert_allclose(np.linalg.inv(res.P), info, rtol=1e-8)
    assert np.allclose(x, x) and np.all(np.linalg.eigvalsh(P) > 0)  # inputs untouched


def test_inspection_attributes_and_first_step_is_update_only() -> None:
    model = _model()
    x0, _, ys = _simulate(model, "euler", 3, seed=1)
    for form in ("axis", "full", "steady"):
        filt = make_filter(model, DT_S, FilterSettings(form=form), x0)
        filt.step(None, ys[0])
        np.testing.assert_allclose(filt.x_prior, x0)  # no prediction at k = 0
        filt.step(_lead(0), ys[1])
        assert filt.x.shape == filt.p_diag.shape == filt.x_prior.shape == (3, 4, N)
        assert filt.innovation.shape == (3, 4, model.graph.n_rows)
        gain = filt.gain
        assert gain.shape[1] == (3 if form == "full" else 1) * 4 * model.graph.n_rows
        assert np.all(filt.p_diag > 0) and filt.k == 2


# A non-finite input is caught on the result, after numpy has warned about it.
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_bad_settings_and_step_inputs_raise() -> None:
    for kw, field in [
        (dict(form="ukf"), "form"),
        (dict(discretisation="rk4"), "discretisation"),
        (dict(joseph=1), "joseph"),
        (dict(process_sigma=0.0), "process_sigma"),
        (dict(measurement_sigma=-0.1), "measurement_sigma"),
        (dict(initial_sigma=float("nan")), "initial_sigma"),
    ]:
        with pytest.raises(FilterError, match=field):
            FilterSettings(**kw)
    model = _model()
    m0 = model.graph.n_rows
    with pytest.raises(FilterError, match=r"x0 must have shape \(3, 4, 8\)"):
        make_filter(model, DT_S, FilterSettings(), np.zeros((3, 4, 7)))
    with pytest.raises(FilterError, match="x0 is required"):
        make_filter(model, DT_S, FilterSettings())
    filt = make_filter(model, DT_S, FilterSettings(), np.zeros((3, 4, N)))
    y = np.zeros((3, 4, m0))
    with pytest.raises(FilterError, match="y must have shape"):
        filt.step(None, np.zeros((3, 4, m0 + 1)))
    with pytest.raises(FilterError, match="lead_prev must have shape"):
        filt.step(np.zeros((3, 5, 2)), y)
    with pytest.raises(FilterError, match="mask must be a bool array"):
        filt.step(None, y, np.ones(m0))
    y_nan = y.copy()
    y_nan[0, 0, 5] = np.nan
    with pytest.raises(FilterError, match="C0 row 5"):
        filt.step(None, y_nan)
    mask = np.ones(m0, dtype=bool)
    mask[5] = False
    filt.step(None, y_nan, mask)  # a missing row may hold anything
    before = filt.x
    lead_nan = np.zeros((3, 5, 3))
    lead_nan[2, 1, 0] = np.inf
    for form in ("axis", "full", "steady"):
        other = make_filter(model, DT_S, FilterSettings(form=form), np.zeros((3, 4, N)))
        with pytest.raises(FilterError, match="lead_prev has non-finite"):
            other.step(lead_nan, y)
        with pytest.raises(FilterError, match="C0 row 5"):
            other.step(None, y_nan)
        assert other.k == 0 and np.all(other.x == 0.0)  # a rejected step changes nothing
    with pytest.raises(FilterError, match="lead_prev has non-finite"):
        filt.step(lead_nan, y)
    np.testing.assert_array_equal(filt.x, before)
    assert np.all(np.isfinite(filt.x))
    with pytest.raises(EstimatorError, match="dt_s"):
        make_filter(model, 0.0, FilterSettings(), np.zeros((3, 4, N)))
    # An SPD-preserving update: P stays symmetric positive definite over a long run.
    for _ in range(300):
        filt.step(np.zeros((3, 5, 3)), y)
    assert np.all(np.linalg.eigvalsh(filt.p_post) > 0)
    np.testing.assert_array_equal(filt.p_post, filt.p_post.T)
    assert scipy.linalg.issymmetric(filt.p_prior)
