"""Multi-process SITL: the fusion-center process, the launcher, their CLI."""

from __future__ import annotations

from typing import TYPE_CHECKING

from gcs.errors import MqsError

if TYPE_CHECKING:
    from gcs.scenario import Scenario


def refuse_for_clock(scenario: Scenario, clock: str = "lockstep") -> None:
    """What a real-time run does not fly. `[latency]` is a model of whole-step delays: the
    lockstep SITL and the in-process engine fly it; a real-time run's links delay datagrams
    for real (`--link-faults`). `[[faults]]` happen at a step, which a free-running vehicle
    does not share with the fusion center; in real time, kill or stop a process yourself."""
    if scenario.faults and clock == "realtime":
        raise MqsError(
            f"{scenario.source}: [[faults]] ({scenario.faults[0].describe()}, …) happen at a "
            "step, for --clock lockstep and the in-process engine; in real time, SIGKILL or "
            "SIGSTOP a vehicle process yourself (the fusion center loses and takes it back)"
        )
    if scenario.latency.active and clock == "realtime":
        lat = scenario.latency
        raise MqsError(
            f"{scenario.source}: [latency] ({lat.describe()}) models the links in whole steps, "
            "for --clock lockstep and the in-process engine; in real time, delay the links "
            f"themselves: --link-faults latency={max(lat.one_way_ms - lat.jitter_ms, 0) / 1e3:g},"
            f"jitter={2 * lat.jitter_ms / 1e3:g}"
        )
