"""Clocks of a run: lockstep (step index -> exact integer µs) and real time (wall x speed-up).

Both are pure over their inputs: the real-time clock takes an injectable ``time_fn`` (seconds,
monotonic) so tests drive it by hand. :class:`StepAccounting` counts what real-time mode
tolerates: frames that arrive late (for a step already past) and steps that never arrived.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from mavwire.domain import Tick
from mavwire.errors import ClockError


@dataclass(frozen=True)
class LockstepClock:
    """Step k starts at ``t0_us + k * dt_us`` (integer µs, so no drift ever accumulates)."""

    dt_us: int
    t0_us: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.dt_us, int) or not 0 < self.dt_us < 2**32:
            raise ClockError(f"LockstepClock.dt_us={self.dt_us!r} must be an integer in [1, 2**32)")
        if not isinstance(self.t0_us, int) or self.t0_us < 0:
            raise ClockError(f"LockstepClock.t0_us={self.t0_us!r} must be an integer >= 0")

    @classmethod
    def from_dt_s(cls, dt_s: float) -> LockstepClock:
        """From a step in seconds, which must be a whole number of microseconds."""
        dt_us = round(dt_s * 1e6)
        if dt_us <= 0 or abs(dt_us - dt_s * 1e6) > 1e-6 * max(1.0, dt_s * 1e6):
            raise ClockError(f"dt_s={dt_s} is not a positive whole number of microseconds")
        return cls(int(dt_us))

    @property
    def dt_s(self) -> float:
        return self.dt_us * 1e-6

    def time_us(self, step: int) -> int:
        """Start time of ``step`` (>= 0), µs."""
        if step < 0:
            raise ClockError(f"step={step} must be >= 0")
        return self.t0_us + step * self.dt_us

    def step_at(self, t_us: int) -> int:
        """The step that starts exactly at ``t_us``; ClockError if ``t_us`` is off the grid."""
        k, rem = divmod(t_us - self.t0_us, self.dt_us)
        if rem or k < 0:
            raise ClockError(
                f"t_us={t_us} is not a step start (t0_us={self.t0_us}, dt_us={self.dt_us})"
            )
        return k

    def tick(self, step: int, target_id: int = 0) -> Tick:
        """The MQS_TICK content that starts ``step``."""
        return Tick(step, self.time_us(step), self.dt_us, target_id)


class RealTimeClock:
    """Simulation time = (time_fn() - start) x ``speedup``, on the ``dt_us`` step grid."""

    def __init__(
        self,
        dt_us: int,
        speedup: float = 1.0,
        time_fn: Callable[[], float] = time.monotonic,
    ) -> None:
        if not speedup > 0.0 or speedup == float("inf"):
            raise ClockError(f"RealTimeClock speedup={speedup} must be a finite number > 0")
        self.grid = LockstepClock(dt_us)
        self.speedup = float(speedup)
        self._time_fn = time_fn
        self._start_s = time_fn()

    def sim_time_us(self) -> int:
        """Simulation time now, µs (floored)."""
        return int((self._time_fn() - self._start_s) * self.speedup * 1e6)

    def current_step(self) -> int:
        """Index of the step the simulation is in now."""
        return self.sim_time_us() // self.grid.dt_us

    def follow(self, peer_step: int) -> int:
        """A peer's clock was in ``peer_step`` when it said so: move this clock forward, if
        it is behind, to half a step past that step's start; returns the µs moved (0 if none).

        Half a step, not the start: the peer was somewhere in the step, and a clock kept only
        at its start could lag it by up to a whole step for ever (a vehicle whose every
        measurement then reaches the fusion center after the step closed). Never moved back:
        a clock ahead by up to half a step only makes its frames early."""
        target_us = self.grid.time_us(peer_step) + self.grid.dt_us // 2
        ahead_us = target_us - self.sim_time_us()
        if ahead_us <= 0:
            return 0
        self._start_s -= ahead_us * 1e-6 / self.speedup
        return ahead_us

    def set_speedup(self, speedup: float, at_step: int | None = None) -> None:
        """Run at ``speedup`` from now on. Sim time goes on from where it is, or, with
        ``at_step``, from halfway into that step (forward or back: a clock set back waits
        there, it never runs a step twice; the fusion center slowing down sets it back to the
        step it is filtering, and its vehicles to the step its answer names)."""
        if not speedup > 0.0 or speedup == float("inf"):
            raise ClockError(f"RealTimeClock speedup={speedup} must be a finite number > 0")
        now_us = (
            self.sim_time_us()
            if at_step is None
            else self.grid.time_us(at_step) + self.grid.dt_us // 2
        )
        self.speedup = float(speedup)
        self._start_s = self._time_fn() - now_us * 1e-6 / self.speedup

    def wall_until_step_s(self, step: int) -> float:
        """Wall seconds from now until ``step`` starts (<= 0 if it already has)."""
        wall_at = self._start_s + self.grid.time_us(step) * 1e-6 / self.speedup
        return wall_at - self._time_fn()


@dataclass
class StepAccounting:
    """Per-source bookkeeping of step-stamped frames in real-time mode.

    ``observe`` returns "on_time", "late" (the step is already past the newest one seen from
    that source, so it is dropped), or "duplicate"; a jump forward by more than one step counts
    the skipped steps as lost (a skipped step's frame that shows up later is also late).
    """

    newest: dict[int, int] = field(default_factory=dict)
    on_time: int = 0
    late: int = 0
    lost: int = 0
    duplicate: int = 0

    def observe(self, source: int, step: int) -> str:
        last = self.newest.get(source)
        if last is None or step > last:
            if last is not None:
                self.lost += step - last - 1
            self.newest[source] = step
            self.on_time += 1
            return "on_time"
        if step == last:
            self.duplicate += 1
            return "duplicate"
        self.late += 1
        return "late"
