"""RunLog written in a child process holds exactly what the in-process writer holds."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.errors import LogError
from gcs.logbook import open_log, topics
from gcs.logbook.encoding import decode_array
from gcs.logbook.runinfo import RunInfo
from gcs.logbook.runlog import RunLog
from gcs.logbook.topics import Direction


def _write(path, offload: bool, rng_seed: int = 3) -> None:
    rng = np.random.default_rng(rng_seed)
    clock = iter(range(10**9, 10**12, 1000))
    with RunLog(path, offload=offload, wall_clock_ns=lambda: next(clock), batch_records=7) as log:
        log.start(RunInfo("s", "seed = 1\n", 1), dt_s=0.01, total_time_s=1.0, settle_s=0.0,
                  n_steps=50)  # fmt: skip
        for k in range(50):
            t = k * 10_000_000
            for i in (1, 2, 3):
                log.datagram(Direction.IN, i, rng.bytes(30 + i), t)
            log.estimate(k, t, rng.standard_normal((3, 4, 5)), rng.random((3, 4, 5)))
            log.datagram(Direction.OUT, 2, rng.bytes(17), t)
            log.truth(k, t, rng.standard_normal((5, 4, 3)))
            if k == 20:
                log.link_stats(t, {1: {"received": 3, "bad_signature": 1}})
        log.close({"steps_run": 50, "feasible": True, "safety": {}, "first_violation": None})


def _contents(path):
    with open_log(path) as log:
        wanted = [t for t in log.topics() if not t.startswith("/plan")]
        msgs = [(t, lt, pt, bytes(d)) for t, lt, pt, d in log.raw_messages(wanted)]
        meta = log.metadata()
    meta.pop("mqs.end", None)
    return msgs, {k: v for k, v in meta.items() if k != "mqs.run"}


def test_child_writer_equals_in_process_writer(tmp_path):
    _write(tmp_path / "a.mcap", offload=False)
    _write(tmp_path / "b.mcap", offload=True)
    a, b = _contents(tmp_path / "a.mcap"), _contents(tmp_path / "b.mcap")
    assert a == b
    msgs = a[0]
    assert sum(1 for m in msgs if m[0] == topics.datagram_topic(Direction.IN, 2)) == 50
    with open_log(tmp_path / "b.mcap") as log:
        est = [decode_array(r.obj["x"]) for r in log.json(topics.ESTIMATE)]
    rng = np.random.default_rng(3)
    rng.bytes(31), rng.bytes(32), rng.bytes(33)
    assert np.array_equal(est[0], rng.standard_normal((3, 4, 5)))  # float64, exact


def test_arrays_beyond_the_record_format_are_refused(tmp_path):
    with RunLog(tmp_path / "c.mcap") as log:
        with pytest.raises(LogError, match="cannot be logged"):
            log.estimate(0, 0, np.zeros((70000, 1)), np.zeros(1))
        log.estimate(1, 0, np.zeros((3, 4, 2)), np.zeros((3, 4, 2)))  # the buffer is intact
    with open_log(tmp_path / "c.mcap") as log:
        assert [r.obj["step"] for r in log.json(topics.ESTIMATE)] == [1]
