"""Multi-process SITL: the fusion-center process, the launcher, their CLI."""

from __future__ import annotations

from typing import TYPE_CHECKING

from gcs.errors import MqsError

if TYPE_CHECKING:
    from gcs.scenario import Scenario


def refuse_latency(scenario: Scenario) -> None:
    """The SITL does not inject `[latency]` yet: refuse it rather than fly without it."""
    if scenario.latency.active:
        raise MqsError(
            f"{scenario.source}: [latency] ({scenario.latency.describe()}) is modelled by the "
            "in-process engine only so far (mqs run --engine fast, mqs plan); the SITL's "
            "links add the latency they really have: drop [latency] to fly the SITL"
        )
