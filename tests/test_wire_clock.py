"""Lockstep and real-time clocks, and real-time frame accounting."""

import pytest

from mavwire.clock import LockstepClock, RealTimeClock, StepAccounting
from mavwire.errors import ClockError


def test_lockstep_time_is_exact_integer_microseconds() -> None:
    clock = LockstepClock.from_dt_s(0.01)
    assert clock.dt_us == 10_000
    # a float accumulation of 0.01 drifts; the integer grid never does
    assert clock.time_us(64_000) == 640_000_000
    assert all(clock.step_at(clock.time_us(k)) == k for k in range(0, 10**6, 9973))
    tick = clock.tick(7, target_id=3)
    assert (tick.step, tick.t_us, tick.dt_us, tick.target_id) == (7, 70_000, 10_000, 3)
    offset = LockstepClock(dt_us=2_500, t0_us=1_000)
    assert offset.time_us(4) == 11_000 and offset.step_at(11_000) == 4


def test_lockstep_rejects_bad_inputs_by_name() -> None:
    with pytest.raises(ClockError, match="whole number of microseconds"):
        LockstepClock.from_dt_s(1e-7)
    with pytest.raises(ClockError, match="dt_us"):
        LockstepClock(0)
    with pytest.raises(ClockError, match="not a step start"):
        LockstepClock(10_000).step_at(15_000)
    with pytest.raises(ClockError, match="step=-1"):
        LockstepClock(10_000).time_us(-1)


def test_real_time_clock_follows_the_injected_time_times_speedup() -> None:
    now = [100.0]
    clock = RealTimeClock(dt_us=10_000, speedup=4.0, time_fn=lambda: now[0])
    assert clock.sim_time_us() == 0 and clock.current_step() == 0
    now[0] = 100.25  # 0.25 s wall at 4x = 1 s simulated = step 100
    assert clock.sim_time_us() == 1_000_000 and clock.current_step() == 100
    assert clock.wall_until_step_s(104) == pytest.approx(0.01)
    assert clock.wall_until_step_s(50) < 0
    with pytest.raises(ClockError, match="speedup"):
        RealTimeClock(10_000, speedup=0.0, time_fn=lambda: 0.0)


def test_a_clock_follows_a_peer_to_half_a_step_into_its_step_and_never_back() -> None:
    now = [10.0]
    clock = RealTimeClock(dt_us=10_000, speedup=2.0, time_fn=lambda: now[0])
    now[0] = 10.0 + 0.046875  # 93.75 ms simulated: step 9
    # the peer's clock was somewhere in step 10: this clock lags it by up to a whole step,
    # and moves to 10.5 steps (floored µs: ±1)
    assert clock.follow(10) == pytest.approx(11_250, abs=1)
    assert clock.sim_time_us() == pytest.approx(105_000, abs=1) and clock.current_step() == 10
    assert clock.follow(10) <= 1 and clock.follow(3) == 0  # ahead already: never back
    now[0] += 0.01  # time runs on from the new start at the same rate
    assert clock.sim_time_us() == pytest.approx(125_000, abs=1)


def test_step_accounting_counts_late_lost_and_duplicates_per_source() -> None:
    acc = StepAccounting()
    assert [acc.observe(4, k) for k in (0, 1, 1, 4, 2, 5)] == [
        "on_time",
        "on_time",
        "duplicate",
        "on_time",
        "late",
        "on_time",
    ]
    assert acc.observe(5, 3) == "on_time"  # sources are independent
    assert (acc.on_time, acc.duplicate, acc.late, acc.lost) == (5, 1, 1, 2)
