"""The truth channel on one host: a shared-memory board instead of MQS_TRUTH datagrams.

In a lockstep run every vehicle sends its true output derivatives to each out-neighbour and
to the fusion center's evaluation port every step: at N = 8 about 30 signed datagrams a step,
each packed, sent, received, verified and decoded, for a channel the filter never reads (it
stands in for the followers' relative sensors and for the evaluation). When every vehicle and
the fusion center run on one host (`mqs run`), they share this board instead: one file
mapped by all of them, a ring of `SLOTS` slots per vehicle, slot k % SLOTS holding step k:

    [step, truth (4 orders × 3 axes, ENU), rotor_t_us, ω² of the 4 rotors]  (float64)

Values are stored at wire precision (`codec.to_wire_precision`), so a reader sees exactly
what a decoded MQS_TRUTH / ACTUATOR_OUTPUT_STATUS would have given. A writer marks the slot
invalid (step −1), writes the values, then the step; a reader copies the slot and reads the
step again, and takes it only if both say the step it wants (a seqlock: on x86, stores become
visible in program order, so a reader never takes a half-written slot). The file is created
0600 (the key-holding user's only), in /dev/shm when that exists.

Lockstep keeps its determinism: a follower waits until each in-neighbour's slot holds step k
(polling with `os.sched_yield`, then short sleeps, so it never spins while the neighbour it
waits for needs the CPU); the fusion center reads a vehicle's slot k after that vehicle
acknowledged step k, when it is complete.
"""

from __future__ import annotations

import mmap
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

from mavwire.errors import WireError

SLOTS = 64  # ring per vehicle: a reader may lag its writer by up to SLOTS − 1 steps
SPIN_S = 2e-4  # a reader waiting for a slot yields the CPU this long before it sleeps
_STEP, _TRUTH, _ROTOR_T, _W2 = 0, slice(1, 13), 13, slice(14, 18)
_TRUTH_AT, _W2_AT = 1, 14
FIELDS = 18
_MAGIC = np.float64(0x4D51_5354)  # "MQST": header word 0
_HEADER = 2  # magic, n_agents


@njit(cache=True)
def peek_kernel(rows, agent_ids, step, out, present):  # pragma: no cover - compiled
    """The seqlock read of :meth:`TruthBoard.truth` for several vehicles: each slot of
    ``step`` not yet ``present`` is copied into ``out`` and taken if its step still reads
    ``step`` after the copy (stores to ``out`` may alias the board for the compiler, so the
    second load is not folded into the first); the number present."""
    slot = step % rows.shape[1]
    n = 0
    for r in range(agent_ids.size):
        if not present[r]:
            row = rows[agent_ids[r] - 1, slot]
            if row[_STEP] == step:
                for i in range(12):
                    out[r, i // 3, i % 3] = row[_TRUTH_AT + i]
                present[r] = row[_STEP] == step
        n += present[r]
    return n


@njit(cache=True)
def fill_slot(block, step, truth, rotor_t_us, w2, has_w2):  # pragma: no cover - compiled
    """Write slot ``step % SLOTS`` of one vehicle's ring ``block`` but its step: marked
    invalid, then the truth (4, 3) and, if ``has_w2``, the ω² (4,) at wire precision (float32
    rounding, as codec.to_wire_precision) with ``rotor_t_us``. The caller then stores the step
    (:meth:`TruthBoard.publish`). Readers of step k wait for the step field to read k, so they
    never see this slot half written; the invalid mark guards a reader of the slot's previous
    step (k − SLOTS), which lockstep never has, and inside compiled code its order relative to
    the values is the compiler's."""
    slot = block[step % block.shape[0]]
    slot[_STEP] = -1.0
    for i in range(12):
        slot[_TRUTH_AT + i] = np.float64(np.float32(truth[i // 3, i % 3]))
    if has_w2:
        slot[_ROTOR_T] = rotor_t_us
        for r in range(4):
            slot[_W2_AT + r] = np.float64(np.float32(w2[r]))
    else:
        slot[_ROTOR_T] = -1.0
        for r in range(4):
            slot[_W2_AT + r] = np.nan


class TruthBoardError(WireError):
    """The truth board cannot be created, opened or used as asked."""


@njit(cache=True)
def _read_step(rows, step, dt_us, truth_out, w2_out):  # pragma: no cover - compiled
    """:meth:`TruthBoard.rows` of ``step`` straight into a run's arrays: each vehicle's
    truth of the step into truth_out[step] (if within it), its ω² into w2_out at the step of
    its rotor time; slots not holding the step (or overwritten while copied) are left out."""
    slot = step % rows.shape[1]
    n_steps = truth_out.shape[0]
    truth = np.empty(12)
    w2 = np.empty(4)
    for i in range(rows.shape[0]):
        row = rows[i, slot]
        if row[_STEP] != step:
            continue
        truth[:] = row[_TRUTH_AT : _TRUTH_AT + 12]
        rotor_t_us = row[_ROTOR_T]
        w2[:] = row[_W2_AT : _W2_AT + 4]
        if row[_STEP] != step:
            continue
        if step < n_steps:
            for j in range(12):
                truth_out[step, i, j // 3, j % 3] = truth[j]
        if rotor_t_us >= 0:
            at = np.int64(rotor_t_us) // dt_us
            if at < n_steps:
                w2_out[at, i] = w2


_LOADED = False


def precompile() -> None:
    """Compile (or load) the fusion center's board read on scratch arrays (the SITL launcher
    does, and the first read): a compile keeps its arguments referenced for a while, and a
    reference into the mapped board stops it from closing."""
    global _LOADED
    rows = np.full((1, SLOTS, FIELDS), -1.0)
    _read_step(rows, 0, 1, np.zeros((1, 1, 4, 3)), np.zeros((1, 1, 4)))
    _LOADED = True


def _size_bytes(n_agents: int) -> int:
    return 8 * (_HEADER + n_agents * SLOTS * FIELDS)


def create_board_file(n_agents: int, directory: Path | None = None) -> Path:
    """A new zeroed board for ``n_agents`` vehicles (mode 0600, in /dev/shm if it exists);
    the caller removes it when the run is over."""
    if not 1 <= n_agents <= 255:
        raise TruthBoardError(f"n_agents={n_agents}; valid: 1..255")
    shm = Path("/dev/shm")
    where = directory or (shm if shm.is_dir() and os.access(shm, os.W_OK) else None)
    fd, name = tempfile.mkstemp(prefix="mqs-truth-", suffix=".board", dir=where)
    try:
        os.ftruncate(fd, _size_bytes(n_agents))
        with mmap.mmap(fd, _size_bytes(n_agents)) as mm:
            head = np.frombuffer(mm, dtype=np.float64, count=_HEADER)
            head[:] = (_MAGIC, n_agents)
            rows = np.frombuffer(mm, dtype=np.float64, offset=8 * _HEADER)
            rows[_STEP::FIELDS] = -1.0  # every slot empty
            del head, rows  # release the buffer before the map closes
    finally:
        os.close(fd)
    return Path(name)


class TruthBoard:
    """A mapped board (see the module docstring); ``close()`` when done."""

    def __init__(self, path: Path | str, n_agents: int) -> None:
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError as e:
            raise TruthBoardError(f"cannot open truth board {path}: {e.strerror}") from e
        try:
            size = os.fstat(fd).st_size
            if size != _size_bytes(n_agents):
                raise TruthBoardError(
                    f"truth board {path} has {size} bytes; a board for {n_agents} vehicles "
                    f"has {_size_bytes(n_agents)}"
                )
            self._mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        head = np.frombuffer(self._mm, dtype=np.float64, count=_HEADER)
        if head[0] != _MAGIC or head[1] != n_agents:
            raise TruthBoardError(f"{path} is not a truth board for {n_agents} vehicles")
        self.n = n_agents
        self.path = Path(path)
        self._rows = np.frombuffer(self._mm, dtype=np.float64, offset=8 * _HEADER).reshape(
            n_agents, SLOTS, FIELDS
        )

    def close(self) -> None:
        rows, self._rows = self._rows, None
        del rows
        if not self._mm.closed:
            self._mm.close()

    # --- writing (a vehicle, its own row) -------------------------------------------------

    def write(
        self,
        agent_id: int,
        step: int,
        truth: np.ndarray,
        rotor_t_us: int | None = None,
        rotor_speed_sq: np.ndarray | None = None,
    ) -> None:
        """Vehicle ``agent_id``'s truth (4, 3) of ``step`` and, if known, the ω² (4,) of the
        control step at ``rotor_t_us`` that led to it."""
        truth = np.ascontiguousarray(truth, dtype=np.float64).reshape(4, 3)
        has_w2 = rotor_speed_sq is not None
        w2 = np.ascontiguousarray(rotor_speed_sq if has_w2 else np.zeros(4), dtype=np.float64)
        fill_slot(self.block(agent_id), step, truth, rotor_t_us or 0, w2, has_w2)
        self.publish(agent_id, step)

    def block(self, agent_id: int) -> np.ndarray:
        """Vehicle ``agent_id``'s ring of slots (SLOTS, FIELDS), for :func:`fill_slot`."""
        return self._rows[agent_id - 1]

    def all_rows(self) -> np.ndarray:
        """Every vehicle's ring (n, SLOTS, FIELDS), for compiled readers and writers (the
        rules of :func:`fill_slot`, :meth:`publish` and :func:`peek_kernel`); release it before
        :meth:`close`."""
        return self._rows

    def publish(self, agent_id: int, step: int) -> None:
        """Mark the slot :func:`fill_slot` filled as holding ``step``: the step is stored
        last, after the fill returned, so a reader never takes a partly written slot."""
        self._rows[agent_id - 1, step % SLOTS, _STEP] = step

    # --- reading --------------------------------------------------------------------------

    def truth(self, agent_id: int, step: int) -> np.ndarray | None:
        """Vehicle ``agent_id``'s truth (4, 3) of ``step``, or None if not (or no longer)
        on the board."""
        slot = self._rows[agent_id - 1, step % SLOTS]
        if slot[_STEP] != step:
            return None
        values = slot[_TRUTH].copy()
        if slot[_STEP] != step:  # overwritten while copied
            return None
        return values.reshape(4, 3)

    def wait_truths(
        self, agent_ids, step: int, timeout_s: float, running=lambda: True
    ) -> dict[int, np.ndarray]:
        """The truths of ``step`` of those of ``agent_ids`` that reach the board within
        ``timeout_s`` (wall); returns as soon as all are in (see :meth:`wait_truths_into`)."""
        ids = list(agent_ids)
        out = np.empty((len(ids), 4, 3))
        present = np.zeros(len(ids), dtype=np.bool_)
        self.wait_truths_into(np.array(ids, dtype=np.int64), step, out, present, timeout_s, running)
        return {j: out[r].copy() for r, j in enumerate(ids) if present[r]}

    def wait_truths_into(
        self,
        agent_ids: np.ndarray,
        step: int,
        out: np.ndarray,
        present: np.ndarray,
        timeout_s: float,
        running=lambda: True,
    ) -> bool:
        """Copy the truths of ``step`` of vehicles ``agent_ids`` (int64 (k,)) into ``out``
        (k, 4, 3) as they reach the board, ``present[r]`` True for each one in (rows already
        present are kept), within ``timeout_s`` (wall); True as soon as all are in. Polls with
        `os.sched_yield` for the first ~0.2 ms (a neighbour a few µs behind), then every
        ~0.2 ms, and after 5 ms every 1 ms (a dead or stalled neighbour must not cost a core)."""
        rows, k = self._rows, len(agent_ids)
        if peek_kernel(rows, agent_ids, step, out, present) == k:  # the common case: all there
            return True
        start = time.monotonic()
        deadline = start + timeout_s
        spin_until = start + SPIN_S
        patient_after = start + 5e-3
        while running():
            now = time.monotonic()
            if now >= deadline:
                break
            if now < spin_until:
                os.sched_yield()
            else:
                time.sleep(2e-4 if now < patient_after else 1e-3)
            if peek_kernel(rows, agent_ids, step, out, present) == k:
                return True
        return False

    def read_step_into(self, step: int, dt_us: int, truth: np.ndarray, w2: np.ndarray) -> None:
        """Every complete slot of ``step`` into a run's ``truth`` (K, N, 4, 3) at row
        ``step`` and ``w2`` (K, N, 4) at the step of its rotor time (``dt_us`` a step), in one
        compiled call: what :meth:`rows` gives, where the fusion center keeps it."""
        if not _LOADED:
            precompile()
        _read_step(self._rows, step, dt_us, truth, w2)

    def rows(self, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every vehicle's slot of ``step``: present (N,) bool, truth (N, 4, 3), rotor_t_us
        (N,) int (−1: no ω² in the slot) and ω² (N, 4); rows not present hold NaN / −1."""
        block = self._rows[:, step % SLOTS].copy()
        present = (block[:, _STEP] == step) & (self._rows[:, step % SLOTS, _STEP] == step)
        truth = np.where(present[:, None], block[:, _TRUTH], np.nan).reshape(self.n, 4, 3)
        w2 = np.where(present[:, None], block[:, _W2], np.nan)
        rotor_t_us = np.where(present, block[:, _ROTOR_T], -1.0).astype(np.int64)
        return present, truth, rotor_t_us, w2
