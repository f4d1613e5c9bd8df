"""Per-step evaluation of a SITL run while it flies: truth, rotor speeds, safety metrics.

The fusion center's filter never reads the truth; it reaches the fusion-center process on the
evaluation port (`FusionCenterProcess._drain_truth`) or, in a lockstep run on one host, on the
vehicles' truth board (`_read_board`): a vehicle gives its truth of step k at tick k and the ω²
of step k − 1 with it, so in lockstep a step is complete one (board) or two (port) steps later.
`EvaluationFeed` is the fusion center's `step_observer`: it keeps each step's estimate and
hands every step to its sinks, in step order, as soon as its truth and rotor speeds are in
(a run log's truth and safety records, a live Rerun view). A step still incomplete
`max_lag_steps` later (a lost frame in real time) goes out with the missing vehicles' rows
carried from the previous step, the rule `realtime.fill_gaps` applies to the whole run at its
end; a vehicle the fusion center has marked lost (`lost_at_step`, a dead vehicle) is not carried
but left NaN, as `FusionCenterProcess._evaluate` leaves it out of the safety monitors.
`finish()` hands over the rest once the run has drained its truth.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

DEFAULT_MAX_LAG_STEPS = 200


@dataclass(frozen=True)
class EvaluationStep:
    """One step as the evaluation sees it (ENU, SI units; agent index on axis 0 of (N, …))."""

    step: int
    t_s: float
    estimate: np.ndarray  # (3, 4, N), the filter's posterior
    p_diag: np.ndarray  # (3, 4, N)
    derivs: np.ndarray  # (N, 4, 3) true position … jerk
    rotor_speed_rad_s: np.ndarray  # (N, 4), 0 where the required ω² was ≤ 0
    desired_m: np.ndarray  # (N, 3) planned desired position r_i,d = H S_L
    carried: bool  # some rows were carried from the previous step (never came in time)
    lost: np.ndarray | None = None  # (N,) bool: a lost vehicle's missing rows, left NaN


class EvaluationFeed:
    """A `FusionCenterProcess` step observer feeding `sinks` (callables taking an
    `EvaluationStep`). `process` is the fusion-center process (its `truth`, `w2` and `fusion`
    arrays are read, never written); set it before the run starts."""

    def __init__(
        self,
        sinks: Sequence[Callable[[EvaluationStep], None]],
        *,
        max_lag_steps: int = DEFAULT_MAX_LAG_STEPS,
        process: Any = None,
    ) -> None:
        if not isinstance(max_lag_steps, int) or max_lag_steps < 2:
            raise ValueError(f"max_lag_steps {max_lag_steps!r} must be an integer >= 2")
        self.sinks = list(sinks)
        self.max_lag_steps = max_lag_steps
        self.process = process
        self._pending: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._next = 0  # the next step to hand over
        self._last_derivs: np.ndarray | None = None
        self._last_w2: np.ndarray | None = None
        self._h: np.ndarray | None = None
        self.steps_out = 0
        self.steps_carried = 0

    def on_step(self, k: int, out: Any) -> None:
        """After the filter step k (`out`: a `FusionOutput`); hands over what is complete."""
        # copies: the fusion center may reuse its output arrays next step
        self._pending[k] = (np.array(out.estimate), np.array(out.p_diag))
        self._emit(k)

    __call__ = on_step

    def finish(self) -> None:
        """Hand over every remaining step (call after the run has drained its truth)."""
        self._emit(None)

    def _emit(self, k: int | None) -> None:
        fc = self.process
        while self._next in self._pending:
            j = self._next
            derivs, w2 = fc.truth[j], fc.w2[j]
            complete = bool(np.isfinite(derivs).all() and np.isfinite(w2).all())
            if not complete and k is not None and j > k - self.max_lag_steps:
                return  # wait for the evaluation port
            est, p_diag = self._pending.pop(j)
            carried, lost = not complete, None
            if carried:
                derivs, w2, lost = self._carry(derivs, w2)
                self.steps_carried += 1
            self._last_derivs, self._last_w2 = derivs, w2
            step = EvaluationStep(
                step=j,
                t_s=j * fc.sc.dt_s,
                estimate=est,
                p_diag=p_diag,
                derivs=derivs,
                rotor_speed_rad_s=np.sqrt(np.maximum(w2, 0.0)),
                desired_m=self._desired(j),
                carried=carried,
                lost=lost,
            )
            for sink in self.sinks:
                sink(step)
            self.steps_out += 1
            self._next = j + 1

    def _carry(self, derivs: np.ndarray, w2: np.ndarray) -> tuple[np.ndarray, ...]:
        """The missing rows carried from the previous step, except a lost vehicle's (NaN:
        frozen at its last truth it would pass for flying); the lost vehicles' mask."""
        derivs, w2 = derivs.copy(), w2.copy()
        links = getattr(self.process, "links", None) or {}
        gone = np.zeros(len(derivs), dtype=bool)
        for agent_id, ls in links.items():
            if ls.lost_at_step is not None and 1 <= agent_id <= len(gone):
                gone[agent_id - 1] = True
        missing = ~(
            np.isfinite(derivs).reshape(len(derivs), -1).all(axis=1)
            & np.isfinite(w2).reshape(len(w2), -1).all(axis=1)
        )
        lost = missing & gone
        for new, last in ((derivs, self._last_derivs), (w2, self._last_w2)):
            rows = ~np.isfinite(new).reshape(len(new), -1).all(axis=1) & ~lost
            if last is not None:
                new[rows] = last[rows]
            new[lost] = np.nan
        return derivs, w2, lost

    def _desired(self, j: int) -> np.ndarray:
        fc = self.process
        if self._h is None:
            self._h = np.asarray(fc.sc.formation.H)
        # (N, 3): H (N, 3 leaders) times the leaders' planned positions (axis, leader)
        return self._h @ fc.fusion.lead_all[j, :, 0, :].T


def log_sink(log: Any, dt_ns: int) -> Callable[[EvaluationStep], None]:
    """Writes each complete step's truth and safety metrics to a `RunLog` (`swarm_step`)."""

    def write(s: EvaluationStep) -> None:
        # rows before a vehicle's first frame stay NaN (no record); a lost vehicle's rows are
        # NaN in the truth record and left out of the safety metrics (`RunLog.swarm_step`)
        kept = np.ones(len(s.derivs), dtype=bool) if s.lost is None else ~s.lost
        if kept.any() and np.isfinite(s.derivs[kept]).all():
            log.swarm_step(s.step, s.step * dt_ns, s.derivs, s.desired_m, s.rotor_speed_rad_s)

    return write


def view_sink(view: Any) -> Callable[[EvaluationStep], None]:
    """Streams each step to a live view (`gcs.viz.live.LiveView`, `gcs.foxglove.live.
    FoxgloveLive`; no attitude: the SITL's truth has none). A view with `due()` is asked first
    and skips the step before anything is gathered for it."""
    n = None
    due = getattr(view, "due", None)

    def send(s: EvaluationStep) -> None:
        nonlocal n
        if due is not None and not due():
            return
        n = n or s.derivs.shape[0]
        view.add(
            step=s.step,
            t_s=s.t_s,
            pos_true_m=s.derivs[:, 0, :],
            desired_m=s.desired_m,
            pos_est_m=s.estimate[:, 0, :].T,
            rotor_speed_rad_s=s.rotor_speed_rad_s,
            euler_rad=np.full((n, 3), np.nan),
            pos_var_m2=s.p_diag[:, 0, :].T,
        )

    return send
