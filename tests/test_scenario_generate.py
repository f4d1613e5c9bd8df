"""`mqs scenario generate`: lattice scenarios that load, stay localizable and keep the spacing."""

import subprocess
import sys

import numpy as np
import pytest

from gcs.planning.plan import plan_path
from gcs.scenario import ScenarioError, load_scenario, parse_scenario
from gcs.scenario_generate import generate_scenario_text, lattice_formation


@pytest.mark.parametrize("n", [4, 8, 32, 128])
def test_generated_scenario_loads_with_the_lattice_spacing(n: int) -> None:
    sc = parse_scenario(generate_scenario_text(n, 2.0), f"gen{n}")
    assert sc.n_agents == n
    ref = np.asarray(sc.ref_xy_m)
    d = np.hypot(*(ref[:, None, :] - ref[None, :, :]).transpose(2, 0, 1))
    assert d[~np.eye(n, dtype=bool)].min() >= 2.0 - 1e-6
    assert (np.asarray(sc.formation.alpha) > 0).all()  # strictly inside the leader triangle
    assert all(len(nb) == 3 for nb in sc.graph.in_neighbours[3:])


def test_world_is_scaled_with_the_formation_and_a_star_finds_a_path() -> None:
    base = load_scenario(None)
    big = parse_scenario(generate_scenario_text(128, 2.0), "gen128")
    _, radius = lattice_formation(128, 2.0)
    scale = radius / 5.0
    assert scale > 2.0
    goal_xy = np.asarray(base.planning.goal_m[:2])
    np.testing.assert_allclose(big.planning.goal_m[:2], goal_xy * scale)
    assert big.planning.goal_m[2] == base.planning.goal_m[2]
    path = plan_path(big)
    assert len(path.waypoints_m) >= 3  # the obstacles still make it turn


@pytest.mark.parametrize(
    ("args", "field"),
    [
        ((3, 2.0), "--agents"),
        ((5000, 2.0), "--agents"),
        ((8, 0.0), "--spacing-m"),
        # closer than 2(δ + ε): it failed on the generated file's agents.ref_xy_m instead
        ((8, 0.1), r"--spacing-m 0.1 must exceed 2\(δ \+ ε\) = 1.4 m"),
    ],
)
def test_bad_arguments_are_named(args, field) -> None:
    with pytest.raises(ScenarioError, match=field):
        generate_scenario_text(*args)


def test_cli_prints_a_valid_file(tmp_path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "gcs.cli", "scenario", "generate", "--agents", "16"],
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    f = tmp_path / "n16.toml"
    f.write_text(out.stdout)
    assert load_scenario(f).n_agents == 16
    bad = subprocess.run(
        [sys.executable, "-m", "gcs.cli", "scenario", "generate", "--agents", "1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "--agents" in bad.stderr and "Traceback" not in bad.stderr


def test_everything_but_agents_graph_and_world_is_the_default() -> None:
    base = load_scenario(None)
    gen = parse_scenario(generate_scenario_text(32, 2.0), "gen32")
    for name in ("seed", "dt_s", "quad", "gains", "yaw_gains", "filter", "noise", "safety"):
        assert getattr(gen, name) == getattr(base, name), name
    assert gen.filter.freeze_rtol == base.filter.freeze_rtol > 0.0
