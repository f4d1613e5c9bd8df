"""Larger scenarios for scaling studies: `mqs scenario generate --agents N`.

The three leaders stand on an equilateral triangle; the followers fill a triangular lattice
inside it (spacing `spacing_m`, at least that far from the leaders and half of it from the
triangle's sides, so every α is positive), nearest the centroid first. The triangle grows
until the lattice holds N − 3 followers, and the default scenario's world (start, goal,
bounds, obstacles, grid resolution) is scaled in x and y by the same factor, so A* meets the
same turns with the wider formation. Everything else is the default scenario's.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np

from gcs.scenario import ScenarioError, default_scenario_text

MAX_AGENTS = 4096
#: the default scenario's leader triangle: circumradius (m) and vertex angles (deg)
BASE_RADIUS_M = 5.0
LEADER_ANGLES_DEG = (-150.0, -30.0, 90.0)


def lattice_formation(n_agents: int, spacing_m: float) -> tuple[np.ndarray, float]:
    """Reference positions (N, 2), leaders first, and the leaders' circumradius (m)."""
    if (
        isinstance(n_agents, bool)
        or not isinstance(n_agents, int)
        or not 4 <= n_agents <= MAX_AGENTS
    ):
        raise ScenarioError(f"--agents must be an integer in [4, {MAX_AGENTS}], got {n_agents!r}")
    if not (math.isfinite(spacing_m) and spacing_m > 0.0):
        raise ScenarioError(f"--spacing-m must be a finite number > 0, got {spacing_m!r}")
    n_followers = n_agents - 3
    angles = np.radians(LEADER_ANGLES_DEG)
    unit = np.column_stack([np.cos(angles), np.sin(angles)])
    radius = BASE_RADIUS_M
    while True:
        leaders = radius * unit
        pts = _inside_lattice(leaders, spacing_m)
        if len(pts) >= n_followers:
            order = np.lexsort((pts[:, 0], pts[:, 1], np.round(np.hypot(*pts.T), 9)))
            followers = pts[order[:n_followers]]
            return np.vstack([leaders, followers]), radius
        radius += 0.25 * spacing_m


def _inside_lattice(leaders: np.ndarray, spacing_m: float) -> np.ndarray:
    """Triangular-lattice points ≥ spacing/2 inside every side and ≥ spacing from leaders."""
    r = np.abs(leaders).max()
    n = int(math.ceil(2.0 * r / spacing_m)) + 2
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1))
    pts = np.column_stack(
        [(i + 0.5 * j).ravel() * spacing_m, (j * math.sqrt(3) / 2).ravel() * spacing_m]
    )
    keep = np.ones(len(pts), dtype=bool)
    for a in range(3):
        p, q = leaders[a], leaders[(a + 1) % 3]
        edge = q - p
        normal = np.array([-edge[1], edge[0]]) / np.hypot(*edge)  # inward (counter-clockwise)
        keep &= (pts - p) @ normal >= 0.5 * spacing_m
    for p in leaders:
        keep &= np.hypot(*(pts - p).T) >= spacing_m
    return pts[keep]


def _in_neighbours(ref_xy_m: np.ndarray, n_neighbours: int) -> dict[str, list[int]]:
    """Each follower measures its nearest agents among those nearer the triangle's sides.

    Plain proximity on a dense lattice lets inner followers measure only each other (their
    common position is then unobservable); taking followers from the outside in, each one
    picking among the leaders and the followers already taken, makes every chain of
    measurements end at a leader."""
    leaders = ref_xy_m[:3]
    depth = np.full(len(ref_xy_m), -np.inf)
    for a in range(3):
        p, q = leaders[a], leaders[(a + 1) % 3]
        edge = q - p
        normal = np.array([-edge[1], edge[0]]) / np.hypot(*edge)
        side = (ref_xy_m - p) @ normal
        depth = np.where(np.isinf(depth), side, np.minimum(depth, side))
    order = 3 + np.lexsort((np.arange(len(ref_xy_m) - 3), np.round(depth[3:], 9)))
    taken = [0, 1, 2]
    table: dict[str, list[int]] = {}
    for i in order:
        cand = np.asarray(taken)
        dist = np.hypot(*(ref_xy_m[cand] - ref_xy_m[i]).T)
        pick = cand[np.lexsort((cand, np.round(dist, 9)))[:n_neighbours]]
        table[str(i + 1)] = sorted(int(j) + 1 for j in pick)
        taken.append(int(i))
    return dict(sorted(table.items(), key=lambda kv: int(kv[0])))


def generate_scenario_text(n_agents: int, spacing_m: float = 2.0) -> str:
    """A complete scenario TOML for N agents (see the module docstring)."""
    data = tomllib.loads(default_scenario_text())
    touch_m = 2.0 * (data["safety"]["delta_m"] + data["safety"]["vehicle_radius_m"])
    if math.isfinite(spacing_m) and 0.0 < spacing_m <= touch_m:  # the spacing is d_min
        raise ScenarioError(
            f"--spacing-m {spacing_m:g} must exceed 2(δ + ε) = {touch_m:g} m (the default "
            "[safety]), or two vehicles could touch"
        )
    ref_xy_m, radius_m = lattice_formation(n_agents, spacing_m)
    scale = max(1.0, radius_m / BASE_RADIUS_M)
    plan = data["planning"]
    for key in ("start_m", "goal_m", "bounds_min_m", "bounds_max_m"):
        plan[key] = [plan[key][0] * scale, plan[key][1] * scale, plan[key][2]]
    plan["grid_resolution_m"] = plan["grid_resolution_m"] * scale
    for ob in data["obstacles"]:
        if ob["kind"] == "box":
            for key in ("min_m", "max_m"):
                ob[key] = [ob[key][0] * scale, ob[key][1] * scale, ob[key][2]]
        else:
            ob["center_xy_m"] = [c * scale for c in ob["center_xy_m"]]
            ob["radius_m"] = ob["radius_m"] * scale
    data["graph"] = {"in_neighbours": _in_neighbours(ref_xy_m, data["graph"]["n_neighbours"])}
    data["agents"] = [
        {"id": i + 1, "role": "leader" if i < 3 else "follower", "ref_xy_m": [float(x), float(y)]}
        for i, (x, y) in enumerate(np.round(ref_xy_m, 6))
    ]
    header = (
        f"# mqs generated scenario: {n_agents} quadcopters on a {spacing_m:g} m lattice inside a\n"
        f"# leader triangle of circumradius {radius_m:g} m; the default scenario's world scaled\n"
        f"# by {scale:g} in x and y. `mqs scenario show` prints the commented default.\n"
        "# Made by: mqs scenario generate --agents "
        f"{n_agents} --spacing-m {spacing_m:g}\n"
    )
    return header + _dump(data)


def _value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(f"{v:.12g}")) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _dump(data: dict) -> str:
    """TOML for the scenario's shape: scalars, tables of scalars, arrays of tables."""
    lines = [f"{k} = {_value(v)}" for k, v in data.items() if not isinstance(v, dict | list)]
    lines += [
        f"{k} = {_value(v)}"
        for k, v in data.items()
        if isinstance(v, list) and v and not isinstance(v[0], dict)
    ]
    for key, value in data.items():
        if isinstance(value, dict):
            lines += ["", f"[{key}]"]
            for sub, v in value.items():
                if isinstance(v, dict):
                    continue
                lines.append(f"{sub} = {_value(v)}")
            for sub, v in value.items():
                if isinstance(v, dict):
                    lines += ["", f"[{key}.{sub}]"] + [f"{k} = {_value(x)}" for k, x in v.items()]
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            for item in value:
                lines += ["", f"[[{key}]]"] + [f"{k} = {_value(x)}" for k, x in item.items()]
    return "\n".join(lines) + "\n"
