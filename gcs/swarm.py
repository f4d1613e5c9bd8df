"""A Python API for flying a swarm from a script or a test, either engine:

    from gcs.swarm import Swarm

    with Swarm(engine="sitl") as swarm:          # the embedded default scenario
        flight = swarm.fly(50.0)                 # 1 + 8 processes on loopback, lockstep
    assert flight.result.feasible

``engine="fast"`` flies the same models in this process (`gcs.engine.run_mission`), with the
same numbers in lockstep. A SITL flight can be driven from a test while it flies:
``swarm.fly(T, during=fn)`` calls ``fn(swarm)`` in a thread once every process is started,
where ``swarm.fusion_center`` is the swarm port's address, ``swarm.flying`` is set until the
flight ends, and ``swarm.link(sysid)`` is a signed link on loopback to send frames from
(injection, hostile traffic; the fusion center hears only the run's own system ids).
Everything the swarm started, processes, links and temporary files, is gone when the
``with`` block ends, whatever happens in it. docs/api.md has a worked test.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import numpy as np

from gcs.engine import RunResult, run_mission
from gcs.errors import MqsError
from gcs.planning.plan import plan_for_time, plan_path
from gcs.scenario import Scenario, load_scenario
from gcs.sitl.launcher import launch_sitl
from mavwire.endpoint import Address, UdpEndpoint
from mavwire.link import Link
from mavwire.signing import SigningKey

ENGINES = ("sitl", "fast")


@dataclass(frozen=True)
class Flight:
    """What one :meth:`Swarm.fly` gave, the same type for both engines: the run's result,
    each step's true and estimated positions (K, N, 3) m ENU, and for the SITL the fusion
    center's whole summary (links, faults, clock: docs/cli.md; None in-process) and the agent
    ids it lost (silent on their link, or declared lost; `result.changes` says what each loss
    and rejoin re-selected, for both engines)."""

    engine: str
    result: RunResult
    pos_true_m: np.ndarray
    pos_est_m: np.ndarray
    summary: dict | None = None
    lost: list[int] = field(default_factory=list)


DURING_GRACE_S = 30.0  # how long fly waits for a during= function once the flight has ended


class Swarm:
    """A scenario ready to fly (see the module's docstring).

    scenario: a `Scenario`, a scenario file's path, or None for the embedded default.
    engine: "sitl" (one process per vehicle and a fusion center, over signed MAVLink on
      loopback) or "fast" (the in-process engine).
    key: the SITL's signing key; None flies unsigned; default: a fresh key per swarm.
    Other keywords go to `gcs.sitl.launcher.launch_sitl` (clock, speedup, log_path,
    link_faults, keep_going, loss_timeout_s, timeout_s, ...).
    """

    def __init__(
        self,
        scenario: Scenario | str | Path | None = None,
        *,
        engine: str = "sitl",
        key: SigningKey | None | str = "generate",
        host: str = "127.0.0.1",
        **sitl_options,
    ) -> None:
        if engine not in ENGINES:
            raise MqsError(f"engine={engine!r}; valid: {', '.join(ENGINES)}")
        if engine == "fast" and sitl_options:
            raise MqsError(
                f"{', '.join(sorted(sitl_options))}: options of the SITL engine, not of "
                "engine='fast'"
            )
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.engine = engine
        self.key = SigningKey.generate() if key == "generate" else key
        self.host = host
        self.sitl_options = sitl_options
        self.fusion_center: Address | None = None
        #: set while a SITL flight's processes run (a ``during`` loop can run until it clears)
        self.flying = threading.Event()
        self._links: list[Link] = []
        self._closed = False

    def fly(
        self, total_time_s: float | None = None, *, during: Callable[[Swarm], None] | None = None
    ) -> Flight:
        """Plan the leaders' path and fly it for T = ``total_time_s`` (default: the
        scenario's own, else its T* search's) and return the `Flight`. ``during(swarm)``
        runs in a thread while a SITL flies (it is an error with the in-process engine); an
        exception it raises is raised here, after the flight."""
        if self._closed:
            raise MqsError("this Swarm is closed: fly inside its with block")
        sc = self.scenario
        path = plan_path(sc)
        if total_time_s is None:
            from gcs.mission import plan_mission

            total_time_s = plan_mission(sc, None).total_time_s
            if total_time_s is None:
                raise MqsError(f"{sc.source}: no feasible total time; give total_time_s")
        traj = plan_for_time(path, sc, total_time_s).trajectory
        if self.engine == "fast":
            if during is not None:
                raise MqsError("during= needs engine='sitl': the in-process engine has no wire")
            run = run_mission(sc, traj)
            s = run.series
            return Flight("fast", run, s.pos_true_m, s.pos_est_m)
        return self._fly_sitl(total_time_s, during)

    def _fly_sitl(self, total_time_s: float, during: Callable[[Swarm], None] | None) -> Flight:
        errors: list[BaseException] = []
        threads: list[threading.Thread] = []

        def started(addresses: dict[str, Address]) -> None:
            self.fusion_center = addresses["fusion_center"]
            self.flying.set()
            if during is not None:

                def body() -> None:
                    try:
                        during(self)
                    except BaseException as exc:  # raised in fly, after the flight
                        errors.append(exc)

                threads.append(threading.Thread(target=body, name="mqs-swarm-during", daemon=True))
                threads[-1].start()

        try:
            out = launch_sitl(
                self.scenario, total_time_s, key=self.key, host=self.host, on_started=started,
                **self.sitl_options,
            )  # fmt: skip
        finally:
            self.flying.clear()
            for t in threads:
                t.join(timeout=DURING_GRACE_S)
                if t.is_alive():  # it ignored `flying`: say so rather than hang the caller
                    errors.append(
                        MqsError(
                            f"the during= function was still running {DURING_GRACE_S:g} s "
                            "after the flight ended; end it when swarm.flying clears"
                        )
                    )
            self.fusion_center = None
        if errors:
            raise errors[0]
        run = out.summary["run"]
        k = run["steps_run"]  # the arrays hold every planned step: keep those flown, as in-process
        # estimates are (K, axis, order, N): positions (order 0) as (K, N, 3)
        pos_est_m = out.estimates[:k, :, 0, :].transpose(0, 2, 1)
        return Flight(
            "sitl", RunResult.from_dict(run), out.truth[:k, :, 0, :], pos_est_m, out.summary,
            list(run.get("lost", [])),
        )  # fmt: skip

    def link(self, sysid: int, compid: int = 1, *, link_id: int = 0) -> Link:
        """A MAVLink link on loopback as (``sysid``, ``compid``), signed with the swarm's
        key, to send frames from (`Link.send`, `Link.endpoint.send` for raw bytes); closed
        with the swarm."""
        link = Link(UdpEndpoint(self.host, 0), sysid, compid, self.key, link_id=link_id)
        self._links.append(link)
        return link

    def close(self) -> None:
        """Close every link :meth:`link` made (a flight's processes end with the flight)."""
        self._closed = True
        for link in self._links:
            link.close()
        self._links.clear()

    def __enter__(self) -> Swarm:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
