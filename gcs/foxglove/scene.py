"""A run drawn in Foxglove's 3D panel, with the SDK's typed messages (`foxglove.messages`).

One set of builders for the log (written by the log writer from a step's records) and for the
live server (`gcs.foxglove.live`): the same topics, the same messages.

Frames: `world` is ENU (conventions.md), `ned` its north-east-down twin at the same origin (the
wire's frame), `agent<id>` each quadcopter's body frame (forward-left-up) from its true position
and 3-2-1 Euler angles. Times: every message's timestamp is the sim time (the log time).

Per step (at the log's decoded cadence, ≤ 30 Hz of sim time; live, ≤ 30 Hz of wall time):
agents as spheres of radius ε with labels (leaders L1–L3 red, followers F4… blue), the
estimates as 2σ ellipsoids, the desired formation as δ-spheres around each desired position
with the leaders' triangle, the transforms, true and estimated `PosesInFrame`, and a JSON record
of the plotted metrics. Once, at the start: obstacles, the leaders' planned paths, Γ_j.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
from foxglove import messages as fm
from scipy.spatial.transform import Rotation

from estimator.formation import N_LEADERS, leader_matrix
from gcs.logbook import topics
from gcs.planning.obstacles import Box, Cylinder
from gcs.viz import palette

WORLD = "world"
NED = "ned"
ESTIMATE_SIGMAS = 2.0  # ellipsoid half-size in posterior σ, as the Rerun view draws it
LABEL_RISE_M = 0.6  # labels float this far above their agent
MIN_AGENT_RADIUS_M = 0.05  # an agent is drawn no smaller, even with ε = 0
_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
# world → ned: x_ned = north = y_enu, y_ned = east = x_enu, z_ned = −z_enu, i.e. a half turn
# about (1, 1, 0)/√2
_ENU_TO_NED = fm.Quaternion(x=math.sqrt(0.5), y=math.sqrt(0.5), z=0.0, w=0.0)

Message = Any  # a `foxglove.messages` message (each has encode() and get_schema())


def agent_frame(index: int) -> str:
    """The body frame of agent `index` (0-based): `agent<id>`."""
    return f"agent{index + 1}"


def agent_label(index: int) -> str:
    """L1–L3 for the leaders, F4… for the followers (agent ids, conventions.md)."""
    return f"{'L' if index < N_LEADERS else 'F'}{index + 1}"


@dataclass(frozen=True, eq=False)
class FoxgloveScene:
    """What the drawing needs of a run's static scene, taken by `foxglove_scene` from the
    `gcs.viz.inputs.SceneInfo` the Rerun view draws: reference configuration (N, 2),
    obstacles, Γ_j (n, 3), the leaders' planned paths (M, 3 leaders, 3), δ, ω_max, ε, and the
    reference's smallest distance d_min. Plain arrays, so that it crosses to the log writer's
    process cheaply."""

    ref_xy_m: np.ndarray
    obstacles: tuple[Box | Cylinder, ...]
    waypoints_m: np.ndarray
    leader_paths_m: np.ndarray
    delta_m: float
    omega_max_rad_s: float
    vehicle_radius_m: float
    d_min_m: float

    @property
    def n_agents(self) -> int:
        return int(self.ref_xy_m.shape[0])

    @property
    def certificate_limit_m(self) -> float:
        """2(δ + ε): σ_min(Q)·d_min must stay above it."""
        return 2.0 * (self.delta_m + self.vehicle_radius_m)


def foxglove_scene(scenario: Any, trajectory: Any) -> FoxgloveScene:
    """The `FoxgloveScene` of a scenario flown along `trajectory` (a `LeaderTrajectory`): its
    `SceneInfo` (as the Rerun view has it) and the leaders' planned paths."""
    from gcs.viz.inputs import scene_from_scenario

    scene = scene_from_scenario(scenario, trajectory.waypoints_m, trajectory.total_time_s)
    return FoxgloveScene(
        ref_xy_m=np.asarray(scene.ref_xy_m, dtype=float),
        obstacles=tuple(scene.obstacles),
        waypoints_m=np.asarray(scene.waypoints_m, dtype=float),
        leader_paths_m=trajectory.leader_paths_m(),
        delta_m=float(scene.delta_m),
        omega_max_rad_s=float(scene.omega_max_rad_s),
        vehicle_radius_m=float(scene.vehicle_radius_m),
        d_min_m=float(scene.d_min_m),
    )


def certificate_from_leaders_m(scene: FoxgloveScene, leaders_m: np.ndarray) -> float:
    """σ_min(Q)·d_min of the homogeneous map that puts the leaders at `leaders_m` (3 leaders,
    3 axes): eq. (2) gives [Q[:, :2] | d] = P_L · M⁻¹ with M the leader matrix, so the
    certificate follows the formation flown (a held plan too), not only the nominal one."""
    p = np.asarray(leaders_m, dtype=float).T  # (axis, leader)
    qd = np.linalg.solve(leader_matrix(scene.ref_xy_m).T, p.T).T  # P M⁻¹ without the inverse
    return float(np.linalg.svd(qd[:, :2], compute_uv=False)[-1] * scene.d_min_m)


def _time(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=int(t_ns) // 1_000_000_000, nsec=int(t_ns) % 1_000_000_000)


def _color(rgb: tuple[int, ...], alpha: float = 1.0) -> fm.Color:
    a = rgb[3] / 255.0 if len(rgb) == 4 else alpha
    return fm.Color(r=rgb[0] / 255.0, g=rgb[1] / 255.0, b=rgb[2] / 255.0, a=a)


def _vec(v: Any) -> fm.Vector3:
    x, y, z = v
    return fm.Vector3(x=float(x), y=float(y), z=float(z))


def _point(v: Any) -> fm.Point3:
    return fm.Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _pose(v: Any, q: fm.Quaternion = _IDENTITY) -> fm.Pose:
    return fm.Pose(position=_vec(v), orientation=q)


def _role_color(index: int, alpha: float = 1.0) -> fm.Color:
    return _color(palette.LEADER_RGB if index < N_LEADERS else palette.FOLLOWER_RGB, alpha)


def body_quaternions(euler_rad: np.ndarray | None, n: int) -> list[fm.Quaternion]:
    """Each agent's attitude (N, 3) φ θ ψ (3-2-1: R = Rz(ψ)·Ry(θ)·Rx(φ), body FLU to ENU) as
    quaternions; identity where it is unknown (None or NaN: the SITL's truth has none)."""
    if euler_rad is None:
        return [_IDENTITY] * n
    eul = np.asarray(euler_rad, dtype=float)
    out = [_IDENTITY] * n
    known = np.isfinite(eul).all(axis=1)
    if known.any():
        quat = Rotation.from_euler("ZYX", eul[known][:, ::-1]).as_quat()  # (x, y, z, w)
        for i, q in zip(np.flatnonzero(known), quat, strict=True):
            out[i] = fm.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
    return out


def _clear(t: fm.Timestamp) -> list[fm.SceneEntityDeletion]:
    # every step redraws the whole topic: an agent lost since (NaN row) disappears with it
    return [fm.SceneEntityDeletion(timestamp=t, type=fm.SceneEntityDeletionType.All, id="")]


def static_messages(scene: FoxgloveScene, t_ns: int = 0) -> list[tuple[str, Message]]:
    """What never changes: obstacles (boxes and vertical cylinders) and the plan (the leaders'
    planned paths and the waypoints Γ_j), as (topic, message)."""
    t = _time(t_ns)
    grey = _color(palette.OBSTACLE_RGBA)
    cubes, cylinders, texts = [], [], []
    for k, ob in enumerate(scene.obstacles):
        if isinstance(ob, Box):
            lo, hi = np.asarray(ob.min_m, float), np.asarray(ob.max_m, float)
            centre, top = (lo + hi) / 2, hi[2]
            cubes.append(fm.CubePrimitive(pose=_pose(centre), size=_vec(hi - lo), color=grey))
        else:
            z0, z1 = ob.z_min_m, ob.z_max_m
            centre = np.array([*ob.center_xy_m, (z0 + z1) / 2])
            d = 2 * ob.radius_m
            cylinders.append(
                fm.CylinderPrimitive(
                    pose=_pose(centre),
                    size=_vec((d, d, z1 - z0)),
                    bottom_scale=1.0,
                    top_scale=1.0,
                    color=grey,
                )
            )
            top = z1
        name = ob.name or f"{ob.kind} {k + 1}"
        texts.append(_text((centre[0], centre[1], top + LABEL_RISE_M), name, grey))
    obstacles = fm.SceneEntity(
        timestamp=t, frame_id=WORLD, id="obstacles", cubes=cubes, cylinders=cylinders, texts=texts
    )
    paths = scene.leader_paths_m
    lines = [
        fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip,
            pose=_pose((0, 0, 0)),
            thickness=0.05,
            scale_invariant=False,
            points=[_point(p) for p in paths[:, i]],
            color=_role_color(i),
        )
        for i in range(N_LEADERS)
    ]
    gold = _color(palette.LIMIT_RGB)
    spheres = [
        fm.SpherePrimitive(pose=_pose(w), size=_vec((0.6, 0.6, 0.6)), color=gold)
        for w in scene.waypoints_m
    ]
    wp_texts = [
        _text(w + (0, 0, LABEL_RISE_M), f"Γ{j + 1}", gold) for j, w in enumerate(scene.waypoints_m)
    ]
    plan = fm.SceneEntity(
        timestamp=t, frame_id=WORLD, id="plan", lines=lines, spheres=spheres, texts=wp_texts
    )
    return [
        (topics.FOXGLOVE_OBSTACLES, fm.SceneUpdate(entities=[obstacles])),
        (topics.FOXGLOVE_PLAN, fm.SceneUpdate(entities=[plan])),
    ]


def _text(at: Any, text: str, color: fm.Color) -> fm.TextPrimitive:
    return fm.TextPrimitive(
        pose=_pose(at), billboard=True, font_size=14.0, scale_invariant=True, color=color, text=text
    )


@functools.lru_cache(maxsize=8)
def _style(n: int) -> SimpleNamespace:
    """What every step of an N-agent scene draws alike, built once (the SDK's objects are
    copied into each message that takes them)."""
    return SimpleNamespace(
        colour=[_role_color(i) for i in range(n)],
        ghost=[_role_color(i, 0.25) for i in range(n)],
        frame=[agent_frame(i) for i in range(n)],
        label=[agent_label(i) for i in range(n)],
        estimate_id=[f"estimate{i + 1}" for i in range(n)],
        orange=_color(palette.ESTIMATE_RGB, 0.5),
        triangle=_color(palette.LEADER_RGB, 0.8),
        origin=_pose((0.0, 0.0, 0.0)),
    )


def truth_messages(
    scene: FoxgloveScene,
    t_ns: int,
    pos_m: np.ndarray,
    desired_m: np.ndarray,
    euler_rad: np.ndarray | None = None,
) -> list[tuple[str, Message]]:
    """A step's true swarm (N, 3) ENU m, attitudes (N, 3) or None, and desired positions
    (N, 3): the agents, their body frames, their true poses and the desired formation. An agent
    whose row is not finite (lost) is left out of everything but the desired formation."""
    t = _time(t_ns)
    pos = np.asarray(pos_m, dtype=float)
    n = pos.shape[0]
    st = _style(n)
    d = 2 * max(scene.vehicle_radius_m, MIN_AGENT_RADIUS_M)
    agent_size = fm.Vector3(x=d, y=d, z=d)
    quats = body_quaternions(euler_rad, n)
    rows = pos.tolist()
    vec, pose_of = fm.Vector3, fm.Pose
    agents, transforms, poses = [], [_ned_transform(t)], []
    for i in np.flatnonzero(np.isfinite(pos).all(axis=1)).tolist():
        x, y, z = rows[i]
        at = vec(x=x, y=y, z=z)
        pose = pose_of(position=at, orientation=quats[i])
        label = fm.TextPrimitive(
            pose=_pose((x, y, z + LABEL_RISE_M)),
            billboard=True,
            font_size=14.0,
            scale_invariant=True,
            color=st.colour[i],
            text=st.label[i],
        )
        sphere = fm.SpherePrimitive(pose=pose, size=agent_size, color=st.colour[i])
        agents.append(
            fm.SceneEntity(
                timestamp=t, frame_id=WORLD, id=st.frame[i], spheres=[sphere], texts=[label]
            )
        )
        transforms.append(
            fm.FrameTransform(
                timestamp=t,
                parent_frame_id=WORLD,
                child_frame_id=st.frame[i],
                translation=at,
                rotation=quats[i],
            )
        )
        poses.append(pose)
    return [
        (topics.FOXGLOVE_AGENTS, fm.SceneUpdate(deletions=_clear(t), entities=agents)),
        (topics.FOXGLOVE_TF, fm.FrameTransforms(transforms=transforms)),
        (topics.FOXGLOVE_POSES_TRUE, fm.PosesInFrame(timestamp=t, frame_id=WORLD, poses=poses)),
        (topics.FOXGLOVE_DESIRED, desired_formation(scene, t, desired_m)),
    ]


def _ned_transform(t: fm.Timestamp) -> fm.FrameTransform:
    return fm.FrameTransform(
        timestamp=t,
        parent_frame_id=WORLD,
        child_frame_id=NED,
        translation=_vec((0, 0, 0)),
        rotation=_ENU_TO_NED,
    )


def desired_formation(scene: FoxgloveScene, t: fm.Timestamp, desired_m: np.ndarray) -> Any:
    """The desired positions as spheres of radius δ (an agent inside its sphere is within the
    tracking bound) and the leaders' desired triangle, which fixes the homogeneous map."""
    des = np.asarray(desired_m, dtype=float)
    st = _style(des.shape[0])
    dd = 2 * scene.delta_m
    delta_size = fm.Vector3(x=dd, y=dd, z=dd)
    finite = np.isfinite(des).all(axis=1)
    rows = des.tolist()
    spheres = [
        fm.SpherePrimitive(pose=_pose(rows[i]), size=delta_size, color=st.ghost[i])
        for i in np.flatnonzero(finite).tolist()
    ]
    lines = []
    if finite[:N_LEADERS].all():
        lines.append(
            fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineLoop,
                pose=st.origin,
                thickness=0.04,
                scale_invariant=False,
                points=[_point(p) for p in rows[:N_LEADERS]],
                color=st.triangle,
            )
        )
    entity = fm.SceneEntity(timestamp=t, frame_id=WORLD, id="desired", spheres=spheres, lines=lines)
    return fm.SceneUpdate(deletions=_clear(t), entities=[entity])


def estimate_messages(
    t_ns: int, pos_est_m: np.ndarray, pos_var_m2: np.ndarray
) -> list[tuple[str, Message]]:
    """A step's estimates (N, 3) ENU m with their posterior variances (N, 3) m²: ellipsoids of
    half-size 2σ per axis, and the estimated poses (no attitude: the filter estimates none)."""
    t = _time(t_ns)
    est = np.asarray(pos_est_m, dtype=float)
    size = 2 * ESTIMATE_SIGMAS * np.sqrt(np.maximum(np.asarray(pos_var_m2, dtype=float), 0.0))
    st = _style(est.shape[0])
    known = np.isfinite(est).all(axis=1) & np.isfinite(size).all(axis=1)
    rows, sizes = est.tolist(), size.tolist()
    entities, poses = [], []
    for i in np.flatnonzero(known).tolist():
        pose = _pose(rows[i])
        sphere = fm.SpherePrimitive(pose=pose, size=_vec(sizes[i]), color=st.orange)
        entities.append(
            fm.SceneEntity(timestamp=t, frame_id=WORLD, id=st.estimate_id[i], spheres=[sphere])
        )
        poses.append(pose)
    return [
        (topics.FOXGLOVE_ESTIMATE, fm.SceneUpdate(deletions=_clear(t), entities=entities)),
        (topics.FOXGLOVE_POSES_ESTIMATE, fm.PosesInFrame(timestamp=t, frame_id=WORLD, poses=poses)),
    ]


_NUMBER = {"type": ["number", "null"]}
_NUMBERS = {"type": "array", "items": _NUMBER}
METRICS_SCHEMA: dict[str, Any] = {
    "title": "mqs.FoxgloveMetrics",
    "type": "object",
    "properties": {
        "step": {"type": "integer"},
        "t_s": {"type": "number"},
        "tracking_error_m": _NUMBERS,
        "max_tracking_error_m": _NUMBER,
        "delta_m": _NUMBER,
        "estimation_error_m": _NUMBERS,
        "max_estimation_error_m": _NUMBER,
        "max_rotor_speed_rad_s": _NUMBERS,
        "swarm_max_rotor_speed_rad_s": _NUMBER,
        "omega_max_rad_s": _NUMBER,
        "min_separation_m": _NUMBER,
        "certificate_m": _NUMBER,
        "certificate_limit_m": _NUMBER,
    },
}
"""The JSON schema of `metrics_record` (null: not known)."""
METRICS_SCHEMA_BYTES = json.dumps(METRICS_SCHEMA).encode()


def _finite_list(a: np.ndarray) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in np.asarray(a, dtype=float).ravel()]


def _max(a: np.ndarray) -> float | None:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def metrics_record(
    scene: FoxgloveScene,
    step: int,
    t_s: float,
    pos_m: np.ndarray,
    desired_m: np.ndarray,
    pos_est_m: np.ndarray,
    rotor_speed_rad_s: np.ndarray,
    min_separation_m: float,
) -> dict[str, Any]:
    """A step's plotted quantities as plain JSON numbers (null: not known, e.g. a lost agent):
    per-agent tracking and estimation errors (m) and fastest rotors (rad/s), their maxima beside
    δ and ω_max, the smallest pairwise distance, and the certificate σ_min(Q)·d_min beside its
    limit 2(δ + ε). The layout's plots read these fields; `min_separation_m` comes from
    `gcs.logbook.runlog.min_separation_m`, which the log's safety record uses too."""
    pos, des = np.asarray(pos_m, dtype=float), np.asarray(desired_m, dtype=float)
    track = np.linalg.norm(pos - des, axis=1)
    est_err = np.linalg.norm(np.asarray(pos_est_m, dtype=float) - pos, axis=1)
    rotor = np.asarray(rotor_speed_rad_s, dtype=float).max(axis=1)
    cert = (
        certificate_from_leaders_m(scene, des[:N_LEADERS])
        if np.isfinite(des[:N_LEADERS]).all()
        else None
    )
    return {
        "step": int(step),
        "t_s": float(t_s),
        "tracking_error_m": _finite_list(track),
        "max_tracking_error_m": _max(track),
        "delta_m": scene.delta_m,
        "estimation_error_m": _finite_list(est_err),
        "max_estimation_error_m": _max(est_err),
        "max_rotor_speed_rad_s": _finite_list(rotor),
        "swarm_max_rotor_speed_rad_s": _max(rotor),
        "omega_max_rad_s": scene.omega_max_rad_s,
        "min_separation_m": min_separation_m if math.isfinite(min_separation_m) else None,
        "certificate_m": cert,
        "certificate_limit_m": scene.certificate_limit_m,
    }
