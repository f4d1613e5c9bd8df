"""PNG figures in the spirit of the paper's: Figs. 1a, 4, 5, 6, 7, 8, 9, and a safety plot.

Every figure is a pure function of a `SceneInfo` and a `RunSeries` returning a matplotlib
`Figure` built without pyplot (Agg canvas, never a window). `write_figure_set` saves them all;
`write_figures` does the same from an in-memory run. Agents appear by agent id (index + 1);
leaders red, followers blue as in the paper's Fig. 1a.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from gcs.engine import RunResult, RunSeries
from gcs.planning.obstacles import Box, Cylinder
from gcs.viz.errors import VizError
from gcs.viz.inputs import N_LEADERS, SceneInfo, VizInputs, inputs_from_run

LEADER = "tab:red"
FOLLOWER = "tab:blue"
LIMIT = "tab:green"
DPI = 130
#: the paper shows agent 4 (index 3) in Figs. 7 and 8
PAPER_AGENT_INDEX = 3


def _new_figure(width_in: float = 7.0, height_in: float = 5.0) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _agent_color(i: int) -> str:
    return LEADER if i < N_LEADERS else FOLLOWER


#: up to this many agents each gets its own colour and legend entry; beyond, colours come from
#: a colormap by agent id and the legend names the roles (a legend of N entries covers the plot)
MAX_LEGEND_AGENTS = 10


def _agent_colors(n: int) -> list:
    """One colour per agent: the tab10 cycle up to `MAX_LEGEND_AGENTS`, else leaders in reds
    and followers along viridis by agent id."""
    if n <= MAX_LEGEND_AGENTS:
        return [f"C{i}" for i in range(n)]
    reds = colormaps["Reds"](np.linspace(0.55, 0.9, N_LEADERS))
    rest = colormaps["viridis"](np.linspace(0.0, 0.95, n - N_LEADERS))
    return [*reds, *rest]


def _agent_label(i: int, n: int) -> str | None:
    """Agent i's legend label: its own up to `MAX_LEGEND_AGENTS` agents, else one per role."""
    if n <= MAX_LEGEND_AGENTS:
        return f"agent {i + 1}"
    if i == 0:
        return f"leaders 1–{N_LEADERS}"
    if i == N_LEADERS:
        return f"followers {N_LEADERS + 1}–{n} (viridis by id)"
    return None


def _shown_agent(scene: SceneInfo, index: int) -> int:
    return min(index, scene.n_agents - 1)


def _draw_obstacles_xy(
    ax: Any, obstacles: tuple[Box | Cylinder, ...], inflation_m: float = 0.0
) -> None:
    """Obstacles in the x–y plane; with ``inflation_m``, also the outline the planner kept the
    formation point out of (each obstacle grown by that much: rounded corners for a box)."""
    for k, ob in enumerate(obstacles):
        label = "obstacle" if k == 0 else None
        if isinstance(ob, Box):
            (x0, y0, _), (x1, y1, _) = ob.min_m, ob.max_m
            patch = Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.55", alpha=0.6, label=label)
        else:
            patch = Circle(ob.center_xy_m, ob.radius_m, color="0.55", alpha=0.6, label=label)
        ax.add_patch(patch)
        if inflation_m > 0:
            ax.plot(*_grown_outline(ob, inflation_m), ":", color="0.3", lw=1.0,
                    label=f"inflated by {inflation_m:.2f} m" if k == 0 else None)  # fmt: skip


def _grown_outline(ob: Box | Cylinder, r_m: float) -> tuple[np.ndarray, np.ndarray]:
    """x, y of the boundary of the points within ``r_m`` of an obstacle's top view."""
    if isinstance(ob, Cylinder):
        a = np.linspace(0.0, 2 * np.pi, 121)
        cx, cy = ob.center_xy_m
        rr = ob.radius_m + r_m
        return cx + rr * np.cos(a), cy + rr * np.sin(a)
    (x0, y0, _), (x1, y1, _) = ob.min_m, ob.max_m
    xs, ys = [], []
    # a quarter circle around each corner, counter-clockwise from the bottom right
    for (cx, cy), start in (((x1, y0), -np.pi / 2), ((x1, y1), 0.0), ((x0, y1), np.pi / 2),
                            ((x0, y0), np.pi)):  # fmt: skip
        a = np.linspace(start, start + np.pi / 2, 16)
        xs.extend(cx + r_m * np.cos(a))
        ys.extend(cy + r_m * np.sin(a))
    return np.array([*xs, xs[0]]), np.array([*ys, ys[0]])


def sensing_graph_figure(scene: SceneInfo) -> Figure:
    """Fig. 1a: the sensing graph (arrow j → i: follower i measures r_j − r_i), the leaders'
    reference triangle (red dashed) and each follower's α weights, in the reference x–y plane."""
    fig = _new_figure(6.5, 6.0)
    ax = fig.add_subplot()
    ref = scene.ref_xy_m
    tri = ref[[0, 1, 2, 0]]
    ax.plot(tri[:, 0], tri[:, 1], "--", color=LEADER, lw=1.5, label="leaders' reference triangle")
    for r, (i, j) in enumerate(scene.edges):
        ax.annotate(
            "",
            xy=ref[i],
            xytext=ref[j],
            arrowprops={
                "arrowstyle": "-|>",
                "color": FOLLOWER,
                "lw": 1.0,
                "shrinkA": 9,
                "shrinkB": 9,
            },
        )
        if r == 0:
            ax.plot([], [], color=FOLLOWER, label="relative measurement j → i")
    ax.scatter(ref[:N_LEADERS, 0], ref[:N_LEADERS, 1], s=160, c=LEADER, zorder=3, label="leader")
    ax.scatter(
        ref[N_LEADERS:, 0], ref[N_LEADERS:, 1], s=160, c=FOLLOWER, zorder=3, label="follower"
    )
    for i, (x, y) in enumerate(ref):
        ax.text(
            x,
            y,
            str(i + 1),
            color="white",
            ha="center",
            va="center",
            fontsize=8,
            fontweight="bold",
            zorder=4,
        )
    if scene.n_agents <= MAX_LEGEND_AGENTS:  # beyond, they overprint: summary.md lists them
        for f, (x, y) in enumerate(ref[N_LEADERS:]):
            a = scene.alpha[f]
            ax.annotate(
                f"α = ({a[0]:.2f}, {a[1]:.2f}, {a[2]:.2f})",
                (x, y),
                textcoords="offset points",
                xytext=(0, -14),  # below the node's marker (s = 160: ~7 pt radius), clear of it
                ha="center",
                va="top",
                fontsize=7,
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8},
                zorder=5,
            )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(r"$x_{i,0}$ (m)")
    ax.set_ylabel(r"$y_{i,0}$ (m)")
    many = "; α weights: summary.md" if scene.n_agents > MAX_LEGEND_AGENTS else ""
    ax.set_title(f"Sensing graph and reference configuration (cf. Fig. 1a{many})")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def obstacle_map_figure(scene: SceneInfo, series: RunSeries) -> Figure:
    """Fig. 4: obstacles (top view), the waypoints Γ_j and the leaders' planned paths."""
    fig = _new_figure(7.0, 6.0)
    ax = fig.add_subplot()
    _draw_obstacles_xy(ax, scene.obstacles, scene.inflation_radius_m)
    desired = series.pos_desired_m
    for i in range(N_LEADERS):
        ax.plot(
            desired[:, i, 0],
            desired[:, i, 1],
            color=LIMIT,
            lw=1.5,
            label="leaders' planned paths" if i == 0 else None,
        )
        ax.plot(*desired[0, i, :2], "o", color=LEADER, ms=5)
    wp = scene.waypoints_m
    ax.plot(wp[:, 0], wp[:, 1], "o", mfc="none", mec=LEADER, ms=9, mew=1.5,
            label=r"waypoints $\Gamma_j$")  # fmt: skip
    for k, (x, y, _) in enumerate(wp):
        ax.annotate(rf"$\Gamma_{{{k + 1}}}$", (x, y), textcoords="offset points", xytext=(6, 6),
                    fontsize=9)  # fmt: skip
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title("Obstacles and the leaders' planned paths (cf. Fig. 4)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def segment_window(scene: SceneInfo, series: RunSeries, segment: int) -> np.ndarray:
    """Row indices of `series` inside segment `segment` (0-based: Γ_{j+1} → Γ_{j+2})."""
    starts = scene.segment_start_s
    if not 0 <= segment < len(starts) - 1:
        raise VizError(f"segment {segment} is outside 0..{len(starts) - 2} for this plan")
    t = series.t_s
    return np.flatnonzero((t >= starts[segment]) & (t <= starts[segment + 1]))


def segment_trajectories_figure(scene: SceneInfo, series: RunSeries, segment: int = 1) -> Figure:
    """Fig. 5: actual (blue dashed) and desired (green) trajectories on one path segment
    (default Γ2 → Γ3; the first one if the plan has a single segment), top view."""
    seg = min(segment, len(scene.segment_start_s) - 2)
    rows = segment_window(scene, series, seg)
    fig = _new_figure(11.0, 5.5)
    # at the path's scale the two tracks coincide: the error beside them shows how far apart
    ax, ax_err = fig.subplots(1, 2, width_ratios=[1.4, 1.0])
    _segment_errors(ax_err, scene, series, rows)
    if rows.size == 0:
        ax.text(0.5, 0.5, "the run ended before this segment", transform=ax.transAxes, ha="center")
    else:
        true, des = series.pos_true_m[rows], series.pos_desired_m[rows]
        for i in range(scene.n_agents):
            ax.plot(
                des[:, i, 0],
                des[:, i, 1],
                "-",
                color=LIMIT,
                lw=2.0,
                alpha=0.8,
                label="desired" if i == 0 else None,
            )
            ax.plot(
                true[:, i, 0],
                true[:, i, 1],
                "--",
                color=FOLLOWER,
                lw=1.0,
                label="actual" if i == 0 else None,
            )
        for row, style in ((0, ":"), (-1, "-")):
            tri = des[row, [0, 1, 2, 0]]
            ax.plot(
                tri[:, 0],
                tri[:, 1],
                style,
                color=LEADER,
                lw=1.0,
                label="leader triangle (start, end)" if row == 0 else None,
            )
            ax.scatter(
                true[row, :, 0],
                true[row, :, 1],
                c=[_agent_color(i) for i in range(scene.n_agents)],
                s=18,
                zorder=3,
            )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title(
        rf"Actual vs desired trajectories, $\Gamma_{{{seg + 1}}} \to \Gamma_{{{seg + 2}}}$"
        " (cf. Fig. 5)"
    )
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def _segment_errors(ax: Any, scene: SceneInfo, series: RunSeries, rows: np.ndarray) -> None:
    """Fig. 5's second panel: each agent's ‖r − r_d‖ over the segment against δ."""
    n = scene.n_agents
    colors = _agent_colors(n)
    if rows.size:
        t = series.t_s[rows]
        for i in range(n):
            ax.plot(t, series.tracking_error_m[rows, i], lw=0.9, color=colors[i],
                    label=_agent_label(i, n))  # fmt: skip
    ax.axhline(scene.delta_m, color=LIMIT, lw=2.0, ls="--", label=f"δ = {scene.delta_m:g} m")
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("‖r − r_d‖ (m)")
    ax.set_title("Their distance on this segment", fontsize=10)
    ax.legend(loc="best", fontsize=7, ncol=2)
    ax.grid(alpha=0.3)


def moving_rms(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving RMS of x (K, ...) along axis 0 over `window` rows (edges: shorter)."""
    if window < 1:
        raise VizError(f"moving RMS window must be >= 1 row, got {window}")
    sq = np.cumsum(np.concatenate([np.zeros((1, *x.shape[1:])), x**2]), axis=0)
    k = np.arange(x.shape[0])
    lo = np.clip(k - window // 2, 0, x.shape[0])
    hi = np.clip(k + (window + 1) // 2, 0, x.shape[0])
    shape = (-1,) + (1,) * (x.ndim - 1)
    return np.sqrt((sq[hi] - sq[lo]) / (hi - lo).reshape(shape))


def errors_figure(scene: SceneInfo, series: RunSeries, rms_window_s: float = 1.0) -> Figure:
    """Fig. 6: tracking error ‖r_i − r_i,d‖ against δ, and estimation error ‖r̂_i − r_i‖ (raw,
    faint, with its moving RMS over `rms_window_s` on top so the agents stay distinguishable)."""
    fig = _new_figure(8.0, 6.5)
    ax_t, ax_e = fig.subplots(2, 1, sharex=True)
    t = series.t_s
    window = max(1, int(round(rms_window_s / scene.dt_s)))
    rms = moving_rms(series.estimation_error_m, window)
    n = scene.n_agents
    colors = _agent_colors(n)
    for i in range(n):
        color, label = colors[i], _agent_label(i, n)
        ax_t.plot(t, series.tracking_error_m[:, i], lw=0.9, color=color, label=label)
        ax_e.plot(t, series.estimation_error_m[:, i], lw=0.4, color=color, alpha=0.25)
        ax_e.plot(t, rms[:, i], lw=1.2, color=color, label=label)
    ax_t.axhline(scene.delta_m, color=LIMIT, lw=2.0, ls="--", label=f"δ = {scene.delta_m:g} m")
    top = max(scene.delta_m, float(np.nanmax(series.tracking_error_m)))
    ax_t.set_ylim(0.0, 1.35 * top)
    ax_t.set_ylabel("tracking error (m)")
    ax_e.set_ylabel("estimation error (m)")
    ax_e.set_xlabel("t (s)")
    ax_t.set_title("Tracking and estimation errors of all agents (cf. Fig. 6)")
    ax_t.legend(loc="upper left", fontsize=7, ncol=5)
    ax_e.legend(
        loc="upper left",
        fontsize=7,
        ncol=4,
        title=f"moving RMS over {rms_window_s:g} s",
        title_fontsize=7,
    )
    for ax in (ax_t, ax_e):
        ax.grid(alpha=0.3)
    return fig


def fastest_rotor(series: RunSeries) -> tuple[int, int, int]:
    """(agent index, rotor index, step) of the highest rotor speed of the run."""
    w = np.nan_to_num(series.rotor_speed_rad_s, nan=-np.inf)
    k, a, r = np.unravel_index(int(np.argmax(w)), w.shape)
    return int(a), int(r), int(k)


def rotor_speed_figure(
    scene: SceneInfo, series: RunSeries, agent: int | None = None, rotor: int | None = None
) -> Figure:
    """Fig. 7: rotor speed ω_r of one rotor of one agent vs ω_max; by default the agent and
    rotor that reached the run's highest speed, marked with a line at that speed."""
    if rotor is not None and not 0 <= rotor < 4:
        raise VizError(f"rotor index {rotor} is outside 0..3")
    top_a, top_r, top_k = fastest_rotor(series)
    a = top_a if agent is None else _shown_agent(scene, agent)
    rotor = top_r if (agent is None and rotor is None) else (rotor or 0)
    fig = _new_figure(8.0, 4.0)
    ax = fig.add_subplot()
    w = series.rotor_speed_rad_s[:, a, rotor]
    ax.plot(series.t_s, w, color=FOLLOWER, lw=0.9, label=f"ω_r{rotor + 1}, agent {a + 1}")
    if (a, rotor) == (top_a, top_r):
        k = top_k
    else:  # a rotor never heard from (a SITL vehicle lost at once) is all NaN
        k = int(np.argmax(np.nan_to_num(w, nan=-np.inf)))
    ax.axhline(w[k], color=FOLLOWER, lw=0.8, ls=":",
               label=f"its highest: {w[k]:.1f} rad/s at t = {series.t_s[k]:.2f} s")  # fmt: skip
    ax.plot(series.t_s[k], w[k], "o", color=FOLLOWER, ms=5)
    ax.axhline(
        scene.omega_max_rad_s, color=LIMIT, lw=2.0, label=f"ω_max = {scene.omega_max_rad_s:g} rad/s"
    )
    ax.set_xlabel("t (s)")
    ax.set_ylabel("rotor speed (rad/s)")
    ax.set_title(f"Rotor {rotor + 1} speed of agent {a + 1} (cf. Fig. 7)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def attitude_figure(scene: SceneInfo, series: RunSeries, agent: int = PAPER_AGENT_INDEX) -> Figure:
    """Fig. 8: roll φ, pitch θ and yaw ψ of one agent (default agent 4), in degrees."""
    a = _shown_agent(scene, agent)
    fig = _new_figure(8.0, 6.0)
    axes = fig.subplots(3, 1, sharex=True)
    names = ("roll φ (deg)", "pitch θ (deg)", "yaw ψ (deg)")
    for c, (ax, name) in enumerate(zip(axes, names, strict=True)):
        ax.plot(series.t_s, np.degrees(series.euler_rad[:, a, c]), color=FOLLOWER, lw=0.9)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title(f"Attitude of agent {a + 1} (cf. Fig. 8)")
    return fig


def xyz_figure(scene: SceneInfo, series: RunSeries) -> Figure:
    """Fig. 9: x, y, z of every agent over time, with the waypoints Γ_j (red circles) at the
    times the formation point reaches them."""
    fig = _new_figure(8.0, 7.0)
    axes = fig.subplots(3, 1, sharex=True)
    t = series.t_s
    wp, t_wp = scene.waypoints_m, scene.segment_start_s
    reached = t_wp <= t[-1] + 1e-9
    for c, (ax, name) in enumerate(zip(axes, ("x (m)", "y (m)", "z (m)"), strict=True)):
        for i in range(scene.n_agents):
            ax.plot(
                t,
                series.pos_true_m[:, i, c],
                lw=0.8,
                color=_agent_color(i),
                alpha=0.8,
                label=("leaders" if i == 0 else "followers" if i == N_LEADERS else None),
            )
        ax.plot(
            t_wp[reached],
            wp[reached, c],
            "o",
            mfc="none",
            mec="red",
            ms=8,
            mew=1.5,
            label=r"waypoints $\Gamma_j$",
        )
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title("Positions of all agents and the waypoints (cf. Fig. 9)")
    return fig


def safety_figure(scene: SceneInfo, series: RunSeries) -> Figure:
    """The collision certificate σ_min(Q)·d_min against 2(δ + ε) and the actual minimum
    pairwise distance against 2ε; below, the smallest obstacle clearance against ε (a scene
    without obstacles: that panel says so)."""
    fig = _new_figure(8.0, 6.0)
    ax, ax_clear = fig.subplots(2, 1, sharex=True)
    t = series.t_s
    ax.plot(t, series.certificate_m, color=LEADER, lw=1.2, label="σ_min(Q)·d_min")
    ax.plot(t, series.min_separation_m, color=FOLLOWER, lw=0.9, label="min pairwise distance")
    ax.axhline(
        scene.certificate_limit_m,
        color=LIMIT,
        lw=2.0,
        ls="--",
        label=f"2(δ + ε) = {scene.certificate_limit_m:g} m",
    )
    ax.axhline(
        2 * scene.vehicle_radius_m,
        color="0.4",
        lw=1.0,
        ls=":",
        label=f"2ε = {2 * scene.vehicle_radius_m:g} m",
    )
    ax.set_ylabel("distance (m)")
    ax.set_title("Collision certificate, separation and obstacle clearance")
    ax.legend(loc="best", fontsize=8)
    clear = series.obstacle_clearance_m
    if np.isfinite(clear).any():
        ax_clear.plot(t, clear, color="tab:purple", lw=0.9, label="min obstacle clearance")
    else:
        ax_clear.text(0.5, 0.5, "no obstacles", transform=ax_clear.transAxes, ha="center")
    ax_clear.axhline(scene.vehicle_radius_m, color=LIMIT, lw=2.0, ls="--",
                     label=f"ε = {scene.vehicle_radius_m:g} m")  # fmt: skip
    ax_clear.set_ylim(bottom=0.0)
    ax_clear.set_xlabel("t (s)")
    ax_clear.set_ylabel("clearance (m)")
    ax_clear.legend(loc="best", fontsize=8)
    for a in (ax, ax_clear):
        a.grid(alpha=0.3)
    return fig


#: file stem → figure builder; the order is the report's
FIGURES: dict[str, Callable[[SceneInfo, RunSeries], Figure]] = {
    "fig1a_sensing_graph": lambda scene, series: sensing_graph_figure(scene),
    "fig4_obstacle_map": obstacle_map_figure,
    "fig5_segment_trajectories": segment_trajectories_figure,
    "fig6_errors": errors_figure,
    "fig7_rotor_speed": rotor_speed_figure,
    "fig8_attitude": attitude_figure,
    "fig9_xyz": xyz_figure,
    "safety_certificate": safety_figure,
}


def write_figure_set(inputs: VizInputs, out_dir: str | Path) -> dict[str, Path]:
    """Save every figure of `FIGURES` as `<out_dir>/<stem>.png`; returns stem → path."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise VizError(f"figure folder {str(out)!r} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for stem, build in FIGURES.items():
        fig = build(inputs.scene, inputs.series)
        path = out / f"{stem}.png"
        fig.savefig(path, dpi=DPI)
        paths[stem] = path
    return paths


def write_figures(
    result: RunResult, scenario: Any, plan: Any, out_dir: str | Path
) -> dict[str, Path]:
    """Every figure of an in-memory run (recorded with `record=True`) into `out_dir`."""
    return write_figure_set(inputs_from_run(result, scenario, plan), out_dir)
