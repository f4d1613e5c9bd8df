"""A run's time series as Rerun columns: one `send_columns` call per entity, never per step.

`send_series` sends rows k = step0 … step0 + K − 1 of a `RunSeries` (a whole run, or the
latest block of a live run); the 3-D content is thinned to every `scene_stride_steps`-th step
and the trails to every `trail_stride_steps`-th step, both counted on the global step index
so that blocks and a whole run give the same rows. `log_static_scene` logs what never changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import rerun as rr
from rerun.components import LineStrip3DBatch

from gcs.engine import RunSeries
from gcs.planning.obstacles import Box, Cylinder
from gcs.viz import entities as ent
from gcs.viz.errors import VizError
from gcs.viz.inputs import N_LEADERS, SceneInfo
from gcs.viz.palette import (
    ESTIMATE_RGB,
    FOLLOWER_RGB,
    GRAPH_RGB,
    LEADER_RGB,
    LIMIT_RGB,
    OBSTACLE_RGBA,
    ROTOR_SHADES,
    agent_rgb,
    role_colors,
)


@dataclass(frozen=True)
class ViewOptions:
    """How densely the recording samples the run.

    scene_stride_steps: 3-D positions, ellipsoids, triangle and graph every n-th step;
    trail_stride_steps: trail points (and trail rows) every n-th step; trail_window_s: how far
    back a trail reaches (s); ellipsoid_sigmas: ellipsoid half-size in posterior σ (2 → ~2σ
    box per axis); agent_radius_m: drawn radius of a quadcopter.
    """

    scene_stride_steps: int = 5
    trail_stride_steps: int = 25
    trail_window_s: float = 15.0
    ellipsoid_sigmas: float = 2.0
    agent_radius_m: float = 0.2

    def __post_init__(self) -> None:
        for name in ("scene_stride_steps", "trail_stride_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise VizError(f"view option {name} must be an integer >= 1, got {v!r}")
        for name in ("trail_window_s", "ellipsoid_sigmas", "agent_radius_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise VizError(f"view option {name} must be finite and > 0, got {v!r}")

    def trail_window_rows(self, dt_s: float) -> int:
        """Points per trail: trail_window_s at one point every trail_stride_steps steps."""
        return max(1, int(round(self.trail_window_s / (self.trail_stride_steps * dt_s))))


def _shade(rgb: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    r, g, b = rgb
    return (int(r * f), int(g * f), int(b * f))


def _indexes(steps: np.ndarray, t_s: np.ndarray) -> list[rr.TimeColumn]:
    # Whole nanoseconds, rounded: k·Δt as a float would otherwise truncate to k·Δt − 1 ns.
    t_ns = np.round(np.asarray(t_s, dtype=float) * 1e9).astype("timedelta64[ns]")
    return [rr.TimeColumn(ent.STEP, sequence=steps), rr.TimeColumn(ent.SIM_TIME, duration=t_ns)]


def log_static_scene(
    rec: rr.RecordingStream,
    scene: SceneInfo,
    leader_paths_m: np.ndarray | None = None,
    options: ViewOptions | None = None,
) -> None:
    """Obstacles, waypoints, planned leader paths (M, 3, 3) if given, and the appearance
    (colours, labels, series names) of every temporal entity; all static."""
    opt = options or ViewOptions()
    n = scene.n_agents
    rec.log(ent.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    boxes = [ob for ob in scene.obstacles if isinstance(ob, Box)]
    cylinders = [ob for ob in scene.obstacles if isinstance(ob, Cylinder)]
    if boxes:
        lo = np.array([b.min_m for b in boxes], dtype=float)
        hi = np.array([b.max_m for b in boxes], dtype=float)
        rec.log(
            ent.OBSTACLES_BOXES,
            rr.Boxes3D(
                centers=(lo + hi) / 2,
                half_sizes=(hi - lo) / 2,
                colors=[OBSTACLE_RGBA],
                fill_mode="solid",
                labels=[b.name or f"box {k + 1}" for k, b in enumerate(boxes)],
            ),
            static=True,
        )
    if cylinders:
        rec.log(
            ent.OBSTACLES_CYLINDERS,
            rr.Cylinders3D(
                centers=[(*c.center_xy_m, (c.z_min_m + c.z_max_m) / 2) for c in cylinders],
                lengths=[c.z_max_m - c.z_min_m for c in cylinders],
                radii=[c.radius_m for c in cylinders],
                colors=[OBSTACLE_RGBA],
                fill_mode="solid",
                labels=[c.name or f"cylinder {k + 1}" for k, c in enumerate(cylinders)],
            ),
            static=True,
        )
    wp = scene.waypoints_m
    rec.log(
        ent.WAYPOINTS,
        rr.Points3D(
            wp,
            radii=0.3,
            colors=[LEADER_RGB],
            labels=[f"Γ{k + 1}" for k in range(len(wp))],
        ),
        static=True,
    )
    if leader_paths_m is not None:
        paths = np.asarray(leader_paths_m, dtype=float)
        if paths.ndim != 3 or paths.shape[1:] != (N_LEADERS, 3):
            raise VizError(f"leader_paths_m must have shape (M, 3, 3), got {paths.shape}")
        rec.log(
            ent.LEADER_PATHS,
            rr.LineStrips3D(
                [paths[:, i] for i in range(N_LEADERS)],
                colors=[LIMIT_RGB],
                radii=0.05,
                labels=[f"leader {i + 1} plan" for i in range(N_LEADERS)],
            ),
            static=True,
        )
    labels = [str(i + 1) for i in range(n)]
    colors = role_colors(n)
    rec.log(
        ent.AGENTS_TRUE,
        rr.Points3D.from_fields(radii=opt.agent_radius_m, colors=colors, labels=labels),
        static=True,
    )
    rec.log(
        ent.AGENTS_ESTIMATE,
        rr.Points3D.from_fields(radii=opt.agent_radius_m / 2, colors=[ESTIMATE_RGB]),
        static=True,
    )
    rec.log(
        ent.AGENTS_COVARIANCE,
        rr.Ellipsoids3D.from_fields(colors=[(*ESTIMATE_RGB, 90)], fill_mode="solid"),
        static=True,
    )
    rec.log(
        ent.LEADER_TRIANGLE,
        rr.LineStrips3D.from_fields(colors=[LEADER_RGB], radii=0.04),
        static=True,
    )
    rec.log(ent.TRAILS, rr.LineStrips3D.from_fields(colors=colors, radii=0.03), static=True)
    rec.log(
        ent.SENSING_GRAPH, rr.Arrows3D.from_fields(colors=[GRAPH_RGB], radii=0.025), static=True
    )

    for i in range(n):
        rgb = agent_rgb(i)
        for group in (ent.TRACKING, ent.ESTIMATION):
            rec.log(
                ent.agent_entity(group, i),
                rr.SeriesLines(colors=[rgb], names=[f"agent {i + 1}"]),
                static=True,
            )
        rec.log(
            ent.agent_entity(ent.ROTORS, i),
            rr.SeriesLines(
                colors=[_shade(rgb, f) for f in ROTOR_SHADES],
                names=[f"agent {i + 1} rotor {j + 1}" for j in range(4)],
            ),
            static=True,
        )
        rec.log(
            ent.agent_entity(ent.ATTITUDE, i),
            rr.SeriesLines(
                colors=[_shade(rgb, f) for f in ROTOR_SHADES[:3]],
                names=[f"agent {i + 1} {a}" for a in ("roll φ", "pitch θ", "yaw ψ")],
            ),
            static=True,
        )
    limit = rr.SeriesLines(colors=[LIMIT_RGB], widths=[2.5], names=["δ"])
    rec.log(ent.DELTA, limit, static=True)
    rec.log(
        ent.OMEGA_MAX,
        rr.SeriesLines(colors=[LIMIT_RGB], widths=[2.5], names=["ω_max"]),
        static=True,
    )
    rec.log(
        ent.CERTIFICATE_LIMIT,
        rr.SeriesLines(colors=[LIMIT_RGB], widths=[2.5], names=["2(δ + ε)"]),
        static=True,
    )
    rec.log(
        ent.CERTIFICATE_VALUE,
        rr.SeriesLines(colors=[LEADER_RGB], names=["σ_min(Q)·d_min"]),
        static=True,
    )
    rec.log(
        ent.MIN_SEPARATION,
        rr.SeriesLines(colors=[FOLLOWER_RGB], names=["min pairwise distance"]),
        static=True,
    )


def strips_array(points_m: np.ndarray, lengths: np.ndarray) -> pa.Array:
    """Polylines as one Arrow `LineStrip3D` array: strip s is the next lengths[s] rows of
    points_m (P, 3). Built in one go; rerun would otherwise convert strip by strip."""
    lengths = np.asarray(lengths, dtype=np.int64)
    pts = np.ascontiguousarray(points_m, dtype=np.float32).reshape(-1)
    if lengths.sum() * 3 != pts.size:
        raise VizError(f"strip lengths sum to {lengths.sum()} but there are {pts.size // 3} points")
    list_type = LineStrip3DBatch._ARROW_DATATYPE
    values = pa.FixedSizeListArray.from_arrays(pa.array(pts), type=list_type.value_type)
    offsets = pa.array(np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32))
    return pa.ListArray.from_arrays(offsets, values, type=list_type)


def trail_strips(history_m: np.ndarray, n_new: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Trail polylines for the last `n_new` rows of `history_m` (M, N, 3).

    Row m gets, for each agent, the points history_m[max(0, m − window + 1) : m + 1]. Returns
    the points (P, 3) and the strip lengths (n_new·N,), row-major (row, agent).
    """
    m_total, n, _ = history_m.shape
    if not 0 <= n_new <= m_total:
        raise VizError(f"trail n_new must be in 0..{m_total}, got {n_new}")
    points, lengths = [], []
    for m in range(m_total - n_new, m_total):
        block = history_m[max(0, m - window + 1) : m + 1]  # (L, N, 3)
        points.append(block.transpose(1, 0, 2).reshape(-1, 3))
        lengths.append(np.full(n, block.shape[0]))
    if not points:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(points), np.concatenate(lengths)


def _limit_rows(
    rec: rr.RecordingStream, entity: str, steps: np.ndarray, t_s: np.ndarray, value: float
) -> None:
    # A constant drawn as a line: its first and last rows are enough.
    ends = np.array([0, len(steps) - 1]) if len(steps) > 1 else np.array([0])
    rec.send_columns(
        entity,
        indexes=_indexes(steps[ends], t_s[ends]),
        columns=rr.Scalars.columns(scalars=np.full(len(ends), value)),
    )


def send_series(
    rec: rr.RecordingStream,
    scene: SceneInfo,
    series: RunSeries,
    *,
    step0: int = 0,
    pos_std_m: np.ndarray | None = None,
    trail_history_m: np.ndarray | None = None,
    options: ViewOptions | None = None,
) -> None:
    """Send rows step0 … step0 + K − 1 of `series` (K rows) as columns.

    pos_std_m (K, N, 3): posterior σ of the position estimates, for the ellipsoids (omitted
    when None). trail_history_m (M, N, 3): true positions at every `trail_stride_steps`-th
    global step *before* step0 (live runs; None for a whole run from step 0).
    """
    opt = options or ViewOptions()
    n = scene.n_agents
    k_rows = int(series.t_s.shape[0])
    steps = step0 + np.arange(k_rows, dtype=np.int64)
    t_s = np.asarray(series.t_s, dtype=float)
    idx = _indexes(steps, t_s)

    for i in range(n):
        rec.send_columns(
            ent.agent_entity(ent.TRACKING, i),
            indexes=idx,
            columns=rr.Scalars.columns(scalars=series.tracking_error_m[:, i]),
        )
        rec.send_columns(
            ent.agent_entity(ent.ESTIMATION, i),
            indexes=idx,
            columns=rr.Scalars.columns(scalars=series.estimation_error_m[:, i]),
        )
        rec.send_columns(
            ent.agent_entity(ent.ROTORS, i),
            indexes=idx,
            columns=rr.Scalars.columns(scalars=series.rotor_speed_rad_s[:, i, :]),
        )
        rec.send_columns(
            ent.agent_entity(ent.ATTITUDE, i),
            indexes=idx,
            columns=rr.Scalars.columns(scalars=np.degrees(series.euler_rad[:, i, :])),
        )
    rec.send_columns(
        ent.CERTIFICATE_VALUE, indexes=idx, columns=rr.Scalars.columns(scalars=series.certificate_m)
    )
    rec.send_columns(
        ent.MIN_SEPARATION,
        indexes=idx,
        columns=rr.Scalars.columns(scalars=series.min_separation_m),
    )
    _limit_rows(rec, ent.DELTA, steps, t_s, scene.delta_m)
    _limit_rows(rec, ent.OMEGA_MAX, steps, t_s, scene.omega_max_rad_s)
    _limit_rows(rec, ent.CERTIFICATE_LIMIT, steps, t_s, scene.certificate_limit_m)

    sel = np.flatnonzero(steps % opt.scene_stride_steps == 0)
    if sel.size:
        s_idx = _indexes(steps[sel], t_s[sel])
        per_row = [n] * sel.size
        true = series.pos_true_m[sel]
        est = series.pos_est_m[sel]
        rec.send_columns(
            ent.AGENTS_TRUE,
            indexes=s_idx,
            columns=rr.Points3D.columns(positions=true.reshape(-1, 3)).partition(per_row),
        )
        rec.send_columns(
            ent.AGENTS_ESTIMATE,
            indexes=s_idx,
            columns=rr.Points3D.columns(positions=est.reshape(-1, 3)).partition(per_row),
        )
        if pos_std_m is not None:
            half = opt.ellipsoid_sigmas * np.asarray(pos_std_m)[sel]
            rec.send_columns(
                ent.AGENTS_COVARIANCE,
                indexes=s_idx,
                columns=rr.Ellipsoids3D.columns(
                    centers=est.reshape(-1, 3), half_sizes=half.reshape(-1, 3)
                ).partition(per_row),
            )
        tri = series.pos_desired_m[sel][:, [0, 1, 2, 0], :]
        rec.send_columns(
            ent.LEADER_TRIANGLE,
            indexes=s_idx,
            columns=rr.LineStrips3D.columns(
                strips=strips_array(tri.reshape(-1, 3), np.full(sel.size, 4))
            ).partition([1] * sel.size),
        )
        if scene.edges:
            fol = np.array([i for i, _ in scene.edges])
            nbr = np.array([j for _, j in scene.edges])
            origins = true[:, nbr, :]
            vectors = true[:, fol, :] - origins
            rec.send_columns(
                ent.SENSING_GRAPH,
                indexes=s_idx,
                columns=rr.Arrows3D.columns(
                    origins=origins.reshape(-1, 3), vectors=vectors.reshape(-1, 3)
                ).partition([len(scene.edges)] * sel.size),
            )

    tsel = np.flatnonzero(steps % opt.trail_stride_steps == 0)
    if tsel.size:
        new = series.pos_true_m[tsel]
        hist = new if trail_history_m is None else np.concatenate([trail_history_m, new])
        points, lengths = trail_strips(hist, tsel.size, opt.trail_window_rows(scene.dt_s))
        rec.send_columns(
            ent.TRAILS,
            indexes=_indexes(steps[tsel], t_s[tsel]),
            columns=rr.LineStrips3D.columns(strips=strips_array(points, lengths)).partition(
                [n] * tsel.size
            ),
        )
