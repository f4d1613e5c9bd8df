"""`mqs run --engine fast` killed with SIGKILL: its writer child still closes a valid log.

The in-process engine hands its steps to a child-process writer (`run_logged(offload=True)`),
at most a few batches ahead of it. Killed, the engine loses only what it had not handed over:
the child writes everything it received and closes the file (status aborted), with a gap-free
prefix of the steps stamped up to well under a second before the kill.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs.logbook import open_log, topics
from gcs.logbook.reader import is_complete

pytestmark = pytest.mark.timeout(240)


def _children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(c) for c in (task / "children").read_text().split()]
    return kids


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "Z" not in _state(pid)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return "X"


def test_a_killed_fast_engine_leaves_a_closed_log_of_every_step_it_handed_over(tmp_path):
    out = tmp_path / "logs"
    cmd = [sys.executable, "-m", "gcs.cli", "run", "--engine", "fast", "--T", "200", "--out",
           str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    writers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (
            out.exists() and any(p.stat().st_size > 8_000_000 for p in out.glob("*.mcap"))
        ):
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            time.sleep(0.1)
        writers = _children(proc.pid)
        assert writers, "the run has no writer child"
        kill_wall_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        end = time.monotonic() + 60
        while time.monotonic() < end and any(_alive(w) for w in writers):
            time.sleep(0.1)
        assert not any(_alive(w) for w in writers), "the writer did not finish"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        for w in writers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
    (path,) = out.glob("*.mcap")
    with open(path, "rb") as f:
        assert is_complete(f, path.stat().st_size)  # closed with a summary, not truncated
    with open_log(path) as log:
        end_meta = log.metadata()["mqs.end"]
        est = list(log.json(topics.ESTIMATE))
        counts = log.statistics().channel_message_counts
    assert end_meta["status"] == "aborted"
    steps = [r.obj["step"] for r in est]
    assert steps == list(range(len(steps))) and len(steps) > 500
    lost_s = (kill_wall_ns - max(r.t_wall_ns for r in est)) * 1e-9
    # a few batches of ~20 steps and the child's pipe: well under the 1 s rule, plus slack for
    # a loaded 2-core machine
    assert 0.0 <= lost_s < 1.5, f"lost the last {lost_s:.2f} s"
    n = len(steps)
    # every step's datagrams in and out reached the log with it (one a vehicle), ± a step
    for sysid in range(1, 9):
        for d in ("in", "out"):
            got = counts[f"/mavlink/{d}/{sysid}"]
            assert n - 1 <= got - (d == "out") <= n + 1, (d, sysid, got, n)
    # Foxglove's channels (#22) stop with the steps, every message decodes with its schema,
    # and a copy cut in half and recovered still decodes up to its cut
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from gcs.logbook.recover import recover
    from gcs.logbook.runlog import decode_stride

    def drawn(p: Path) -> list[int]:
        with open(p, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            msgs = reader.iter_decoded_messages(topics=[topics.FOXGLOVE_POSES_TRUE])
            return [len(poses.poses) for _s, _c, _m, poses in msgs]

    got = drawn(path)
    assert set(got) == {8} and abs(len(got) - -(-n // decode_stride(0.01))) <= 1
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    recover(cut, tmp_path / "recovered.mcap")
    again = drawn(tmp_path / "recovered.mcap")
    assert 0 < len(again) < len(got) and set(again) == {8}
