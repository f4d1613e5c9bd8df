"""The in-process engine's batch framing writes the very bytes of the codec + pymavlink path."""

from __future__ import annotations

import numpy as np
import pytest
from engine_scenarios import short_scenario

from gcs.engine import run_mission
from gcs.logbook.engine_observer import EngineLogObserver
from gcs.logbook.reader import open_log
from gcs.logbook.runlog import RunLog
from gcs.planning.plan import plan_for_time, plan_path
from mavwire.errors import WireError

T_S = 2.0


def _log(sc, traj, path, batch: bool, **kw):
    with RunLog(path, decode=()) as log:
        run_mission(sc, traj, observers=[EngineLogObserver(log, sc, batch=batch)], **kw)
    with open_log(path) as log:
        wanted = [t for t in log.topics() if t.startswith("/mavlink/")]
        return [(t, lt, d) for t, lt, _pt, d in log.raw_messages(wanted)]


@pytest.mark.parametrize("orders", ["[0, 1, 2, 3]", "[0, 2]"])
def test_batch_frames_equal_the_codec_frames_byte_for_byte(tmp_path, orders):
    sc = short_scenario(extra={"measured_orders": orders})
    traj = plan_for_time(plan_path(sc), sc, T_S).trajectory
    fast = _log(sc, traj, tmp_path / "fast.mcap", batch=True)
    slow = _log(sc, traj, tmp_path / "slow.mcap", batch=False)
    assert len(fast) == len(slow) > 16 * 100
    assert fast == slow


def test_a_value_the_codec_refuses_still_raises_its_error(tmp_path):
    sc = short_scenario()
    traj = plan_for_time(plan_path(sc), sc, T_S).trajectory

    class Poison:
        def on_step(self, data):
            if data.step == 5:
                data.measurements[4][0, 0, 0] = np.nan

    with RunLog(tmp_path / "x.mcap", decode=()) as log:
        obs = EngineLogObserver(log, sc)
        # the codec path's own refusal (its domain type), not a frame with a NaN in it
        with pytest.raises(WireError, match="RelativeMeasurement.values must be finite"):
            run_mission(sc, traj, observers=[Poison(), obs])


def test_the_outbound_check_refuses_exactly_what_the_codec_refuses():
    from gcs.logbook.engine_frames import StepFramer
    from mavwire import codec
    from mavwire.domain import Setpoint, StateEstimate

    n = 4
    fr = StepFramer(n, 3, (0, 1, 2, 3), [(), (), (), (1, 2)], 10_000, 250, 190, 1)
    rng = np.random.default_rng(2)
    poisons = [
        None,
        ("ref", (1, 0, 0), np.nan),
        ("ref", (2, 4, 1), 2e7),  # snap beyond the codec's limit
        ("ref", (0, 3, 2), -2e6),
        ("pos", (3, 1), np.inf),
        ("pos", (0, 0), 2e6),
        ("vel", (2, 2), -2e4),
        ("p_diag", (1, 0, 3), -1e-9),  # a negative position variance
        ("p_diag", (2, 1, 0), np.nan),
        ("p_diag", (0, 1, 2), np.inf),
        ("p_diag", (0, 3, 2), np.nan),  # a variance the wire does not carry
    ]
    for poison in poisons:
        arrs = {
            "ref": rng.uniform(-50, 50, (n, 5, 3)),
            "pos": rng.uniform(-50, 50, (n, 3)),
            "vel": rng.uniform(-5, 5, (n, 3)),
            "p_diag": rng.uniform(0, 1, (3, 4, n)),
        }
        if poison is not None:
            arrs[poison[0]][poison[1]] = poison[2]
        ok = fr.outbound_ok(arrs["ref"], arrs["pos"], arrs["vel"], arrs["p_diag"])
        try:
            for i in range(n):
                codec.encode_setpoint(Setpoint(i + 1, 0, arrs["ref"][i]))
                pd = arrs["p_diag"]
                codec.encode_state_estimate(
                    StateEstimate(
                        i + 1, 0, arrs["pos"][i], arrs["vel"][i], pd[:, 0, i], pd[:, 1, i]
                    )
                )
            codec_ok = True
        except (WireError, ValueError):
            codec_ok = False
        carried = poison is None or (poison[0] == "p_diag" and poison[1][1] == 3)
        assert ok == codec_ok == carried, poison


def test_engine_frames_decode_from_their_records_as_from_their_bytes():
    from gcs.logbook.mavjson import FrameJson

    sc = short_scenario()
    traj = plan_for_time(plan_path(sc), sc, T_S).trajectory
    steps = []

    class Keep:
        def on_step(self, data):
            if data.step % 7 == 0:
                steps.append(data)

    run_mission(sc, traj, observers=[Keep()])

    class Null:
        def __getattr__(self, name):
            return lambda *a, **k: None

    fr, fj = EngineLogObserver(Null(), sc).framer, FrameJson()
    n_frames = 0
    for d in steps:
        t_us = d.step * fr.dt_us
        ids = sorted(d.measurements)
        allz = np.concatenate([d.measurements[i].transpose(1, 0, 2) for i in ids])
        out = d.fusion
        dgrams = fr.inbound(t_us, d.step, allz, ids, [d.step % 256] * len(ids), fj)
        dgrams += fr.outbound(t_us, d.step, out.ref, out.fb_pos_m, out.fb_vel_m_s, out.p_diag,
                              d.step % 256, fj)  # fmt: skip
        for _sysid, data, decoded in dgrams:
            assert decoded == fj.datagram(data)
            n_frames += len(decoded)
    assert n_frames > 20 * len(steps)
