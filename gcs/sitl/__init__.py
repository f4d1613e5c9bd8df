"""Multi-process SITL: the fusion-center process, the launcher, their CLI."""

from __future__ import annotations

from typing import TYPE_CHECKING

from gcs.errors import MqsError

if TYPE_CHECKING:
    from gcs.scenario import Scenario


def refuse_latency(scenario: Scenario, clock: str = "lockstep") -> None:
    """`[latency]` is a model of whole-step delays: the lockstep SITL and the in-process
    engine fly it; a real-time run's links delay datagrams for real (`--link-faults`)."""
    if scenario.latency.active and clock == "realtime":
        lat = scenario.latency
        raise MqsError(
            f"{scenario.source}: [latency] ({lat.describe()}) models the links in whole steps, "
            "for --clock lockstep and the in-process engine; in real time, delay the links "
            f"themselves: --link-faults latency={max(lat.one_way_ms - lat.jitter_ms, 0) / 1e3:g},"
            f"jitter={2 * lat.jitter_ms / 1e3:g}"
        )
