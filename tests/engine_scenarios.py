"""Small scenarios for engine tests, derived from the embedded default by editing its text."""

from __future__ import annotations

import re

from gcs.scenario import Scenario, default_scenario_text, parse_scenario


def edited_default(
    *,
    goal_m: tuple[float, float, float] = (30.0, 0.0, 10.0),
    obstacles: bool = False,
    extra: dict[str, str] | None = None,
    settle_s: float | None = 0.0,
) -> str:
    """The default scenario's text with a short straight path and (by default) no obstacles.

    `extra` maps a `key = ...` line prefix to its replacement value, e.g.
    {"measurement_sigma": "0.0"} replaces every `measurement_sigma = ...` line. `settle_s`:
    the tail after T (`[safety] settle_s`); 0 by default, so a test's step counts are T's
    alone; None keeps the scenario's own default (tests of the tail).
    """
    text = default_scenario_text()
    if settle_s is not None:
        text, n = re.subn(
            r"(?m)^vehicle_radius_m = (.*)$",
            rf"vehicle_radius_m = \1\nsettle_s = {settle_s!r}",
            text,
        )
        assert n == 1, "no vehicle_radius_m line in [safety] of the default scenario"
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
