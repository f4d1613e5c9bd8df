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
