"""A real-time run that cannot keep its clock (`--on-overrun stop|slow`): it stops with one
line and status 4, or slows its clock and tells its vehicles, which follow. No test here
measures the machine: the runs ask for a speed-up no machine keeps (×2000 through UDP and
nine processes), and assert what was done about it."""

from __future__ import annotations

import numpy as np
import pytest
from test_sitl_realtime import four_vehicles

from gcs.cli import main
from gcs.sitl.launcher import launch_sitl
from gcs.sitl.realtime import ANNOUNCE_STEPS, SLOW_MARGIN, Overrun
from mavwire import codec
from mavwire.clock import RealTimeClock
from mavwire.domain import SimSpeedup
from mavwire.errors import ClockError, DecodeError, UnsupportedError
from mavwire.generated import mqs as mav

IMPOSSIBLE = 2000.0


class FakeTime:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_clock_changes_speed_without_a_jump_or_goes_back_to_a_step() -> None:
    now = FakeTime()
    clock = RealTimeClock(10_000, 4.0, now)
    now.t += 0.25  # 1 s of sim time: step 100
    assert clock.current_step() == 100
    clock.set_speedup(0.5)
    assert clock.current_step() == 100 and clock.speedup == 0.5
    now.t += 0.2  # 0.1 s more at ×0.5
    assert clock.current_step() == 110
    clock.set_speedup(0.5, at_step=40)  # back to halfway into step 40: it waits there
    assert clock.sim_time_us() == 405_000
    with pytest.raises(ClockError, match="speedup"):
        clock.set_speedup(0.0)


def test_overrun_slows_to_what_was_made_or_stops(monkeypatch) -> None:
    now = FakeTime()
    monkeypatch.setattr("gcs.sitl.realtime.time.monotonic", now)
    clock = RealTimeClock(10_000, 10.0, now)
    over = Overrun("slow", 25, 0.01)
    for k in range(400):  # the loop makes a step every 10 ms of wall: ×1 of the ×10 asked
        assert not over.check(k, clock)
        now.t += 0.01
    speeds = [e["speedup"] for e in over.events]
    # too short a measurement at first: halved; then SLOW_MARGIN of the ×1 made, and kept
    assert speeds[:3] == [5.0, 2.5, 1.25]
    assert speeds[3:] == [pytest.approx(SLOW_MARGIN * 1.0)]
    assert clock.speedup == speeds[-1]
    assert all(e["behind_steps"] > 25 and e["action"] == "slow" for e in over.events)
    assert clock.current_step() - 399 <= 25  # it keeps its clock now
    # the answers after a change carry it for a second of wall and 20 steps, whichever is
    # longer: a starved fusion center sends only a few answers in that second
    k = over.events[-1]["step"]
    now.t += 5.0
    assert over.announcing(k + ANNOUNCE_STEPS - 1) and not over.announcing(k + ANNOUNCE_STEPS)
    stop = Overrun("stop", 25, 0.01)
    clock = RealTimeClock(10_000, 10.0, now)
    now.t += 1.0
    assert stop.check(3, clock) and stop.stopped_at_step == 3
    assert stop.report(clock)["events"][0]["action"] == "stop"
    with pytest.raises(ValueError, match="on_overrun"):
        Overrun("pause", 25, 0.01)


def _fly(over: Overrun, clock: RealTimeClock, now: FakeTime, capacity, steps: int) -> None:
    """A model machine: step k's frames come when the clock reaches step k (the fusion center
    waits for them: idle), then filtering takes Δt / capacity(t) of wall (busy), so that
    flat out it makes `capacity` × real time."""
    for k in range(steps):
        assert not over.check(k, clock)
        wait = max(0.0, clock.wall_until_step_s(k))
        now.t += wait
        over.note_step(wait, True)
        now.t += 0.01 / capacity(now.t)


def test_slow_settles_near_what_the_machine_makes_instead_of_crawling(monkeypatch) -> None:
    """#24: a slow start (processes starting: the first half second makes ×0.1 here) used to
    set the speed for the whole run, and each later overrun measured the waits after the last
    slow-down as well (N = 32 at ×1 crawled at ×0.05 on a machine making ×0.6). Counting busy
    time only and speeding back up when idle, it settles just under what the machine makes."""
    now = FakeTime()
    monkeypatch.setattr("gcs.sitl.realtime.time.monotonic", now)
    for capacity in (0.6, 1.0, 3.0):
        clock = RealTimeClock(10_000, 10.0, now)
        over = Overrun("slow", 25, 0.01)
        start = now.t
        _fly(over, clock, now, lambda t, c=capacity, t0=start: 0.1 if t - t0 < 0.5 else c, 12_000)
        assert 0.7 * capacity <= clock.speedup <= capacity, (capacity, over.events)
        assert not [e for e in over.events if e["action"] == "slow" and e["t_s"] > 1.0]
        assert clock.current_step() - 11_999 <= 25  # on its clock at the end


def test_a_run_that_keeps_its_clock_is_left_alone(monkeypatch) -> None:
    """On time and idle from the start, at the asked speed-up: nothing to do. (On a machine up
    for 9 h, the never-set ceiling's lifts overflowed a float here and ended every run.)"""
    now = FakeTime()
    now.t = 40_000.0
    monkeypatch.setattr("gcs.sitl.realtime.time.monotonic", now)
    clock = RealTimeClock(10_000, 1.0, now)
    over = Overrun("slow", 25, 0.01)
    _fly(over, clock, now, lambda t: 3.0, 1_000)
    assert over.events == [] and clock.speedup == 1.0


def test_slow_speeds_back_up_when_the_load_goes_but_never_past_the_asked(monkeypatch) -> None:
    now = FakeTime()
    now.t = 40_000.0  # a machine up for half a day: the ceiling's lifts once overflowed here
    monkeypatch.setattr("gcs.sitl.realtime.time.monotonic", now)
    clock = RealTimeClock(10_000, 2.0, now)
    over = Overrun("slow", 25, 0.01)
    start = now.t
    # loaded (×0.5) for the first 20 s of wall, then the machine makes ×8
    _fly(over, clock, now, lambda t: 0.5 if t - start < 20.0 else 8.0, 30_000)
    actions = [e["action"] for e in over.events]
    assert "slow" in actions and "faster" in actions
    assert clock.speedup == 2.0  # back to what was asked, and no further
    assert all(e["speedup"] <= 2.0 for e in over.events)
    assert actions[-1] == "faster"


def test_the_new_speedup_crosses_the_wire_as_arducopters_sim_speedup_parameter() -> None:
    mv = mav.MAVLink(None, srcSystem=250, srcComponent=190)
    frame = codec.encode_sim_speedup(SimSpeedup(4, 0.375)).pack(mv)
    back = mav.MAVLink(None).parse_char(frame)
    assert back.get_type() == "PARAM_SET" and back.param_id == "SIM_SPEEDUP"
    assert codec.decode_sim_speedup(back) == SimSpeedup(4, 0.375)
    other = mav.MAVLink_param_set_message(4, 1, b"RATE_RLL_P", 0.1, mav.MAV_PARAM_TYPE_REAL32)
    with pytest.raises(UnsupportedError, match="SIM_SPEEDUP"):
        codec.decode_sim_speedup(mav.MAVLink(None).parse_char(other.pack(mv)))
    bad = mav.MAVLink_param_set_message(4, 1, b"SIM_SPEEDUP", -2.0, mav.MAV_PARAM_TYPE_REAL32)
    with pytest.raises(DecodeError, match="speedup"):
        codec.decode_sim_speedup(mav.MAVLink(None).parse_char(bad.pack(mv)))


@pytest.fixture(scope="module")
def small():
    return four_vehicles(0.02)


@pytest.mark.timeout(300)
def test_a_run_that_cannot_keep_its_clock_slows_down_and_its_vehicles_follow(small) -> None:
    out = launch_sitl(small, 4.0, key=None, clock="realtime", speedup=IMPOSSIBLE, timeout_s=240)
    over, run = out.summary["overrun"], out.summary["run"]
    assert over["policy"] == "slow" and over["events"], over
    speeds = [e["speedup"] for e in over["events"]]
    assert all(b < a for a, b in zip([IMPOSSIBLE, *speeds], speeds, strict=False))
    assert over["final_speedup"] == speeds[-1] and over["stopped_at_step"] is None
    assert run["steps_run"] == run["n_steps"]  # it flew on, at the slower pace, to the end
    assert not out.summary["clock"]["kept"]
    # the vehicles flew every step on answers: their truth reached the evaluation all along
    assert not np.isnan(out.truth[: run["steps_run"]]).all(axis=(2, 3)).any()


@pytest.mark.timeout(300)
def test_on_overrun_stop_ends_the_run_with_one_line_and_status_4(tmp_path, capsys) -> None:
    scen = tmp_path / "four.toml"
    scen.write_text(four_vehicles(0.02).text)
    argv = ["run", "--scenario", str(scen), "--T", "4", "--clock", "realtime", "--speedup",
            str(IMPOSSIBLE), "--on-overrun", "stop", "--no-log"]  # fmt: skip
    assert main(argv) == 4
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if "behind its clock" in ln]
    assert len(lines) == 1 and "stopped there (--on-overrun stop)" in lines[0], out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "--on-overrun", "stop", "--no-log"], "add --clock realtime"),
        (["run", "--engine", "fast", "--overrun-steps", "5", "--no-log"], "--overrun-steps"),
        (["run", "--clock", "realtime", "--overrun-steps", "0", "--no-log"], "--overrun-steps"),
        (["gcs", "--on-overrun", "later"], "--on-overrun"),
        # the fusion center started by hand, in lockstep: the flags mean nothing there either
        (["gcs", "--on-overrun", "stop"], "add --clock realtime"),
        (["gcs", "--overrun-steps", "5"], "add --clock realtime"),
    ],
)
def test_overrun_flags_refuse_what_means_nothing(argv, message, capsys) -> None:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    assert code == 2
    assert message in capsys.readouterr().err
