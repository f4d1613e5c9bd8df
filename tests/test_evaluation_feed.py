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


def test_a_lost_vehicle_is_nan_and_left_out_of_the_safety_records(tmp_path):
    from gcs.logbook import open_log, topics
    from gcs.logbook.encoding import decode_array
    from gcs.logbook.runlog import RunLog
    from gcs.sitl.evaluation_feed import log_sink

    fc, seen = _process(), []
    rng = np.random.default_rng(3)
    pos = rng.uniform(-20.0, 20.0, (K, N, 4, 3))
    fc.truth[:] = pos
    fc.w2[:] = 4.0
    fc.truth[4:, 1] = np.nan  # vehicle 2 dies after step 3 ...
    fc.w2[4:, 1] = np.nan
    fc.truth[6, 3] = np.nan  # ... and vehicle 4's truth of step 6 is merely late
    fc.links = {1: SimpleNamespace(lost_at_step=None), 2: SimpleNamespace(lost_at_step=4)}
    fc.links |= {a: SimpleNamespace(lost_at_step=None) for a in (3, 4)}
    path = tmp_path / "lost.mcap"
    with RunLog(path, decode=()) as log:
        feed = EvaluationFeed([seen.append, log_sink(log, 10_000_000)], max_lag_steps=3, process=fc)
        for k in range(K):
            feed.on_step(k, _out(k))
        feed.finish()
    assert [s.step for s in seen] == list(range(K))
    s6 = seen[6]
    assert s6.carried and list(s6.lost) == [False, True, False, False]
    assert np.isnan(s6.derivs[1]).all() and np.isnan(s6.rotor_speed_rad_s[1]).all()
    assert np.array_equal(s6.derivs[3], pos[5, 3])  # late, not lost: carried
    with open_log(path) as reader:
        truth = {m.obj["step"]: m.obj for m in reader.json(topics.TRUTH_SWARM)}
        safety = {m.obj["step"]: m.obj for m in reader.json(topics.SAFETY_STEP)}
    assert sorted(truth) == sorted(safety) == list(range(K))
    logged = decode_array(truth[6]["derivs"])
    assert np.isnan(logged[1]).all() and np.array_equal(logged[[0, 2, 3]], s6.derivs[[0, 2, 3]])
    err = decode_array(safety[6]["tracking_error_m"])
    assert np.isnan(err[1]) and np.isfinite(err[[0, 2, 3]]).all()
    p = s6.derivs[[0, 2, 3], 0, :]
    d = min(np.linalg.norm(p[a] - p[b]) for a in range(3) for b in range(a + 1, 3))
    assert decode_array(safety[6]["min_separation_m"])[0] == d
    assert np.isnan(decode_array(safety[6]["max_rotor_speed_rad_s"])[1])
