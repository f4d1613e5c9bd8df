"""`mqs report`: every figure as PNG, plus a short Markdown summary beside the paper's numbers.

The summary's numbers are computed from the run's time series (the same values the safety
monitor saw, step by step), so they equal the run's result; `summary.json` holds them exactly.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gcs.viz.errors import VizError
from gcs.viz.figures import write_figure_set
from gcs.viz.inputs import N_LEADERS, VizInputs

#: what the paper states for its own scenario (section VI); None where it gives no number
PAPER = {
    "n_agents": 8,
    "dt_s": 0.01,
    "delta_m": 0.5,
    "omega_max_rad_s": 750.0,
    "total_time_s": 640.0,
    "noise_sigma": 0.1,
}


@dataclass(frozen=True)
class ReportNumbers:
    """A run's headline numbers (m, s, rad/s); per-agent lists are by agent index."""

    n_agents: int
    dt_s: float
    steps: int
    sim_time_s: float
    total_time_s: float
    t_star_s: float | None
    delta_m: float
    omega_max_rad_s: float
    certificate_limit_m: float
    max_tracking_error_m: list[float]
    max_rotor_speed_rad_s: list[float]
    max_estimation_error_m: list[float]
    rms_estimation_error_m: list[float]
    min_separation_m: float
    min_certificate_m: float
    feasible: bool
    first_violation: str | None
    alpha: list[list[float]]  # per follower, its α weights over the three leaders

    def to_dict(self) -> dict:
        return asdict(self)


def _describe_violation(v: dict | None) -> str | None:
    if v is None:
        return None
    who = f"agent {v['agent_id']}" if v.get("agent_id") else "swarm"
    return (
        f"{v['condition']} violated by {who} at t = {v['t_s']:.2f} s "
        f"(value {v['value']:.6g}, limit {v['limit']:.6g})"
    )


def report_numbers(inputs: VizInputs, t_star_s: float | None = None) -> ReportNumbers:
    """Headline numbers of `inputs`, from its series; feasibility from its result if given,
    else from the two safety conditions on the series."""
    s, scene = inputs.series, inputs.scene
    track_max = s.tracking_error_m.max(axis=0)
    rotor_max = s.rotor_speed_rad_s.max(axis=(0, 2))
    est = s.estimation_error_m
    if inputs.result is not None:
        feasible = bool(inputs.result["feasible"])
        first = _describe_violation(inputs.result.get("first_violation"))
    else:
        feasible = bool(
            np.all(track_max < scene.delta_m) and np.all(rotor_max <= scene.omega_max_rad_s)
        )
        first = None
    return ReportNumbers(
        n_agents=scene.n_agents,
        dt_s=scene.dt_s,
        steps=inputs.n_steps,
        sim_time_s=float(s.t_s[-1]),
        total_time_s=scene.total_time_s,
        t_star_s=t_star_s,
        delta_m=scene.delta_m,
        omega_max_rad_s=scene.omega_max_rad_s,
        certificate_limit_m=scene.certificate_limit_m,
        max_tracking_error_m=track_max.tolist(),
        max_rotor_speed_rad_s=rotor_max.tolist(),
        max_estimation_error_m=est.max(axis=0).tolist(),
        rms_estimation_error_m=np.sqrt(np.mean(est**2, axis=0)).tolist(),
        min_separation_m=float(s.min_separation_m.min()),
        min_certificate_m=float(np.nanmin(s.certificate_m)),
        feasible=feasible,
        first_violation=first,
        alpha=np.asarray(scene.alpha, dtype=float).tolist(),
    )


def _g(x: float | None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return f"{x:.6g}"


def render_summary(numbers: ReportNumbers, figures: dict[str, Path] | None = None) -> str:
    """The Markdown summary: the run's numbers beside the paper's, then the figures."""
    n = numbers
    worst_track = max(n.max_tracking_error_m)
    worst_rotor = max(n.max_rotor_speed_rad_s)
    who_track = int(np.argmax(n.max_tracking_error_m)) + 1
    who_rotor = int(np.argmax(n.max_rotor_speed_rad_s)) + 1
    rows = [
        ("agents N", str(n.n_agents), str(PAPER["n_agents"])),
        ("time step Δt (s)", _g(n.dt_s), _g(PAPER["dt_s"])),
        ("total time T of this run (s)", _g(n.total_time_s), "—"),
        ("T* by bisection (s)", _g(n.t_star_s), _g(PAPER["total_time_s"])),
        ("simulated time (s)", _g(n.sim_time_s), "—"),
        ("δ (m)", _g(n.delta_m), _g(PAPER["delta_m"])),
        (f"max tracking error (m), agent {who_track}", _g(worst_track), "< δ"),
        ("ω_max (rad/s)", _g(n.omega_max_rad_s), _g(PAPER["omega_max_rad_s"])),
        (f"max rotor speed (rad/s), agent {who_rotor}", _g(worst_rotor), "≤ ω_max"),
        ("max estimation error (m)", _g(max(n.max_estimation_error_m)), "—"),
        ("min σ_min(Q)·d_min (m)", _g(n.min_certificate_m), "> 2(δ + ε)"),
        ("2(δ + ε) (m)", _g(n.certificate_limit_m), "—"),
        ("min pairwise distance (m)", _g(n.min_separation_m), "—"),
        ("both safety conditions held", "yes" if n.feasible else "no", "yes"),
    ]
    lines = [
        "# mqs run report",
        "",
        "| quantity | this run | paper |",
        "|---|---|---|",
        *(f"| {a} | {b} | {c} |" for a, b, c in rows),
        "",
    ]
    if n.first_violation:
        lines += [f"First violation: {n.first_violation}.", ""]
    lines += [
        "## Per agent",
        "",
        "| agent | max tracking error (m) | max rotor speed (rad/s) | max estimation error (m) "
        "| RMS estimation error (m) |",
        "|---|---|---|---|---|",
    ]
    for i in range(n.n_agents):
        lines.append(
            f"| {i + 1}{' (leader)' if i < 3 else ''} | {_g(n.max_tracking_error_m[i])} | "
            f"{_g(n.max_rotor_speed_rad_s[i])} | {_g(n.max_estimation_error_m[i])} | "
            f"{_g(n.rms_estimation_error_m[i])} |"
        )
    lines += [
        "",
        "## α weights (each follower's desired position is Σ α_k times leader k's)",
        "",
        "| follower | α1 | α2 | α3 |",
        "|---|---|---|---|",
    ]
    for f, a in enumerate(n.alpha):
        lines.append(f"| {N_LEADERS + f + 1} | {a[0]:.4f} | {a[1]:.4f} | {a[2]:.4f} |")
    lines += [
        "",
        "The paper's T* = 640 s comes from its own scenario (obstacles and waypoints it does not "
        "give); ours is reported beside it, not tuned to it.",
        "",
    ]
    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{stem}]({path.name})" for stem, path in figures.items()]
        lines.append("")
    return "\n".join(lines)


@dataclass(frozen=True)
class ReportFiles:
    """What `write_report` wrote: the figures (stem → path), summary.md and summary.json."""

    figures: dict[str, Path]
    summary_md: Path
    summary_json: Path
    numbers: ReportNumbers


def write_report(
    inputs: VizInputs, out_dir: str | Path, *, t_star_s: float | None = None
) -> ReportFiles:
    """Write every figure, `summary.md` and `summary.json` into `out_dir` (created)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise VizError(f"report folder {str(out)!r} exists and is not a folder")
    figures = write_figure_set(inputs, out)
    numbers = report_numbers(inputs, t_star_s)
    md = out / "summary.md"
    md.write_text(render_summary(numbers, figures), encoding="utf-8")
    js = out / "summary.json"
    js.write_text(json.dumps(numbers.to_dict(), indent=2), encoding="utf-8")
    return ReportFiles(figures, md, js, numbers)
