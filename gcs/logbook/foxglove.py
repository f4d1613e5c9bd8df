"""A run's Foxglove topics, written by the log writer from the step records it already gets.

`RunLog.scene` sends the static scene once; the writer then draws every estimate record and
every swarm (truth) record of a decoded step (≤ 30 Hz of sim time, `runlog.decode_due`) with
`gcs.foxglove.scene`, and joins the two records of a step into its metrics record. Everything
is computed here, in the writer, off the fusion center's step, for both engines alike.
"""

from __future__ import annotations

import numpy as np

from gcs.foxglove.scene import (
    METRICS_SCHEMA_BYTES,
    FoxgloveScene,
    estimate_messages,
    metrics_record,
    static_messages,
    truth_messages,
)
from gcs.logbook import topics
from gcs.logbook.writer import Logbook

_KEEP_PENDING = 64  # steps whose other half has not come (yet): the oldest are dropped


class FoxgloveLog:
    """Draws a run into `lb`'s Foxglove topics (topics.FOXGLOVE_*)."""

    def __init__(self, lb: Logbook, scene: FoxgloveScene, t_wall_ns: int) -> None:
        self.lb = lb
        self.scene = scene
        for topic, msg in static_messages(scene):
            lb.message(topic, msg, 0, t_wall_ns)
        self._est: dict[int, np.ndarray] = {}
        self._truth: dict[int, tuple] = {}

    def estimate(
        self, step: int, t_ns: int, t_wall_ns: int, x: np.ndarray, p_diag: np.ndarray
    ) -> None:
        """A decoded step's estimate `x` (3, 4, N) and covariance diagonal (3, 4, N)."""
        pos_est = x[:, 0, :].T
        for topic, msg in estimate_messages(t_ns, pos_est, p_diag[:, 0, :].T):
            self.lb.message(topic, msg, t_ns, t_wall_ns)
        truth = self._truth.pop(step, None)
        if truth is None:
            self._est[step] = pos_est
            _trim(self._est)
        else:
            self._metrics(step, t_ns, t_wall_ns, pos_est, *truth)

    def swarm(
        self,
        step: int,
        t_ns: int,
        t_wall_ns: int,
        pos_m: np.ndarray,
        desired_m: np.ndarray,
        rotor_speed_rad_s: np.ndarray,
        euler_rad: np.ndarray | None,
        min_separation_m: float,
    ) -> None:
        """A decoded step's truth (N, 3), desired positions (N, 3), rotor speeds (N, 4),
        attitudes (N, 3) or None, and the smallest pairwise distance (the safety record's)."""
        for topic, msg in truth_messages(self.scene, t_ns, pos_m, desired_m, euler_rad):
            self.lb.message(topic, msg, t_ns, t_wall_ns)
        truth = (pos_m, desired_m, rotor_speed_rad_s, min_separation_m)
        pos_est = self._est.pop(step, None)
        if pos_est is None:
            self._truth[step] = truth
            _trim(self._truth)
        else:
            self._metrics(step, t_ns, t_wall_ns, pos_est, *truth)

    def _metrics(self, step, t_ns, t_wall_ns, pos_est, pos, desired, rotor, sep) -> None:
        rec = metrics_record(self.scene, step, t_ns * 1e-9, pos, desired, pos_est, rotor, sep)
        self.lb.json(
            topics.FOXGLOVE_METRICS,
            "mqs.FoxgloveMetrics",
            rec,
            t_ns,
            t_wall_ns,
            schema=METRICS_SCHEMA_BYTES,
        )


def _trim(pending: dict) -> None:
    while len(pending) > _KEEP_PENDING:
        del pending[min(pending)]
