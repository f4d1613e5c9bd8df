"""The fusion center's real-time loop: steps on the wall clock × speed-up, lateness tolerated.

Step k's window opens when the clock reaches t_k. The fusion center collects the measurement
frames stamped t_k until every live row is in or GATHER_FRACTION of the step's wall time has
passed, filters with the rows that arrived (the others masked), and sends every vehicle its
setpoint and estimate of step k, with MQS_TICK(k). Vehicles free-run on their own clocks,
started by the fusion center's MQS_TICK(0). Every answer carries an MQS_TICK naming the step
the fusion center's clock is in; a vehicle behind it moves its clock to half a step into that
step (`RealTimeClock.follow`), so that its measurements reach the step's gather window, and it
flies each setpoint and estimate from the step it was computed for (carried forward by its
derivatives).

Frames are classified against the step being filtered (`StepInbox.route`): a frame for step k
is on time; for a later step, early (kept until that step: the fusion center itself is
behind); for a step already filtered, late: filtered at its own step if that step is still in
the fusion center's history (`late_applied`; the steps since are filtered again, see
`gcs.fusion.FusionCenter.put_late_rows`), else counted and dropped (`late`; also every late
frame with `[latency] compensate = false`); a row that is already in for its step, a
duplicate (applied once). When the loop falls
more than one step behind the clock it filters every step (the filter is cheap and must
predict through each) but sends setpoints only every SEND_EVERY_BEHIND steps until it has
caught up; the steps not sent are counted as `sends_skipped`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from mavwire.clock import RealTimeClock
from mavwire.inbox import decode_inbound

if TYPE_CHECKING:
    from gcs.sitl.fusion_process import FusionCenterProcess

GATHER_FRACTION = 0.6  # of a step's wall time spent waiting for that step's measurements
MAX_EARLY_STEPS = 1000  # a frame stamped further ahead than this is not kept
# Behind the clock, setpoints still go out every this many steps: vehicles carry them forward
# by their derivatives, and never go a watchdog period without one.
SEND_EVERY_BEHIND = 10
# A run that made less than this fraction of its speed-up did not keep its clock: its vehicles
# flew on late setpoints and estimates, so its safety figures say more about the machine
CLOCK_KEPT_FRACTION = 0.9
#: what a run does when its fusion center falls behind its clock by more than OVERRUN_STEPS
OVERRUN_POLICIES = ("slow", "stop")
#: default: a quarter of a sim second, what a vehicle carries a late answer forward at most
#: (`vehicle_sim.process.MAX_EXTRAPOLATION_S`); further behind, it would fly on stale data
OVERRUN_STEPS = 25
#: slowing down: the new speed-up is this fraction of what the machine made over the last
#: second, counting only the fusion center's busy time (not its waits for frames or the clock)
SLOW_MARGIN = 0.8
RATE_WINDOW_S = 1.0  # the speed made is measured over this much wall time
# a shorter measurement of the speed made says too little: the speed-up is halved instead
MIN_RATE_WINDOW_S = 0.2
MIN_SPEEDUP = 1e-3
#: speeding back up: on its clock for this long since the last change, idle this fraction of
#: that time (waiting for frames or the clock), with at most MAX_INCOMPLETE_TO_SPEED_UP of its
#: steps missing a frame, the clock goes SPEED_UP_FACTOR faster, up to the speed-up asked
SPEED_UP_AFTER_S = 3.0
IDLE_TO_SPEED_UP = 0.3
MAX_INCOMPLETE_TO_SPEED_UP = 0.2
SPEED_UP_FACTOR = 1.25
#: a speed-up it fell behind at is not tried again for a while: the ceiling is this fraction of
#: it, lifted by SPEED_UP_FACTOR every CEILING_LIFT_S on time (the machine's load may go)
CEILING_MARGIN = 0.9
#: after a change, answers carry the new speed-up for at least this many steps as well
ANNOUNCE_STEPS = 20
CEILING_LIFT_S = 10.0
# A vehicle heard within this much wall time counts as heard at every step: a process the
# machine held up for a moment is not lost, however high the speed-up (`[membership]`'s
# loss_timeout_steps of sim time count from there)
HEARD_GRACE_WALL_S = 0.2


class Overrun:
    """What the real-time loop does about falling behind its clock (`--on-overrun`).

    `check(k, clock)` once a step, before it; `note_step(idle_s, complete)` after its gather.
    Behind by more than `steps`: "stop" ends the run at step k (status 4); "slow" goes on from
    step k at SLOW_MARGIN of the speed the machine made over the last RATE_WINDOW_S, measured
    over the fusion center's busy time. The waits are left out because after a slow-down the
    vehicles wait at their steps and the fusion center with them, and a rate that counted
    those waits would slow it again and again. On time and idle for SPEED_UP_AFTER_S, "slow"
    tries SPEED_UP_FACTOR faster, up to the asked speed-up, so a run settles near what the
    machine makes. Every vehicle is told of each change (PARAM_SET SIM_SPEEDUP with the
    answers of the next second of wall time). Every event is recorded for the summary."""

    def __init__(self, policy: str, steps: int, dt_s: float) -> None:
        if policy not in OVERRUN_POLICIES:
            raise ValueError(f"on_overrun={policy!r}; valid: {OVERRUN_POLICIES}")
        self.policy, self.steps, self.dt_s = policy, int(steps), dt_s
        self.events: list[dict] = []
        self.stopped_at_step: int | None = None
        self.announce_until_s = -1.0
        self.announce_until_step = -1
        self.asked: float | None = None  # the run's own speed-up, seen at the first check
        self.idle_s = 0.0  # the fusion center's waits so far (wall s)
        self.incomplete = 0  # steps filtered without every live vehicle's frames
        self._window: list[tuple[int, float, float]] = []  # (step, wall s, idle_s then)
        self._since: tuple[int, float, float, int] = (0, 0.0, 0.0, 0)  # at the last change
        self._ceiling = (float("inf"), 0.0)  # (speed-up, since when)

    def note_step(self, idle_s: float, complete: bool) -> None:
        """Step filtered: it waited `idle_s` wall seconds (frames, clock); all frames in?"""
        self.idle_s += idle_s
        self.incomplete += not complete

    def check(self, k: int, clock: RealTimeClock) -> bool:
        """False: step k goes on; True: the run stops before it."""
        now = time.monotonic()
        if self.asked is None:
            self.asked = clock.speedup
            self._since = (k, now, self.idle_s, self.incomplete)
        self._window.append((k, now, self.idle_s))
        while now - self._window[0][1] > RATE_WINDOW_S and len(self._window) > 2:
            self._window.pop(0)
        behind = clock.current_step() - k
        if behind <= self.steps:
            if self.policy == "slow":
                self._maybe_faster(k, now, clock, behind)
            return False
        event = {"step": k, "t_s": k * self.dt_s, "behind_steps": behind, "action": self.policy}
        self.events.append(event)
        if self.policy == "stop":
            self.stopped_at_step = k
            return True
        k0, t0, idle0 = self._window[0]
        busy_s = (now - t0) - (self.idle_s - idle0)
        if now - t0 >= MIN_RATE_WINDOW_S and k > k0 and busy_s > 0:
            new = SLOW_MARGIN * (k - k0) * self.dt_s / busy_s
        else:
            new = clock.speedup / 2
        new = max(MIN_SPEEDUP, min(clock.speedup / 2**0.5, new))  # always a real slow-down
        self._ceiling = (CEILING_MARGIN * clock.speedup, now)  # it could not keep this one
        clock.set_speedup(new, at_step=k)
        event["speedup"] = new
        self._changed(k, now)
        return False

    def _maybe_faster(self, k: int, now: float, clock: RealTimeClock, behind: int) -> None:
        k0, t0, idle0, incomplete0 = self._since
        if now - t0 < SPEED_UP_AFTER_S or k <= k0:
            return
        ceiling, since = self._ceiling
        if math.isfinite(ceiling):  # lifted with time on the clock, never past the asked
            lifts = min((now - since) // CEILING_LIFT_S, 100.0)
            ceiling *= SPEED_UP_FACTOR**lifts
        top = min(self.asked, ceiling)
        idle = (self.idle_s - idle0) / (now - t0)
        incomplete = (self.incomplete - incomplete0) / (k - k0)
        if clock.speedup * 1.0001 >= top or idle < IDLE_TO_SPEED_UP:
            return
        if incomplete > MAX_INCOMPLETE_TO_SPEED_UP:
            return
        new = min(top, clock.speedup * SPEED_UP_FACTOR)
        clock.set_speedup(new)  # from where it is: nobody waits
        event = {"step": k, "t_s": k * self.dt_s, "behind_steps": behind, "action": "faster"}
        self.events.append(event | {"speedup": new})
        self._changed(k, now)

    def _changed(self, k: int, now: float) -> None:
        self.announce_until_s = now + RATE_WINDOW_S
        self.announce_until_step = k + ANNOUNCE_STEPS
        self._window = [(k, now, self.idle_s)]
        self._since = (k, now, self.idle_s, self.incomplete)

    def announcing(self, k: int) -> bool:
        """Whether step k's answers carry the clock's speed-up: for a second of wall time
        after a change and for ANNOUNCE_STEPS steps, whichever is longer (a starved fusion
        center may send only a step or two in that second, and a UDP datagram can be lost)."""
        return time.monotonic() < self.announce_until_s or k < self.announce_until_step

    def report(self, clock: RealTimeClock | None) -> dict:
        return {
            "policy": self.policy,
            "threshold_steps": self.steps,
            "events": self.events,
            "stopped_at_step": self.stopped_at_step,
            "final_speedup": None if clock is None else clock.speedup,
        }


def clock_report(speedup: float, sim_s: float, wall_s: float) -> dict:
    """What a real-time run made of its clock: asked speed-up, achieved, whether it was kept."""
    achieved = sim_s / wall_s if wall_s > 0 else 0.0
    return {
        "speedup": speedup,
        "achieved_speedup": achieved,
        "kept": achieved >= CLOCK_KEPT_FRACTION * speedup,
    }


def uplink_age(links: dict) -> dict | None:
    """Over every vehicle: how old (sim ms) measurements were when the fusion center got them,
    mean and max; None if none was timed (`LinkState.age_*`)."""
    n = sum(ls.age_count for ls in links.values())
    if not n:
        return None
    return {
        "mean": sum(ls.age_sum_us for ls in links.values()) / n / 1e3,
        "max": max(ls.age_max_us for ls in links.values() if ls.age_count) / 1e3,
        "measurements": n,
    }


class StepInbox:
    """Measurement arrays per step not yet filtered: step → (y, mask) of the filter's layout."""

    def __init__(self, fc: FusionCenterProcess) -> None:
        self.fc = fc
        self.pending: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def arrays(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        got = self.pending.get(step)
        if got is None:
            got = self.pending[step] = self.fc.fusion.empty_measurements()
        return got

    def done(self, step: int) -> None:
        """Step filtered: forget it and anything older."""
        for s in [s for s in self.pending if s <= step]:
            del self.pending[s]

    def route(self, frames, k: int) -> None:
        """Put the measurements among ``frames`` into their step's arrays; ``k`` is the step
        being filtered now. Counts land in each vehicle's LinkState."""
        fc = self.fc
        fc.note_heard(frames)
        clock = fc.rt_clock  # None outside a run (a test's inbox): nothing is timed
        now_us = None if clock is None else clock.sim_time_us()
        for inbound, obj in decode_inbound(frames).items:
            ls = fc.links.get(inbound.sysid)
            if ls is None:
                continue
            placed = fc.measurement_rows(obj)
            if placed is None:
                continue
            rows, values = placed
            if obj.orders != fc.sc.measured_orders:
                ls.wrong_orders += 1
                continue
            # how old it is on arrival, by the fusion center's clock: the link's latency as
            # the filter sees it (`[latency]` of a calibration, `mqs plan --latency-ms`)
            if now_us is not None:
                age_us = now_us - obj.t_us
                ls.age_count += 1
                ls.age_sum_us += age_us
                ls.age_max_us = age_us if ls.age_max_us is None else max(ls.age_max_us, age_us)
            s, off = divmod(obj.t_us, fc.dt_us)
            if off:
                ls.late += 1
                continue
            if s < k:  # filtered at its own step if still in the history, else lost
                done = fc.fusion.put_late_rows(s, rows, values)
                if done == "applied":
                    ls.late_applied += 1
                elif done == "duplicate":
                    ls.duplicate += 1
                else:
                    ls.late += 1
                continue
            if s >= min(k + MAX_EARLY_STEPS, fc.n_steps):
                continue
            y, mask = self.arrays(s)
            if mask[rows].all():
                ls.duplicate += 1
                continue
            y[:, :, rows] = values
            mask[rows] = True
            if s == k:
                ls.on_time += 1
            else:
                ls.early += 1


def run_realtime(
    fc: FusionCenterProcess, progress: Callable[[int, int], None] | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Fly the mission on the wall clock × ``fc.speedup``; (estimates, setpoints, wall s)."""
    n, n_steps = fc.n, fc.n_steps
    est = np.zeros((n_steps, 3, 4, n))
    sps = np.zeros((n_steps, n, 5, 3))
    fc.wait_for_vehicles()
    fc.warm_up_answers()
    wall0 = time.perf_counter()
    for i in fc.links:
        fc._send_tick(i, 0, [])  # the start signal: every vehicle's clock starts on it
    clock = RealTimeClock(fc.dt_us, fc.speedup)
    fc.rt_clock = clock
    overrun = fc.overrun
    silent_after_s = fc.step_timeout_s
    inbox = StepInbox(fc)
    last_sent = -SEND_EVERY_BEHIND
    # who was heard at each step (a frame since the last, or within HEARD_GRACE_WALL_S): a
    # vehicle silent for the scenario's loss_timeout_steps of sim time beyond that is lost,
    # one heard again is taken back
    frames_seen = np.zeros(n, dtype=np.int64)
    t_prev = time.perf_counter()
    for k in range(n_steps):
        fc.current_step = k  # the sim time of log records
        if overrun.check(k, clock):
            fc.steps_run = k
            break
        y, mask = inbox.arrays(k)
        step_wall_s = fc.sc.dt_s / clock.speedup
        close_s = clock.wall_until_step_s(k) + GATHER_FRACTION * step_wall_s
        close_at = time.monotonic() + close_s
        rows_of = fc.fusion.rows
        live = np.zeros_like(mask)
        for i, ls in fc.links.items():
            if ls.lost_at_step is None and fc.fusion.alive[i - 1]:
                live[rows_of[i - 1]] = True
        inbox.route(fc.link.receive(), k)
        idle_s = 0.0
        # with nobody to wait for (every vehicle lost) it still keeps its clock
        while not (live.any() and mask[live].all()):
            left = close_at - time.monotonic()
            if left <= 0:
                break
            t_wait = time.monotonic()
            ready = fc.link.wait(left)
            idle_s += time.monotonic() - t_wait
            if ready:
                inbox.route(fc.link.receive(), k)
        overrun.note_step(idle_s, bool(mask[live].all()))
        if fc.any_diverged:
            # a vehicle reported that its state left the wire's range (at its own step): the
            # run ends there, as lockstep ends it
            fc.steps_run = min(k, *fc.diverged.values())
            break
        now = time.monotonic()
        frames_now = np.array([ls.frames for ls in fc.links.values()], dtype=np.int64)
        recent = [now - ls.last_heard_wall_s < HEARD_GRACE_WALL_S for ls in fc.links.values()]
        heard = (frames_now > frames_seen) | np.array(recent)
        frames_seen = frames_now
        out = fc.fusion.step(k, y, mask, heard=heard)
        if fc.fusion.graph is not fc._graph:  # re-selected: rows and edges are new
            fc.regraphed()
            inbox.pending.clear()  # early frames in the old rows' layout: lost with them
        if fc.stop_if_escaped(k, out, lockstep=False):
            break
        inbox.done(k)
        est[k] = out.estimate
        sps[k] = out.ref
        if fc.step_observer is not None:
            fc.step_observer(k, out)  # the run log's estimate, the evaluation feed
        now = time.monotonic()
        for i, ls in fc.links.items():
            if not mask[rows_of[i - 1]].all():
                ls.steps_incomplete += 1
            if ls.lost_at_step is None and now - ls.last_heard_wall_s > silent_after_s:
                ls.go_silent(k)
            elif ls.lost_at_step is not None and now - ls.last_heard_wall_s <= silent_after_s:
                ls.back(k)  # heard again: a real-time link recovers
        now_step = clock.current_step()
        if now_step <= k + 1 or k - last_sent >= SEND_EVERY_BEHIND or k == n_steps - 1:
            speedup = clock.speedup if overrun.announcing(k) else None
            fc.send_step(k, out, tick=False, clock_step=clock.current_step(), speedup=speedup)
            last_sent = k
        else:
            fc.sends_skipped += 1
        fc._drain_truth(max_datagrams=n)
        fc.step_wall_s[k] = time.perf_counter() - t_prev
        t_prev = time.perf_counter()
        if progress is not None and (k % 500 == 0 or k == n_steps - 1):
            progress(k + 1, n_steps)
    return est, sps, time.perf_counter() - wall0


def fill_gaps(a: np.ndarray) -> tuple[np.ndarray, int]:
    """Rows (axis 0 = step, axis 1 = vehicle) that are NaN take the previous step's value, for
    the evaluation of a real-time run, where UDP may lose an evaluation frame; returns the
    filled copy and how many (step, vehicle) rows were filled. Rows before a vehicle's first
    frame stay NaN."""
    out = a.copy()
    gaps = np.isnan(out).reshape(out.shape[0], out.shape[1], -1).any(axis=2)
    filled = 0
    for k in range(1, out.shape[0]):
        row = gaps[k] & ~np.isnan(out[k - 1]).reshape(out.shape[1], -1).any(axis=1)
        if row.any():
            out[k, row] = out[k - 1, row]
            filled += int(row.sum())
    return out, filled
