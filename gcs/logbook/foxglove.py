"""Foxglove well-known JSON schemas (recognised by their exact names) and payload builders.

`foxglove.PosesInFrame` shows the swarm's poses, `foxglove.SceneUpdate` the obstacles. Field
names follow the Foxglove schema reference: Time = {sec, nsec}, Pose = {position {x, y, z},
orientation {x, y, z, w}}, Vector3 = {x, y, z}, Color = {r, g, b, a} in 0..1. Positions are in
the world frame ENU, metres (conventions.md), published as frame `world`.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from gcs.errors import LogError

POSES_IN_FRAME = "foxglove.PosesInFrame"
SCENE_UPDATE = "foxglove.SceneUpdate"
WORLD_FRAME = "world"

_NUM = {"type": "number"}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
_VEC3 = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_QUAT = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}}
_CYLINDER = {
    "type": "object",
    "properties": {
        "pose": _POSE,
        "size": _VEC3,
        "bottom_scale": _NUM,
        "top_scale": _NUM,
        "color": _COLOR,
    },
}
_ENTITY = {
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _TIME,
        "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": {"type": "object"}},
        "arrows": {"type": "array", "items": {"type": "object"}},
        "cubes": {"type": "array", "items": {"type": "object"}},
        "spheres": {"type": "array", "items": {"type": "object"}},
        "cylinders": {"type": "array", "items": _CYLINDER},
        "lines": {"type": "array", "items": {"type": "object"}},
        "triangles": {"type": "array", "items": {"type": "object"}},
        "texts": {"type": "array", "items": {"type": "object"}},
        "models": {"type": "array", "items": {"type": "object"}},
    },
}

SCHEMAS: dict[str, bytes] = {
    POSES_IN_FRAME: json.dumps(
        {
            "title": POSES_IN_FRAME,
            "type": "object",
            "properties": {
                "timestamp": _TIME,
                "frame_id": {"type": "string"},
                "poses": {"type": "array", "items": _POSE},
            },
        }
    ).encode(),
    SCENE_UPDATE: json.dumps(
        {
            "title": SCENE_UPDATE,
            "type": "object",
            "properties": {
                "deletions": {"type": "array", "items": {"type": "object"}},
                "entities": {"type": "array", "items": _ENTITY},
            },
        }
    ).encode(),
}


def _time(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns) // 1_000_000_000, "nsec": int(t_ns) % 1_000_000_000}


def _vec3(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def poses_in_frame(pos_m: np.ndarray, t_ns: int) -> dict[str, Any]:
    """A `foxglove.PosesInFrame` of the swarm: `pos_m` shape (3, N), ENU metres, identity yaw."""
    pos = np.asarray(pos_m, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[0] != 3:
        raise LogError(f"swarm pos_m has shape {pos.shape}; expected (3, N) (axis, agent)")
    ident = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    return {
        "timestamp": _time(t_ns),
        "frame_id": WORLD_FRAME,
        "poses": [
            {"position": _vec3(pos[:, i]), "orientation": ident} for i in range(pos.shape[1])
        ],
    }


def obstacle_scene(
    center_m: np.ndarray, radius_m: np.ndarray, height_m: float, t_ns: int
) -> dict[str, Any]:
    """A `foxglove.SceneUpdate` with one vertical cylinder per obstacle.

    `center_m` shape (K, 2) or (K, 3) (east, north[, base height]) in metres, `radius_m`
    shape (K,), `height_m` the cylinders' height. Lifetime 0 = forever.
    """
    c = np.asarray(center_m, dtype=np.float64)
    r = np.asarray(radius_m, dtype=np.float64).reshape(-1)
    if c.ndim != 2 or c.shape[1] not in (2, 3) or c.shape[0] != r.shape[0]:
        raise LogError(
            f"obstacle center_m shape {c.shape} and radius_m shape {r.shape} do not match; "
            "expected (K, 2) or (K, 3) and (K,)"
        )
    if not (np.all(r > 0) and height_m > 0):
        raise LogError(f"obstacle radii {r.tolist()} and height {height_m} must be positive")
    base = c[:, 2] if c.shape[1] == 3 else np.zeros(c.shape[0])
    cylinders = [
        {
            "pose": {
                "position": {"x": float(c[k, 0]), "y": float(c[k, 1]), "z": float(base[k])},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
            "size": {"x": 2 * float(r[k]), "y": 2 * float(r[k]), "z": float(height_m)},
            "bottom_scale": 1.0,
            "top_scale": 1.0,
            "color": {"r": 0.8, "g": 0.3, "b": 0.2, "a": 0.6},
        }
        for k in range(c.shape[0])
    ]
    entity = {
        "timestamp": _time(t_ns),
        "frame_id": WORLD_FRAME,
        "id": "obstacles",
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": cylinders,
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }
    return {"deletions": [], "entities": [entity]}
