"""LogbookProcess: same log as Logbook; a SIGKILLed caller still leaves a closed, valid log."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from gcs.errors import LogError
from gcs.logbook import Logbook, open_log
from gcs.logbook.encoding import decode_array
from gcs.logbook.offload import LogbookProcess
from gcs.logbook.topics import Direction


def _drive(lb, rng):
    x = np.zeros((3, 4, 8))
    for k in range(200):
        for s in range(1, 9):
            raw = rng.integers(0, 256, 30, dtype=np.uint8).tobytes()
            lb.frame(Direction.IN, s, "ODOMETRY", raw, {"k": k, "v": float(s)}, k * 10**7, k)
        x[...] = rng.standard_normal((3, 4, 8))  # reused buffer: the call must snapshot it
        lb.estimate(k, k * 10**7, x, np.ones((3, 4, 8)))
    lb.metadata("mqs.run", {"seed": "1"})


def _content(path):
    with open_log(path) as log:
        frames = [(f.sysid, f.raw, f.t_sim_ns, f.t_wall_ns) for f in log.frames()]
        est = [decode_array(m.obj["x"]) for m in log.json("/fc/estimate")]
        dec = [m.obj for m in log.json("/decoded/in/3/ODOMETRY")]
        return frames, est, dec, log.metadata()["mqs.run"], log.metadata()["mqs.end"]


def test_offloaded_log_equals_the_in_process_log(tmp_path):
    with Logbook(tmp_path / "a.mcap") as lb:
        _drive(lb, np.random.default_rng(5))
    with LogbookProcess(tmp_path / "b.mcap") as lp:
        _drive(lp, np.random.default_rng(5))
    a, b = _content(tmp_path / "a.mcap"), _content(tmp_path / "b.mcap")
    assert a[0] == b[0] and len(a[0]) == 1600
    assert all(np.array_equal(p, q) for p, q in zip(a[1], b[1], strict=True))
    assert len({e.tobytes() for e in b[1]}) == 200  # every step's snapshot, not the last one
    assert a[2:] == b[2:]
    assert lp.counts["/mavlink/in/1/ODOMETRY"] == 200


def test_child_side_error_reaches_the_caller_and_the_log_stays_valid(tmp_path):
    lp = LogbookProcess(tmp_path / "e.mcap")
    lp.json("/ok", "s", {"a": 1}, 0)
    lp.json("/bad", "s", {"a": {1, 2}}, 0)  # a set: not JSON, found by the child
    with pytest.raises(LogError, match="cannot be logged as JSON"):
        lp.close()
    with open_log(tmp_path / "e.mcap") as log:
        assert [m.obj for m in log.json("/ok")] == [{"a": 1}]
        assert log.metadata()["mqs.end"]["status"] == "aborted"


def test_existing_path_is_refused_before_any_call(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"old")
    with pytest.raises(LogError, match="already exists"):
        LogbookProcess(tmp_path / "x.mcap")
    assert (tmp_path / "x.mcap").read_bytes() == b"old"


CALLER = textwrap.dedent(
    """
    import sys, time
    from gcs.logbook.offload import LogbookProcess
    from gcs.logbook.topics import Direction
    lp = LogbookProcess(sys.argv[1])
    print("ready", flush=True)
    k = 0
    while True:
        lp.frame(Direction.OUT, 2, "HEARTBEAT", k.to_bytes(8, "little"), {"k": k}, k * 10**6)
        k += 1
        time.sleep(0.001)
    """
)


def test_sigkilled_caller_leaves_a_closed_valid_log(tmp_path):
    path = tmp_path / "k.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", CALLER, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(1.5)
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 20
        log = None
        while time.monotonic() < deadline:  # the orphaned child closes the log on EOF
            try:
                log = open_log(path)
                break
            except LogError:
                time.sleep(0.1)
        assert log is not None, "the child never closed the log"
        with log:
            frames = list(log.frames())
            end = log.metadata()["mqs.end"]
        ks = [int.from_bytes(f.raw, "little") for f in frames]
        assert ks == list(range(len(ks))) and len(ks) > 300
        assert end["status"] == "aborted" and "vanished" in end["error"]
        assert (kill_ns - frames[-1].t_wall_ns) * 1e-9 < 0.3  # lost at most ~send_interval_s
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def test_child_decodes_frames_like_pymavlink(tmp_path):
    from pymavlink.dialects.v20 import common as mav

    link = mav.MAVLink(None, srcSystem=4, srcComponent=1)
    link.signing.secret_key = bytes(range(32))  # signed frames decode without the key
    link.signing.sign_outgoing = True
    msgs = [
        link.local_position_ned_encode(k, k * 0.5, 2.0, -1.0, 0.0, 0.1, float("nan"))
        for k in range(5)
    ]
    raws = [bytes(m.pack(link)) for m in msgs]
    with LogbookProcess(tmp_path / "d.mcap", decode_dialect="pymavlink.dialects.v20.common") as lp:
        for k, raw in enumerate(raws):
            lp.frame(Direction.IN, 4, "LOCAL_POSITION_NED", raw, None, k)
        lp.frame(Direction.IN, 4, "LOCAL_POSITION_NED", b"\xfd garbage", None, 9)
    with open_log(tmp_path / "d.mcap") as log:
        assert [f.raw for f in log.frames()] == [*raws, b"\xfd garbage"]
        dec = [m.obj for m in log.json("/decoded/in/4/LOCAL_POSITION_NED")]
    rx = mav.MAVLink(None)  # what a plain pymavlink receiver decodes (float32 on the wire)
    got = [rx.decode(bytearray(r)).to_dict() for r in raws]
    want = [{k: (None if v != v else v) for k, v in d.items()} for d in got]
    assert dec == want  # the undecodable frame is logged raw only


def test_unknown_dialect_is_a_clear_error(tmp_path):
    with pytest.raises(LogError, match="dialect module 'no.such.dialect'"):
        LogbookProcess(tmp_path / "u.mcap", decode_dialect="no.such.dialect")
