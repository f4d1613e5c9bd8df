"""A run log (MCAP) as `VizInputs`: the same recording and figures as the in-memory run.

`inputs_from_log(path)` rebuilds the scenario from the logged scenario text
(`gcs.scenario.parse_scenario`), the plan with `plan_path` + `plan_for_time` at the logged T,
and the `RunSeries` from the per-step records (`/fc/estimate`, `/fc/desired`, `/truth/swarm`):
true, desired and estimated positions, rotor speeds and Euler angles are the logged float64
arrays, bit for bit; the certificate is recomputed along the trajectory as the engine does,
and the tracking and estimation errors, smallest separation and obstacle clearance by
`gcs.engine.monitor_block` itself. A log without `/fc/desired` (the SITL fusion center's) gets
the desired positions r_i,d = H S_L along the plan, computed as the engine does. Logs whose
truth record has no Euler angles (older logs, SITL logs) get NaN attitude (`missing_series`
names it, and the report skips the attitude figure).

World frame ENU, SI units; row k of every series is step k (t = k·Δt).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs.engine import RunSeries, monitor_block
from gcs.errors import LogError
from gcs.logbook import topics
from gcs.logbook.encoding import decode_array
from gcs.logbook.reader import LogReader, open_log
from gcs.logbook.replay import logged_run
from gcs.membership import first_hold, held_plan
from gcs.planning.plan import plan_for_time, plan_path
from gcs.planning.trajectory import LeaderTrajectory
from gcs.safety import SafetyMonitor, certificate_margin_m, reference_min_distance_m
from gcs.scenario import Scenario, parse_scenario
from gcs.viz.errors import VizError
from gcs.viz.figures import DPI, FIGURES
from gcs.viz.inputs import VizInputs, scene_from_scenario
from gcs.viz.report import ReportFiles, render_summary, report_numbers, write_report

#: the engine's default monitor block (`run_mission(block_steps=250)`); the per-step values
#: monitor_block writes do not depend on it, only memory does
MONITOR_BLOCK_STEPS = 250
#: series that a log may lack → the figures drawn from them
OPTIONAL_SERIES_FIGURES: dict[str, tuple[str, ...]] = {"euler_rad": ("fig8_attitude",)}
_STEP_TOPICS = (topics.ESTIMATE, topics.DESIRED, topics.TRUTH_SWARM)
#: a SITL fusion center's log has estimates and truth per step but no desired record
_REQUIRED_TOPICS = (topics.ESTIMATE, topics.TRUTH_SWARM)
_WAYPOINT_TOL_M = 1e-9


class LogViewError(VizError):
    """A log cannot be viewed: it lacks the per-step records, or they are inconsistent."""


@dataclass(frozen=True)
class _StepArrays:
    """The per-step arrays of a log, stacked over steps 0..K−1."""

    x: np.ndarray  # (K, 3, 4, N) estimate
    p_diag: np.ndarray  # (K, 3, 4, N)
    desired_m: np.ndarray | None  # (K, N, 3), None if not logged
    derivs: np.ndarray  # (K, N, 4, 3) truth
    rotor_speed_rad_s: np.ndarray  # (K, N, 4)
    euler_rad: np.ndarray | None  # (K, N, 3), None if not logged


def _read_steps(log: LogReader) -> dict[str, list[dict]]:
    """Each per-step topic's records in file order (steps are written in order)."""
    present = set(log.topics())
    missing = [t for t in _REQUIRED_TOPICS if t not in present]
    if missing:
        raise LogViewError(
            f"log {log.path} has no {', '.join(missing)} records: a run log of mqs run holds "
            "the estimate and the truth of every step (a replay's output log has no truth)"
        )
    wanted = [t for t in _STEP_TOPICS if t in present]
    out: dict[str, list[dict]] = {t: [] for t in wanted}
    for topic, _t_log, _t_pub, data in log.raw_messages(wanted):
        try:
            out[topic].append(json.loads(data))
        except ValueError as exc:
            raise LogError(f"log {log.path} is corrupt: a {topic!r} record is not JSON") from exc
    return out


def _stack(log: LogReader, topic: str, recs: list[dict], key: str, shape: tuple) -> np.ndarray:
    arrays = []
    for r in recs:
        if not isinstance(r, dict) or key not in r:
            raise LogViewError(f"log {log.path}: a {topic} record has no {key!r} array")
        a = decode_array(r[key])
        if a.shape != shape:
            raise LogViewError(
                f"log {log.path}: {topic} {key} of step {r.get('step')} has shape {a.shape}, "
                f"expected {shape}"
            )
        arrays.append(a)
    return np.stack(arrays) if arrays else np.zeros((0, *shape))


def _step_arrays(log: LogReader, n: int) -> _StepArrays:
    recs = _read_steps(log)
    for topic, rows in recs.items():
        steps = [r.get("step") if isinstance(r, dict) else None for r in rows]
        bad = next((k for k, s in enumerate(steps) if s != k), None)
        if bad is not None:
            raise LogViewError(
                f"log {log.path}: {topic} record {bad} is for step {steps[bad]!r}, expected "
                f"step {bad} (steps must run 0, 1, 2, … in order)"
            )
    # a log salvaged by `mqs log recover` may end mid-step: keep the steps every topic has
    k = min(len(r) for r in recs.values())
    if k == 0:
        raise LogViewError(f"log {log.path} holds no complete step (estimate and truth)")
    est, tru = recs[topics.ESTIMATE][:k], recs[topics.TRUTH_SWARM][:k]
    des = recs[topics.DESIRED][:k] if topics.DESIRED in recs else None
    has_euler = all(isinstance(r, dict) and "euler_rad" in r for r in tru)
    return _StepArrays(
        x=_stack(log, topics.ESTIMATE, est, "x", (3, 4, n)),
        p_diag=_stack(log, topics.ESTIMATE, est, "p_diag", (3, 4, n)),
        desired_m=None if des is None else _stack(log, topics.DESIRED, des, "pos_m", (n, 3)),
        derivs=_stack(log, topics.TRUTH_SWARM, tru, "derivs", (n, 4, 3)),
        rotor_speed_rad_s=_stack(log, topics.TRUTH_SWARM, tru, "rotor_speed_rad_s", (n, 4)),
        euler_rad=_stack(log, topics.TRUTH_SWARM, tru, "euler_rad", (n, 3)) if has_euler else None,
    )


def _logged_waypoints(log: LogReader) -> np.ndarray | None:
    if topics.PLAN not in log.topics():
        return None
    for rec in log.json(topics.PLAN):
        wp = rec.obj.get("waypoints_m") if isinstance(rec.obj, dict) else None
        if wp is not None:
            try:
                return np.asarray(wp, dtype=float)
            except (TypeError, ValueError):
                raise LogViewError(
                    f"log {log.path}: the /plan waypoints_m {str(wp)[:60]!r} are not an (n, 3) "
                    "array of numbers"
                ) from None
    return None


def _logged_result(log: LogReader) -> dict | None:
    if topics.RUN_RESULT not in log.topics():
        return None
    last = None
    for rec in log.json(topics.RUN_RESULT):
        last = rec.obj
    # the report reads `feasible` and `first_violation` from it
    if not isinstance(last, dict) or not isinstance(last.get("feasible"), bool):
        raise LogViewError(
            f"log {log.path}: its {topics.RUN_RESULT} record has no feasible true/false "
            f"(got {str(last)[:60]!r})"
        )
    fv = last.get("first_violation")
    if fv is not None and not (
        isinstance(fv, dict) and {"condition", "t_s", "value", "limit"} <= fv.keys()
    ):
        raise LogViewError(f"log {log.path}: its first_violation {str(fv)[:60]!r} is malformed")
    return last


def _series_from_steps(
    scenario: Scenario,
    trajectory: LeaderTrajectory,
    arrays: _StepArrays,
    dt_s: float,
    n_steps: int,
    hold: int | None = None,
) -> RunSeries:
    """The `RunSeries` of logged steps, the derived columns computed as the engine does;
    `hold`: the step a lost leader put the formation on hold (`gcs.membership.first_hold`)."""
    k, n = arrays.x.shape[0], scenario.n_agents
    # the plan's time of each step: the run's own, slowed by a "hold" from its step on
    plan_t = np.arange(max(n_steps, k)) * dt_s
    if hold is not None and hold + 1 < len(plan_t):
        plan_t[hold + 1 :] = held_plan(
            trajectory, hold, len(plan_t), dt_s, scenario.membership.hold_stop_s
        )[1]
    series = RunSeries.allocate(k, n)
    series.t_s[:] = np.arange(k) * dt_s
    series.pos_true_m[:] = arrays.derivs[:, :, 0, :]
    if arrays.desired_m is not None:
        series.pos_desired_m[:] = arrays.desired_m
    else:  # r_i,d = H S_L along the plan, computed as the engine does (`run_mission`)
        h = np.asarray(scenario.formation.H)
        lead = trajectory.leader_reference_many(plan_t[:k])[:, :, 0, :]  # (a hold: warped)
        series.pos_desired_m[:] = np.einsum("nl,kal->kna", h, lead)
    series.pos_est_m[:] = arrays.x[:, :, 0, :].transpose(0, 2, 1)
    series.rotor_speed_rad_s[:] = arrays.rotor_speed_rad_s
    series.euler_rad[:] = np.nan if arrays.euler_rad is None else arrays.euler_rad
    d_min = reference_min_distance_m(scenario.ref_xy_m)
    series.certificate_m[:] = certificate_margin_m(
        trajectory.q_derivatives_many(plan_t[:k])[:, 0], d_min
    )
    monitor = SafetyMonitor.for_scenario(scenario, d_min, trajectory.total_time_s)
    # The log keeps rotor speeds, not their squares, nor the controller's singularity flags:
    # the monitor's verdict is the logged result's, only its per-step columns are used here.
    w2 = arrays.rotor_speed_rad_s**2
    singular = np.zeros((k, n), dtype=bool)
    for a in range(0, k, MONITOR_BLOCK_STEPS):
        monitor_block(scenario, monitor, series, w2, singular, a, min(a + MONITOR_BLOCK_STEPS, k))
    return series


def inputs_from_log(path: str | Path) -> VizInputs:
    """`VizInputs` of the run logged in the MCAP file `path` (see the module docstring).

    Raises `LogError` (a file that is not a complete mqs log, missing run metadata) or
    `LogViewError` (no per-step records, inconsistent records), each one line naming the file.
    """
    with open_log(path) as log:
        run = logged_run(log)
        scenario = parse_scenario(run.scenario_text, f"{log.path} (logged scenario)")
        if scenario.dt_s != run.dt_s:
            raise LogViewError(
                f"log {log.path}: plan dt_s {run.dt_s!r} differs from its scenario's dt_s "
                f"{scenario.dt_s!r}"
            )
        arrays = _step_arrays(log, scenario.n_agents)
        logged_wp = _logged_waypoints(log)
        result = _logged_result(log)
    path_plan = plan_path(scenario)
    wp = np.asarray(path_plan.waypoints_m, dtype=float)
    if logged_wp is not None and (
        logged_wp.shape != wp.shape or not np.allclose(logged_wp, wp, rtol=0, atol=_WAYPOINT_TOL_M)
    ):
        raise LogViewError(
            f"log {path}: its waypoints ({len(logged_wp)}) differ from the logged scenario's "
            f"plan ({len(wp)}): the planner has changed since the log was written, so its "
            "trajectory and certificate cannot be rebuilt"
        )
    trajectory = plan_for_time(path_plan, scenario, run.total_time_s).trajectory
    series = _series_from_steps(
        scenario, trajectory, arrays, run.dt_s, max(run.n_steps, arrays.x.shape[0]),
        first_hold((result or {}).get("changes", [])),
    )  # fmt: skip
    scene = scene_from_scenario(scenario, wp, run.total_time_s)
    pos_std_m = np.sqrt(np.maximum(arrays.p_diag[:, :, 0, :].transpose(0, 2, 1), 0.0))
    return VizInputs(scene, series, pos_std_m=pos_std_m, result=result)


def missing_series(inputs: VizInputs) -> tuple[str, ...]:
    """Names of the optional series (`OPTIONAL_SERIES_FIGURES`) that the log did not hold
    (all NaN), e.g. `("euler_rad",)` for a log written before Euler angles were logged."""
    return tuple(
        name
        for name in OPTIONAL_SERIES_FIGURES
        if bool(np.all(np.isnan(getattr(inputs.series, name))))
    )


def skipped_figures(inputs: VizInputs) -> dict[str, str]:
    """Figure stem → why it cannot be drawn from `inputs` (its series was not logged)."""
    out: dict[str, str] = {}
    for name in missing_series(inputs):
        for stem in OPTIONAL_SERIES_FIGURES[name]:
            out[stem] = f"the log has no {name} (older logs and SITL logs do not carry it)"
    return out


def write_log_report(
    inputs: VizInputs, out_dir: str | Path, *, t_star_s: float | None = None
) -> tuple[ReportFiles, dict[str, str]]:
    """`write_report` for inputs read from a log: every figure whose series the log holds,
    `summary.md` (with a note per skipped figure) and `summary.json`; also returns the
    skipped figures (stem → why)."""
    skipped = skipped_figures(inputs)
    if not skipped:
        return write_report(inputs, out_dir, t_star_s=t_star_s), {}
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise VizError(f"report folder {str(out)!r} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    figures: dict[str, Path] = {}
    for stem, build in FIGURES.items():
        if stem in skipped:
            continue
        fig = build(inputs.scene, inputs.series)
        figures[stem] = out / f"{stem}.png"
        fig.savefig(figures[stem], dpi=DPI)
    numbers = report_numbers(inputs, t_star_s)
    notes = "".join(f"Figure {stem} is not drawn: {why}.\n\n" for stem, why in skipped.items())
    md = out / "summary.md"
    md.write_text(render_summary(numbers, figures) + "\n" + notes, encoding="utf-8")
    js = out / "summary.json"
    js.write_text(json.dumps(numbers.to_dict(), indent=2), encoding="utf-8")
    return ReportFiles(figures, md, js, numbers), skipped
