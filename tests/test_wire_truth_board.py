"""The shared-memory truth board: what a reader gets is what a decoded MQS_TRUTH /
ACTUATOR_OUTPUT_STATUS would carry, never a slot of another step or a half-written one, and
across processes; bad boards are refused with one line."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import time

import numpy as np
import pytest

from mavwire import codec
from mavwire.domain import Truth
from mavwire.link import Link
from mavwire.signing import SigningKey
from mavwire.truth_board import SLOTS, TruthBoard, TruthBoardError, create_board_file

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def board(tmp_path):
    path = create_board_file(4, tmp_path)
    b = TruthBoard(path, 4)
    yield b
    b.close()


def _truth(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 10.0, (4, 3))


def test_a_slot_reads_back_what_the_mqs_truth_frame_would_carry(board):
    truth = _truth(1)
    board.write(2, 7, truth)
    wire = codec.decode_truth(_signed_roundtrip(codec.encode_truth(Truth(2, 70_000, truth))))
    got = board.truth(2, 7)
    assert np.array_equal(got, wire.derivs)  # float32-rounded ENU, bit for bit
    assert not np.array_equal(got, truth)  # (the rounding is real)


def _signed_roundtrip(msg):
    """``msg`` packed, signed and parsed back, as the truth datagrams were."""
    key = SigningKey.generate()
    tx = Link(None, 2, 1, key)  # pack and parse only: no endpoint needed
    rx = Link(None, 9, 1, key)
    (inbound,) = rx.parse_datagram(tx.pack([msg]), ("127.0.0.1", 1))
    return inbound.msg


def test_only_the_step_asked_for_is_read_and_the_ring_overwrites_old_steps(board):
    board.write(1, 3, _truth(2))
    assert board.truth(1, 4) is None  # not written yet
    assert board.truth(1, 3 + SLOTS) is None  # same slot, another step
    assert board.truth(3, 3) is None  # another vehicle's row
    board.write(1, 3 + SLOTS, _truth(3))
    assert board.truth(1, 3) is None  # overwritten: gone, never the newer values
    assert np.array_equal(board.truth(1, 3 + SLOTS), codec.to_wire_precision(_truth(3)))


def test_a_slot_being_written_is_not_read(board):
    board.write(1, 5, _truth(4))
    board._rows[0, 5 % SLOTS, 0] = -1.0  # what a writer does first
    assert board.truth(1, 5) is None
    present, _, _, _ = board.rows(5)
    assert not present[0]


def test_rows_give_truth_and_the_rotor_speeds_of_the_step_before(board):
    w2 = np.array([1.0e5, 1.1e5, 0.9e5, -3.0])  # ≤ 0: an infeasible rotor, kept as is
    board.write(1, 6, _truth(5), 50_000, w2)
    board.write(3, 6, _truth(6))  # no control step yet: no ω²
    present, truth, rotor_t_us, got_w2 = board.rows(6)
    assert present.tolist() == [True, False, True, False]
    assert np.array_equal(truth[0], codec.to_wire_precision(_truth(5)))
    assert np.isnan(truth[1]).all()
    assert rotor_t_us.tolist() == [50_000, -1, -1, -1]
    assert np.array_equal(got_w2[0], codec.to_wire_precision(w2))
    assert np.isnan(got_w2[2]).all()


def test_read_step_into_places_what_rows_give(board):
    """The fusion center's one-call read puts each complete slot where the rows would put
    it: truth at its step, ω² at the step of its rotor time; empty, half-written, overwritten
    and out-of-range slots left out."""
    rng = np.random.default_rng(11)
    n_steps, dt_us = 8, 10_000
    want_t, want_w = np.full((n_steps, 4, 4, 3), np.nan), np.full((n_steps, 4, 4), np.nan)
    got_t, got_w = want_t.copy(), want_w.copy()
    for k in range(n_steps + 2):  # the last two beyond the run: their ω² still lands
        for agent in (1, 2, 3, 4):
            if rng.random() < 0.2:
                continue  # this vehicle's slot of k stays as it was
            rotor = (k - 1) * dt_us if k and agent != 2 else -1
            board.write(agent, k, rng.normal(0.0, 3.0, (4, 3)), rotor, rng.uniform(1e5, 5e5, 4))
        if k == 3:
            board._rows[3, k % SLOTS, 0] = -1.0  # agent 4 half-way through writing
        present, truth, rotor_t_us, w2 = board.rows(k)
        if k < n_steps:
            want_t[k, present] = truth[present]
        steps = rotor_t_us // dt_us
        i = np.flatnonzero(present & (rotor_t_us >= 0) & (steps < n_steps))
        want_w[steps[i], i] = w2[i]
        board.read_step_into(k, dt_us, got_t, got_w)
    assert np.array_equal(got_t, want_t, equal_nan=True)
    assert np.array_equal(got_w, want_w, equal_nan=True)
    assert not np.isnan(got_t).all() and not np.isnan(got_w).all()


def test_wait_returns_what_came_within_the_timeout(board):
    board.write(1, 2, _truth(7))
    t0 = time.monotonic()
    have = board.wait_truths([1, 2], 2, 0.05)
    waited = time.monotonic() - t0
    assert list(have) == [1]
    assert 0.05 <= waited < 1.0
    assert list(board.wait_truths([1], 2, 5.0)) == [1]  # all there: no wait


def test_a_reader_sees_another_process_write(board):
    code = (
        "import sys, time, numpy as np\n"
        "from mavwire.truth_board import TruthBoard\n"
        "b = TruthBoard(sys.argv[1], 4)\n"
        "time.sleep(0.2)\n"
        "b.write(4, 11, np.full((4, 3), 2.5))\n"
        "b.close()\n"
    )
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.Popen([sys.executable, "-c", code, str(board.path)], env=env)
    try:
        have = board.wait_truths([4], 11, 20.0)
    finally:
        proc.wait(timeout=20)
    assert proc.returncode == 0
    assert np.array_equal(have[4], np.full((4, 3), 2.5))


def test_the_board_file_is_private_and_checked_when_opened(tmp_path):
    path = create_board_file(3, tmp_path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    with pytest.raises(TruthBoardError, match="a board for 4 vehicles"):
        TruthBoard(path, 4)
    other = tmp_path / "not-a-board"
    other.write_bytes(bytes(path.stat().st_size))
    with pytest.raises(TruthBoardError, match="is not a truth board"):
        TruthBoard(other, 3)
    with pytest.raises(TruthBoardError, match="cannot open"):
        TruthBoard(tmp_path / "missing", 3)


def test_mqs_vehicle_refuses_a_missing_board_in_one_line(tmp_path):
    cmd = [sys.executable, "-m", "gcs", "vehicle", "--sysid", "1", "--no-signing"]
    cmd += ["--truth-ports", ",".join(str(40000 + i) for i in range(8))]
    cmd += ["--truth-board", str(tmp_path / "missing")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0, out.stderr
    assert "cannot open truth board" in out.stderr


def test_a_real_time_vehicle_refuses_a_board(tmp_path):
    cmd = [sys.executable, "-m", "gcs", "vehicle", "--sysid", "1", "--no-signing"]
    cmd += ["--truth-ports", ",".join(str(40000 + i) for i in range(8))]
    cmd += ["--truth-board", str(create_board_file(8, tmp_path)), "--clock", "realtime"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "needs clock='lockstep'" in out.stderr
