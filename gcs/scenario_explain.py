"""`mqs scenario check FILE --explain`: every value a scenario resolves to, table by table,
each marked where the file left it out and its default was taken (docs/scenario.md lists the
defaults), and the in-neighbours the graph rule chose."""

from __future__ import annotations

import tomllib
from dataclasses import fields
from typing import Any

from gcs.scenario import Scenario


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if hasattr(v, "tolist"):
        return _value(v.tolist())
    return str(v)


def _init_fields(obj: Any) -> list[tuple[str, Any]]:
    return [(f.name, getattr(obj, f.name)) for f in fields(obj) if f.init]


def _latency_fields(sc: Scenario) -> list[tuple[str, Any]]:
    """`[latency]`, the default history as the ms it resolves to."""
    fields_ = dict(_init_fields(sc.latency))
    fields_["history_ms"] = sc.latency.history_steps(sc.dt_s) * sc.dt_s * 1e3
    return list(fields_.items())


def _tables(sc: Scenario) -> list[tuple[str, list[tuple[str, Any]]]]:
    """(table, [(key, value)]) as the file names them ("" is the top level)."""
    top = [("seed", sc.seed), ("dt_s", sc.dt_s)]
    if sc.total_time_s is not None:
        top.append(("total_time_s", sc.total_time_s))
    control = _init_fields(sc.gains) + _init_fields(sc.yaw_gains)
    control.append(("snap_feedforward", sc.snap_feedforward))
    sensing = [
        ("measured_orders", list(sc.measured_orders)),
        ("measurement_sigma", sc.noise.measurement_sigma),
        ("disturbance_accel_sigma_m_s2", sc.noise.disturbance_accel_sigma_m_s2),
    ]
    p = sc.planning
    planning = [
        ("start_m", p.start_m),
        ("goal_m", p.goal_m),
        ("bounds_min_m", p.bounds_min_m),
        ("bounds_max_m", p.bounds_max_m),
        ("grid_resolution_m", p.grid_resolution_m),
        ("deformation", p.deformation),
    ]
    return [
        ("", top),
        ("quad", _init_fields(sc.quad)),
        ("control", control),
        ("sensing", sensing),
        ("filter", _init_fields(sc.filter)),
        ("safety", _init_fields(sc.safety)),
        ("planning", planning),
        ("tstar", _init_fields(sc.tstar)),
        ("latency", _latency_fields(sc)),
        ("membership", _init_fields(sc.membership)),
    ]


def explain(sc: Scenario) -> str:
    """The lines `--explain` prints for the parsed scenario ``sc`` (its text says which keys
    the file gave)."""
    given = tomllib.loads(sc.text)
    lines = []
    for table, items in _tables(sc):
        in_file = given if not table else given.get(table, {})
        lines.append(f"[{table}]" if table else "# top level")
        width = max(len(k) for k, _ in items)
        for key, v in items:
            mark = "" if key in in_file else "  # default"
            lines.append(f"{key:<{width}} = {_value(v)}{mark}")
        lines.append("")
    graph = given.get("graph", {})
    rule = "the file's table" if isinstance(graph.get("in_neighbours"), dict) else "proximity"
    lines.append(f"# in-neighbours ({rule}): follower = [the agents it measures]")
    for i, nb in enumerate(sc.graph.in_neighbours):
        if nb:
            lines.append(f"{i + 1} = {_value([j + 1 for j in nb])}")
    faults = "on" if sc.sitl.link_faults.active else "none"
    lines.append(f"# {len(sc.obstacles)} obstacles; SITL link faults: {faults}")
    planned = "; ".join(f.describe() for f in sc.faults) or "none"
    lines.append(f"# planned faults ([[faults]]): {planned}")
    return "\n".join(lines)
