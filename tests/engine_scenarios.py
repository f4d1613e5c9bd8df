"""Small scenarios for engine tests, derived from the embedded default by editing its text."""

from __future__ import annotations

import re

from gcs.scenario import Scenario, default_scenario_text, parse_scenario


def edited_default(
    *,
    goal_m: tuple[float, float, float] = (30.0, 0.0, 10.0),
    obstacles: bool = False,
    extra: dict[str, str] | None = None,
) -> str:
    """The default scenario's text with a short straight path and (by default) no obstacles.

    `extra` maps a `key = ...` line prefix to its replacement value, e.g.
    {"measurement_sigma": "0.0"} replaces every `measurement_sigma = ...` line.
    """
    text = default_scenario_text()
    if not obstacles:
        start = text.index("[[obstacles]]")
        end = text.index("[tstar]")
        text = text[:start] + text[end:]
    text = re.sub(r"(?m)^goal_m = .*$", f"goal_m = [{goal_m[0]}, {goal_m[1]}, {goal_m[2]}]", text)
    for key, value in (extra or {}).items():
        text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value}", text)
        assert n, f"no line {key} = … in the default scenario"
    return text


def short_scenario(**kwargs) -> Scenario:
    return parse_scenario(edited_default(**kwargs), "<test scenario>")
