"""The SITL evaluation feed hands steps over in order, once their truth is in (or carried)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from gcs.sitl.evaluation_feed import EvaluationFeed

N, K = 4, 12


def _process():
    rng = np.random.default_rng(7)
    sc = SimpleNamespace(dt_s=0.01, formation=SimpleNamespace(H=rng.random((N, 3))))
    lead = rng.random((K, 3, 5, 3))
    return SimpleNamespace(
        sc=sc,
        truth=np.full((K, N, 4, 3), np.nan),
        w2=np.full((K, N, 4), np.nan),
        fusion=SimpleNamespace(lead_all=lead),
    )


def _out(k):
    return SimpleNamespace(estimate=np.full((3, 4, N), float(k)), p_diag=np.ones((3, 4, N)))


def test_steps_go_out_in_order_once_truth_and_rotors_are_in():
    fc, seen = _process(), []
    feed = EvaluationFeed([seen.append], max_lag_steps=5, process=fc)
    for k in range(K):
        if k >= 1:  # the evaluation port delivers truth of k-1 and ω² of k-2
            fc.truth[k - 1] = k - 1
        if k >= 2:
            fc.w2[k - 2] = 4.0
        feed.on_step(k, _out(k))
        assert [s.step for s in seen] == list(range(max(k - 1, 0)))
    fc.truth[K - 1], fc.w2[K - 2 :] = K - 1, 4.0
    feed.finish()
    assert [s.step for s in seen] == list(range(K))
    s = seen[3]
    assert np.all(s.derivs == 3) and np.all(s.rotor_speed_rad_s == 2.0) and not s.carried
    assert np.all(s.estimate == 3.0)  # the estimate of its own step, copied when it came
    h, lead = fc.sc.formation.H, fc.fusion.lead_all[3, :, 0, :]
    assert np.allclose(s.desired_m, h @ lead.T)


def test_a_step_missing_past_the_lag_goes_out_with_the_previous_rows():
    fc, seen = _process(), []
    feed = EvaluationFeed([seen.append], max_lag_steps=3, process=fc)
    fc.truth[0], fc.w2[0] = 1.0, 9.0
    fc.truth[1], fc.w2[1] = 2.0, 16.0
    fc.truth[1, 2] = np.nan  # vehicle 3's truth of step 1 never comes
    for k in range(5):
        feed.on_step(k, _out(k))
    assert [s.step for s in seen] == [0, 1]  # step 1 forced out at k = 4 (lag 3)
    assert seen[1].carried and feed.steps_carried == 1
    assert np.all(seen[1].derivs[2] == 1.0) and np.all(seen[1].derivs[[0, 1, 3]] == 2.0)


def test_a_lag_below_two_steps_is_refused():
    with pytest.raises(ValueError, match="max_lag_steps"):
        EvaluationFeed([], max_lag_steps=1)
