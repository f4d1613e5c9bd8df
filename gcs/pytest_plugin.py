"""The `mqs_swarm` pytest fixture, for loopback integration tests of code built on mqs
(registered through the ``pytest11`` entry point, so installing mqs is enough):

    def test_my_station_sees_the_swarm(mqs_swarm):
        swarm = mqs_swarm(engine="sitl")            # `gcs.swarm.Swarm` keywords
        flight = swarm.fly(20.0, during=my_station)
        assert flight.result.steps_run == flight.result.n_steps

Each swarm the factory makes is closed when the test ends, pass or fail; its processes end
with each flight (`gcs.sitl.launcher`), so none outlives the test.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from gcs.swarm import Swarm


@pytest.fixture
def mqs_swarm() -> Iterator[Callable[..., Swarm]]:
    """A factory of `Swarm` objects (same arguments), each closed after the test."""
    made: list[Swarm] = []

    def make(*args, **kwargs) -> Swarm:
        from gcs.swarm import Swarm  # here, not at import: pytest loads plugins at its start

        swarm = Swarm(*args, **kwargs)
        made.append(swarm)
        return swarm

    yield make
    for swarm in made:
        swarm.close()
