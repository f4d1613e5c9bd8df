"""The per-axis filter holds its covariance once it has converged (FilterSettings.freeze_rtol):
same numbers as recomputing every step, to rounding level, whatever the arrived rows do."""

import numpy as np
import pytest

from estimator.errors import FilterError
from estimator.filters import make_filter
from estimator.kalman import FilterSettings
from tests.test_estimator_kalman import DT_S, _lead, _model, _simulate


def _masks(m0: int, steps: int, seed: int) -> list[np.ndarray]:
    """Runs of all rows, runs of one fixed lossy mask, and single random masks, interleaved."""
    rng = np.random.default_rng(seed)
    lossy = rng.random(m0) > 0.3
    out = []
    for k in range(steps):
        phase = (k // 120) % 3
        if phase == 0:
            out.append(np.ones(m0, dtype=bool))
        elif phase == 1:
            out.append(lossy.copy())
        else:
            out.append(rng.random(m0) > 0.2)
    return out


def _run(filt, ys, masks):
    xs, pd, frozen = [], [], []
    for k, (y, m) in enumerate(zip(ys, masks, strict=True)):
        xs.append(filt.step(None if k == 0 else _lead(k - 1), y, m))
        pd.append(filt.p_diag)
        frozen.append(filt.frozen)
    return np.array(xs), np.array(pd), np.array(frozen)


def test_frozen_filter_equals_recomputed_filter_to_rounding() -> None:
    model = _model()
    steps = 720
    x0, _, ys = _simulate(model, "euler", steps, seed=11)
    masks = _masks(model.graph.n_rows, steps, seed=5)
    exact = make_filter(model, DT_S, FilterSettings(freeze_rtol=0.0), x0)
    held = make_filter(model, DT_S, FilterSettings(), x0)
    xe, pe, fe = _run(exact, ys, masks)
    xh, ph, fh = _run(held, ys, masks)
    assert not fe.any()
    # it froze in the runs of a repeated mask, and never during the random-mask phase
    assert fh[100:120].all() and fh[220:240].all() and fh[460:480].all()
    random_phase = np.r_[241:360, 601:720]
    assert fh[random_phase].sum() == 0
    assert np.abs(xh - xe).max() <= 1e-12 * np.abs(xe).max()
    assert np.abs(ph - pe).max() <= 1e-13 * np.abs(pe).max()


def test_frozen_step_keeps_prior_and_innovation_consistent() -> None:
    model = _model()
    x0, _, ys = _simulate(model, "euler", 200, seed=2)
    masks = [np.ones(model.graph.n_rows, dtype=bool)] * 200
    exact = make_filter(model, DT_S, FilterSettings(freeze_rtol=0.0), x0)
    held = make_filter(model, DT_S, FilterSettings(), x0)
    _run(exact, ys, masks)
    _, _, frozen = _run(held, ys, masks)
    assert frozen[-1]
    scale = np.abs(exact.x).max()
    assert np.abs(held.x_prior - exact.x_prior).max() <= 1e-12 * scale
    assert np.abs(held.innovation - exact.innovation).max() <= 1e-12 * scale
    np.testing.assert_allclose(held.gain, exact.gain, rtol=1e-9, atol=1e-15)


def test_a_new_mask_thaws_the_covariance() -> None:
    model = _model()
    x0, _, ys = _simulate(model, "euler", 120, seed=4)
    m0 = model.graph.n_rows
    held = make_filter(model, DT_S, FilterSettings(), x0)
    exact = make_filter(model, DT_S, FilterSettings(freeze_rtol=0.0), x0)
    for k in range(100):
        for f in (held, exact):
            f.step(None if k == 0 else _lead(k - 1), ys[k], np.ones(m0, dtype=bool))
    assert held.frozen
    frozen_diag = held.p_diag
    lossy = np.ones(m0, dtype=bool)
    lossy[4] = False  # the first follower's second in-neighbour row
    for f in (held, exact):
        f.step(_lead(99), ys[100], lossy)
    assert not held.frozen
    # recomputed: the follower's position variance grew, as the exact filter's did
    assert (held.p_diag[:, 0, 3] > frozen_diag[:, 0, 3]).all()
    np.testing.assert_allclose(held.p_diag, exact.p_diag, rtol=1e-12)


@pytest.mark.parametrize("bad", [-1e-14, 1e-2, float("nan"), "1e-14", True])
def test_bad_freeze_tolerance_is_named(bad) -> None:
    with pytest.raises(FilterError, match="freeze_rtol"):
        FilterSettings(freeze_rtol=bad)
