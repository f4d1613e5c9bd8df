"""Scenario files: the embedded default, and one rejection per class of bad input."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs.errors import ScenarioError
from gcs.scenario import default_scenario_text, load_scenario, parse_scenario

SRC = "my.toml"
DEFAULT = default_scenario_text()
MQS = Path(sys.executable).with_name("mqs")


def _edit(old: str, new: str, text: str = DEFAULT) -> str:
    assert text.count(old) == 1, f"{old!r} must occur once in the default scenario"
    return text.replace(old, new)


def test_default_scenario_is_the_papers_setting():
    s = load_scenario(None)
    assert s.text == DEFAULT
    assert s.agent_ids == tuple(range(1, 9))
    assert s.dt_s == 0.01 and s.total_time_s is None
    g = s.gains
    assert (g.k1_jerk, g.k2_acc, g.k3_vel, g.k4_pos) == (10.0, 35.0, 50.0, 35.0)
    assert s.safety.delta_m == 0.5 and s.safety.omega_max_rad_s == 750.0
    assert s.filter.process_sigma == 0.1 and s.filter.measurement_sigma == 0.1
    assert s.measured_orders == (0, 1, 2, 3)
    assert s.quad.hover_rotor_speed_rad_s == pytest.approx(620.6, abs=0.1)
    # Followers strictly inside the leader triangle; proximity graph with 3 in-neighbours each.
    assert np.all(s.formation.alpha > 0.05)
    assert all(len(nb) == 3 for nb in s.graph.in_neighbours[3:])
    assert set(s.graph.in_neighbours[3]) == {0, 4, 6}  # agent 4 measures 1, 5 and 7
    # d_min > 2(δ + ε) with margin.
    ref = s.ref_xy_m
    dist = np.linalg.norm(ref[:, None] - ref[None], axis=2)[np.triu_indices(8, 1)]
    assert dist.min() > 1.25 * 2 * (s.safety.delta_m + s.safety.vehicle_radius_m)
    assert len(s.obstacles) >= 4
    assert s.planning.start_m[2] == s.planning.goal_m[2] == 10.0


def test_scenario_show_prints_the_default_verbatim_and_it_parses():
    out = subprocess.run(
        [str(MQS), "scenario", "show"], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout == DEFAULT
    assert parse_scenario(out.stdout, "<stdout>").text == DEFAULT


def test_a_file_round_trips_and_total_time_is_optional(tmp_path):
    path = tmp_path / "fixed.toml"
    path.write_text(_edit("# total_time_s = 400.0", "total_time_s = 400.0"), encoding="utf-8")
    s = load_scenario(path)
    assert s.source == str(path) and s.total_time_s == 400.0
    assert s.text == path.read_text(encoding="utf-8")


@pytest.mark.parametrize(
    "old, new",
    [("# total_time_s = 400.0", "total_time_s = 1e308"), ("t_max_s = ", "t_max_s = 1e12 #")],
)
def test_a_duration_beyond_a_day_is_refused_by_name(old, new):
    """#23 item 12: 1e308 passed `scenario check` and then crashed the run."""
    from gcs.limits import MAX_TOTAL_TIME_S

    key = new.split(" = ")[0]
    with pytest.raises(ScenarioError, match=rf"{key} = .*must be <= {MAX_TOTAL_TIME_S:g} s"):
        parse_scenario(_edit(old, new), SRC)


def test_explicit_in_neighbours_equal_to_proximity_build_the_same_graph():
    proximity = load_scenario(None).graph
    lines = [
        f"{i + 1} = [{', '.join(str(j + 1) for j in nb)}]"
        for i, nb in enumerate(proximity.in_neighbours)
        if nb
    ]
    text = _edit(
        'in_neighbours = "proximity"\nn_neighbours = 3\n',
        "[graph.in_neighbours]\n" + "\n".join(lines) + "\n",
    )
    explicit = parse_scenario(text, SRC).graph
    assert explicit.in_neighbours == proximity.in_neighbours
    assert explicit.edges == proximity.edges


BAD = [
    # (old, new, fragments every message must contain)
    ("seed = 2024", "seed = 2024\ncolour = 'red'", ["unknown key 'colour'", "top level"]),
    ("delta_m = 0.5", "delta_m = 0.5\ndelta_mm = 0.4", ["'safety.delta_mm'", "delta_m"]),
    ("id = 3\n", "id = 3\nheight_m = 2.0\n", ["'agents[2].height_m'"]),
    ("dt_s = 0.01", 'dt_s = "fast"', ["dt_s = 'fast'", "must be a number"]),
    ("dt_s = 0.01", "dt_s = 0.0", ["dt_s = 0.0", "must be > 0"]),
    ("seed = 2024", "seed = -3", ["seed = -3", ">= 0"]),
    (
        "measurement_sigma = 0.1\ndisturbance",
        "measurement_sigma = -0.1\ndisturbance",
        ["sensing.measurement_sigma = -0.1", ">= 0"],
    ),
    (
        "disturbance_accel_sigma_m_s2 = 0.1",
        "disturbance_accel_sigma_m_s2 = nan",
        ["sensing.disturbance_accel_sigma_m_s2", "finite"],
    ),
    ("process_sigma = 0.1 ", "process_sigma = -1.0 ", ["filter.process_sigma = -1.0"]),
    ('form = "axis"', 'form = "fast"', ["filter: FilterSettings.form 'fast'", "axis"]),
    (
        "omega_max_rad_s = 750.0",
        "omega_max_rad_s = 600.0",
        ["safety.omega_max_rad_s = 600.0", "hover rotor speed 620.6 rad/s"],
    ),
    ("mass_kg = 0.468", "mass_kg = -0.468", ["quad.mass_kg = -0.468", "> 0"]),
    ("mass_kg = 0.468", "mass_kg = 0.468\nwings = 2", ["'quad.wings'"]),
    ("k4_pos = 35.0", "k4_pos = 5000.0", ["control.k1_jerk..k4_pos: gains are not Hurwitz"]),
    ("snap_feedforward = false", "snap_feedforward = 0", ["snap_feedforward = 0", "true or"]),
    (
        "start_m = [0.0, 0.0, 10.0]",
        "start_m = [40.0, 0.0, 10.0]",
        ["planning.start_m = [40.0, 0.0, 10.0]", "inside obstacles[0] (box 'ridge')"],
    ),
    (
        "goal_m = [165.0, 40.0, 10.0]",
        "goal_m = [195.0, 40.0, 10.0]",
        ["planning.goal_m = [195.0, 40.0, 10.0]", "inside the bounds"],
    ),
    ("start_m = [0.0, 0.0, 10.0]", "start_m = [0.0, 0.0]", ["planning.start_m", "3 numbers"]),
    ("grid_resolution_m = 1.0", "grid_resolution_m = 0.05", ["grid_resolution_m = 0.05"]),
    ('deformation = "identity"', 'deformation = "twist"', ["planning.deformation = 'twist'"]),
    (
        "ref_xy_m = [0.0, 5.0]",
        "ref_xy_m = [0.0, -2.5]",
        ["agents.ref_xy_m: leaders 1, 2, 3 are collinear"],
    ),
    # (the message named allow_negative_alpha=True, a Python argument no scenario can pass)
    (
        "ref_xy_m = [0.6, 2.3]",
        "ref_xy_m = [6.0, 2.3]",
        ["agents.ref_xy_m: follower 8", "outside", "move it strictly inside the triangle"],
    ),
    ("ref_xy_m = [0.6, 2.3]", "ref_xy_m = [0.6, 2.3, 0.0]", ["agents[7].ref_xy_m", "2 numbers"]),
    ("id = 8\n", "id = 7\n", ["agents[7].id = 7", "unique"]),
    ("id = 8\n", "id = 9\n", ["ids must be 1..8", "missing [8]"]),
    ('id = 3\nrole = "leader"', 'id = 3\nrole = "follower"', ["agents[2].role", "leader"]),
    ("measured_orders = [0, 1, 2, 3]", "measured_orders = [1, 0]", ["measured_orders = [1, 0]"]),
    ("measured_orders = [0, 1, 2, 3]", "measured_orders = [0, 4]", ["sorted list"]),
    ("measured_orders = [0, 1, 2, 3]", "measured_orders = []", ["measured_orders = []"]),
    # `mqs scenario check` passed these and `mqs run` then refused them (exit 2, no key named)
    (
        "measured_orders = [0, 1, 2, 3]",
        "measured_orders = [1, 2, 3]",
        ["sensing.measured_orders = [1, 2, 3]", "0 (position)"],
    ),
    (
        "dt_s = 0.01",
        "dt_s = 1.0",
        ["dt_s = 1.0", "filter.discretisation = 'euler'", "spectral radius", "'exact'"],
    ),
    (
        "delta_m = 0.5",
        "delta_m = 1.0",
        ["agents.ref_xy_m: agents 4 at", "1.844 m apart", "2(δ + ε) = 2.400 m"],
    ),
    ('in_neighbours = "proximity"', 'in_neighbours = "nearest"', ["graph.in_neighbours"]),
    ("n_neighbours = 3", "n_neighbours = 9", ["graph: n_neighbours must be in 1..7"]),
    ("max_m = [45.0, 25.0, 30.0]", "max_m = [30.0, 25.0, 30.0]", ["obstacles[0].max_m"]),
    ('kind = "box"\nname = "ridge"', 'kind = "cone"\nname = "ridge"', ["obstacles[0].kind"]),
    ("radius_m = 6.0", "radius_m = 0.0", ["obstacles[1].radius_m = 0.0", "> 0"]),
    ("t_max_s = 2000.0", "t_max_s = 10.0", ["tstar.t_max_s = 10.0", "t_min_s"]),
    ("[tstar]", "[t_star]", ["unknown key 't_star'"]),
    ("seed = 2024", "seed = [2024", ["not valid TOML"]),
    # #23 item 13: a mass that leaves no finite hover speed blamed safety.omega_max_rad_s
    ("mass_kg = 0.468", "mass_kg = 1e308", ["quad: mass_kg = 1e+308", "not a finite speed"]),
    ("mass_kg = 0.468", "mass_kg = 1e20", ["omega_max_rad_s", "[quad] (mass_kg = 1e+20"]),
]


@pytest.mark.parametrize(("old", "new", "fragments"), BAD, ids=[b[1][:28] for b in BAD])
def test_bad_input_names_file_key_and_value(old, new, fragments):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_edit(old, new), SRC)
    message = str(exc.value)
    assert message.startswith(f"{SRC}: ")
    for fragment in fragments:
        assert fragment in message, message
    assert isinstance(exc.value, ValueError)


def test_bad_explicit_in_neighbours_are_named():
    def with_sets(lines: str) -> str:
        return _edit(
            'in_neighbours = "proximity"\nn_neighbours = 3\n', f"[graph.in_neighbours]\n{lines}"
        )

    with pytest.raises(ScenarioError, match=r"graph\.in_neighbours\.2 = \[1\].*follower id 4\.\.8"):
        parse_scenario(with_sets("2 = [1]\n"), SRC)
    with pytest.raises(ScenarioError, match=r"my.toml: graph: follower 4 lists itself"):
        parse_scenario(with_sets("".join(f"{i} = [{i}]\n" for i in range(4, 9))), SRC)
    with pytest.raises(ScenarioError, match=r"graph\.in_neighbours\.4 = \[0, 5\].*1\.\.8"):
        parse_scenario(with_sets("4 = [0, 5]\n"), SRC)
    with pytest.raises(ScenarioError, match=r"graph\.n_neighbours = 3: applies only to"):
        parse_scenario(_edit('"proximity"\n', "{ 4 = [1, 5, 7] }\n"), SRC)
    with pytest.raises(ScenarioError, match="no set for followers"):
        parse_scenario(with_sets("4 = [1, 5, 7]\n"), SRC)


def test_missing_file_and_missing_key_are_clear(tmp_path):
    with pytest.raises(ScenarioError, match="nope.toml: cannot read the scenario file"):
        load_scenario(tmp_path / "nope.toml")
    text = _edit("dt_s = 0.01 ", "")
    with pytest.raises(ScenarioError, match=r"^my.toml: missing key dt_s in the top level$"):
        parse_scenario(text, SRC)


def test_sizes_beyond_the_limits_are_refused_before_parsing(tmp_path):
    """#23 item 13: a 50 MB file with 655,365 obstacles took 77 s and 1.3 GB to accept."""
    from gcs.limits import MAX_OBSTACLES, MAX_SCENARIO_BYTES

    box = '\n[[obstacles]]\nkind = "box"\nmin_m = [{i}.0, 500, 0]\nmax_m = [{i}.5, 501, 1]\n'
    many = DEFAULT + "".join(box.format(i=i) for i in range(MAX_OBSTACLES + 1 - 5))
    with pytest.raises(ScenarioError, match=f"at most {MAX_OBSTACLES}"):
        parse_scenario(many, SRC)
    big = DEFAULT + "#" * MAX_SCENARIO_BYTES
    with pytest.raises(ScenarioError, match=f"at most {MAX_SCENARIO_BYTES} bytes"):
        parse_scenario(big, SRC)
    path = tmp_path / "big.toml"
    path.write_text(big)
    with pytest.raises(ScenarioError, match=f"{path}: {len(big.encode())} bytes"):
        load_scenario(path)


def test_explain_prints_the_values_used_and_marks_the_defaults(tmp_path):
    """#23 item 13: a key left out inside a table was filled in silently."""
    path = tmp_path / "no_mass.toml"
    path.write_text(_edit("mass_kg = 0.468\n", "").replace("k4_pos = 35.0\n", ""))
    out = subprocess.run([str(MQS), "scenario", "check", str(path), "--explain"],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    lines = [
        ln.split("#")[0].split() + (["default"] if "# default" in ln else [])
        for ln in out.stdout.splitlines()
    ]
    by_key = {ln[0]: ln[2:] for ln in lines if len(ln) >= 3 and ln[1] == "="}
    assert by_key["mass_kg"] == ["0.468", "default"]  # QuadParams' own default
    assert by_key["k4_pos"] == ["35.0", "default"]
    assert by_key["gravity_m_s2"] == ["9.81"]  # given in the file: not marked
    sc = load_scenario(path)
    for i, nb in enumerate(sc.graph.in_neighbours):  # the in-neighbours proximity chose
        if nb:
            assert f"{i + 1} = [{', '.join(str(j + 1) for j in nb)}]" in out.stdout


def test_check_plans_the_path_and_refuses_a_goal_the_planner_would(tmp_path):
    """#23 item 14: `scenario check` said "valid" for a goal 3 m from a wall; `plan` refused."""
    path = tmp_path / "wall.toml"
    path.write_text(_edit("goal_m = [165.0, 40.0, 10.0]", "goal_m = [113.0, 40.0, 10.0]"))
    out = subprocess.run([str(MQS), "scenario", "check", str(path)],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1
    assert f"{path}: [planning]: goal [113.0, 40.0, 10.0] is 3.00 m from obstacles[3]" in out.stderr
    ok = subprocess.run([str(MQS), "scenario", "check", "/dev/stdin"], input=DEFAULT,
                        capture_output=True, text=True, timeout=60)  # fmt: skip
    assert ok.returncode == 0 and "A* path of 7 waypoints, 206.7 m" in ok.stdout, ok.stderr
