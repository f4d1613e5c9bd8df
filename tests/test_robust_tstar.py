"""Robust T* (`mqs plan --seeds M`, #21 item 2): Clopper–Pearson bounds, reproducible seeds,
and a search whose answer each seed's own run confirms."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
from engine_scenarios import short_scenario
from scipy.stats import binom

from gcs.planning.plan import plan_path
from gcs.robust_tstar import (
    find_robust_tstar,
    fly_over_seeds,
    lower_bound,
    min_runs,
    seeds,
    upper_bound,
)
from gcs.tstar import fly_candidate

MQS = Path(sys.executable).with_name("mqs")


@pytest.mark.parametrize(("k", "n"), [(1, 5), (7, 10), (57, 60), (60, 60), (0, 4)])
@pytest.mark.parametrize("c", [0.9, 0.95])
def test_the_bounds_are_clopper_pearson(k, n, c):
    """The lower bound L solves P(X >= k | n, L) = 1 − c, the upper U P(X <= k | n, U) = 1 − c
    (scipy's binomial distribution, not the beta quantiles the module uses)."""
    lo, hi = lower_bound(k, n, c), upper_bound(k, n, c)
    assert 0.0 <= lo < k / n < hi <= 1.0 or (k == 0 and lo == 0.0) or (k == n and hi == 1.0)
    if k > 0:
        assert binom.sf(k - 1, n, lo) == pytest.approx(1 - c, rel=1e-9)
    if k < n:
        assert binom.cdf(k, n, hi) == pytest.approx(1 - c, rel=1e-9)


def test_the_fewest_runs_that_can_show_p_at_confidence_c():
    assert min_runs(0.95, 0.95) == 59  # as the issue says: 60/60 gives 0.951, 50/50 0.942
    assert round(lower_bound(60, 60, 0.95), 3) == 0.951
    assert round(lower_bound(50, 50, 0.95), 3) == 0.942
    for c, p in ((0.9, 0.5), (0.99, 0.9), (0.5, 0.5)):
        m = min_runs(c, p)
        assert lower_bound(m, m, c) >= p > lower_bound(m - 1, m - 1, c) or m == 1


def test_seeds_come_from_the_scenario_seed_and_differ():
    a, b = seeds(2024, 20), seeds(2024, 20)
    assert a == b and len(set(a)) == 20
    assert seeds(2025, 20) != a
    assert seeds(2024, 5) == a[:5]  # a longer campaign extends a shorter one


def test_a_candidate_stops_flying_seeds_once_its_failures_decide_it():
    sc = short_scenario()
    path = plan_path(sc)
    m = min_runs(0.9, 0.8)  # 11: showing 0.8 at confidence 0.9 then allows no failure
    run_seeds = seeds(sc.seed, m)
    assert lower_bound(m - 1, m, 0.9) < 0.8 <= lower_bound(m, m, 0.9)
    # far too fast: every seed fails, and the first failure already decides it
    c = fly_over_seeds(sc, path, 1.0, run_seeds, 0.9, 0.8)
    assert not c.feasible and c.runs == 1 and c.successes == 0 and c.of == m
    assert sum(c.failed_by.values()) == 1 and c.first_violation is not None


@pytest.mark.slow
def test_at_the_robust_tstar_every_seed_flies_safe_and_below_it_one_does_not():
    sc = short_scenario()  # its own bracket starts above its T*: search from 1 s
    sc = dataclasses.replace(sc, tstar=dataclasses.replace(sc.tstar, t_min_s=1.0, tolerance_s=0.5))
    path = plan_path(sc)
    c, p = 0.9, 0.5  # 4 runs, all of which must be safe
    m = min_runs(c, p)
    assert m == 4
    res = find_robust_tstar(sc, path, m, confidence=c, success=p)
    assert res.t_star_s is not None and res.runs == m
    at = [cand for cand in res.candidates if cand.total_time_s == res.t_star_s][0]
    assert at.feasible and at.successes == at.runs == m
    for s in res.seeds:  # each seed's own single run, flown independently, agrees
        one, _ = fly_candidate(dataclasses.replace(sc, seed=s), path, res.t_star_s, False)
        assert one.feasible, s
    below = max(
        (cand for cand in res.candidates if cand.total_time_s < res.t_star_s),
        key=lambda cand: cand.total_time_s,
    )
    assert not below.feasible and below.successes < below.runs
    assert res.t_star_s - below.total_time_s <= sc.tstar.tolerance_s
    again = find_robust_tstar(sc, path, m, confidence=c, success=p)
    assert again.t_star_s == res.t_star_s  # reproducible: the same seeds, the same answer
    d = res.to_dict()
    assert d["runs"] == m and d["min_runs"] == m and d["seeds"] == res.seeds
    assert all("success_lower_bound" in cand for cand in d["candidates"])


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--seeds", "50"], "that takes --seeds 59 or more"),
        (["--confidence", "0.9"], "add --seeds M"),
        (["--seeds", "60", "--T", "50"], "drop --T"),
        (["--seeds", "0"], "expected a whole number in 1..100000"),
        (["--seeds", "60", "--success", "1"], "strictly between 0 and 1"),
    ],
)
def test_bad_robust_arguments_are_one_line(argv, says):
    r = subprocess.run([str(MQS), "plan", *argv], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert r.stderr.count("\n") == 1 and says in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_plan_json_gives_each_candidate_with_its_counts(tmp_path):
    from engine_scenarios import edited_default

    path = tmp_path / "short.toml"
    path.write_text(edited_default())
    r = subprocess.run(
        [str(MQS), "plan", "--scenario", str(path), "--seeds", "4", "--confidence", "0.9",
         "--success", "0.5", "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    ts = json.loads(r.stdout)["tstar"]
    assert ts["runs"] == 4 and ts["confidence"] == 0.9 and ts["success"] == 0.5
    for cand in ts["candidates"]:
        assert cand["of"] == 4 and 0 <= cand["successes"] <= cand["runs"] <= 4
        assert cand["successes"] + sum(cand["failed_by"].values()) == cand["runs"]
        assert cand["success_lower_bound"] <= cand["success_upper_bound"]


@pytest.mark.parametrize(
    ("line", "says"),
    [
        ("# total_time_s = ", "sets total_time_s = 50 s"),
        ("noise_free = false", "noise_free = true"),
    ],
)
def test_seeds_refuse_a_scenario_that_leaves_nothing_to_search(tmp_path, line, says):
    from gcs.scenario import default_scenario_text

    text = default_scenario_text()
    edit = "total_time_s = 50.0 #" if line.startswith("#") else "noise_free = true"
    assert line in text
    path = tmp_path / "s.toml"
    path.write_text(text.replace(line, edit, 1))
    r = subprocess.run([str(MQS), "plan", "--scenario", str(path), "--seeds", "60"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and says in r.stderr, r.stderr
