"""A writer killed with SIGKILL loses at most the last flush interval (~1 s) of wall time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from gcs.logbook import open_log, recover
from gcs.logbook.topics import Direction

WRITER = textwrap.dedent(
    """
    import sys, time
    from gcs.logbook import Logbook
    from gcs.logbook.topics import Direction
    with Logbook(sys.argv[1], flush_interval_s=1.0) as lb:
        print("ready", flush=True)
        k = 0
        while True:  # a steady 500 frames/s until killed
            raw = k.to_bytes(8, "little") * 4
            lb.frame(Direction.IN, 1 + k % 8, "DEBUG_VECT", raw, {"k": k}, k * 2_000_000,
                     time.time_ns())
            k += 1
            time.sleep(0.002)
    """
)


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(2.5)
        kill_wall_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    out = tmp_path / "recovered.mcap"
    report = recover(path, out)
    with open_log(out) as log:
        frames = list(log.frames(direction=Direction.IN))
        counts = log.statistics().channel_message_counts
    n_decoded = sum(n for topic, n in counts.items() if topic.startswith("/decoded/"))
    # A chunk may close between a frame's raw and decoded message: they differ by at most one.
    assert report.messages_kept == len(frames) + n_decoded
    assert len(frames) - 1 <= n_decoded <= len(frames)
    ks = sorted(int.from_bytes(f.raw[:8], "little") for f in frames)
    assert ks == list(range(len(ks)))  # a gap-free prefix of what was written
    lost_s = (kill_wall_ns - max(f.t_wall_ns for f in frames)) * 1e-9
    # 1 s flush interval, plus scheduling slack on a shared, loaded 2-core machine.
    assert 0.0 <= lost_s < 1.5, f"lost the last {lost_s:.2f} s"
    assert len(frames) > 500  # more than one second of frames survived the kill
