"""Obstacles of the motion space and their exact signed distances (world frame ENU, metres).

A signed distance is positive outside, zero on the surface and negative inside. Both shapes
here give the exact Euclidean signed distance, which is 1-Lipschitz; the planner relies on that
to certify whole segments from samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs.errors import PlanningError


def _as_points(points_m: np.ndarray) -> np.ndarray:
    pts = np.asarray(points_m, dtype=float)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise PlanningError(f"points_m must have shape (K, 3), got {np.shape(points_m)}")
    return pts


def _combine(q: np.ndarray) -> np.ndarray:
    """Signed distance from per-axis excess q (K, D): outside norm, inside the largest excess."""
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


@dataclass(frozen=True)
class Box:
    """Axis-aligned box [min_m, max_m] in the world frame (ENU, m)."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]
    name: str = ""

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.min_m, float), np.asarray(self.max_m, float)
        if lo.shape != (3,) or hi.shape != (3,):
            raise PlanningError(f"box {self.name!r}: min_m and max_m must have 3 components")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise PlanningError(
                f"box {self.name!r}: need finite min_m < max_m per axis, got {lo} and {hi}"
            )

    @property
    def kind(self) -> str:
        return "box"

    def distance_m(self, points_m: np.ndarray) -> np.ndarray:
        """Signed distance (m) of points (K, 3) to the box; (K,)."""
        pts = _as_points(points_m)
        lo, hi = np.asarray(self.min_m), np.asarray(self.max_m)
        center, half = (lo + hi) / 2.0, (hi - lo) / 2.0
        return _combine(np.abs(pts - center) - half)


@dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder: disk of radius_m about center_xy_m, from z_min_m to z_max_m (ENU, m)."""

    center_xy_m: tuple[float, float]
    radius_m: float
    z_min_m: float
    z_max_m: float
    name: str = ""

    def __post_init__(self) -> None:
        c = np.asarray(self.center_xy_m, float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise PlanningError(f"cylinder {self.name!r}: center_xy_m must be 2 finite numbers")
        if not (np.isfinite(self.radius_m) and self.radius_m > 0):
            raise PlanningError(
                f"cylinder {self.name!r}: radius_m must be > 0, got {self.radius_m}"
            )
        if not (np.isfinite(self.z_min_m) and np.isfinite(self.z_max_m)) or (
            self.z_max_m <= self.z_min_m
        ):
            raise PlanningError(
                f"cylinder {self.name!r}: need finite z_min_m < z_max_m, "
                f"got {self.z_min_m} and {self.z_max_m}"
            )

    @property
    def kind(self) -> str:
        return "cylinder"

    def distance_m(self, points_m: np.ndarray) -> np.ndarray:
        """Signed distance (m) of points (K, 3) to the capped cylinder; (K,)."""
        pts = _as_points(points_m)
        radial = np.linalg.norm(pts[:, :2] - np.asarray(self.center_xy_m), axis=1) - self.radius_m
        z_mid = (self.z_min_m + self.z_max_m) / 2.0
        axial = np.abs(pts[:, 2] - z_mid) - (self.z_max_m - self.z_min_m) / 2.0
        return _combine(np.stack([radial, axial], axis=1))


Obstacle = Box | Cylinder


def clearance_m(obstacles: tuple[Obstacle, ...], points_m: np.ndarray) -> np.ndarray:
    """Smallest signed distance (m) of each point (K, 3) to any obstacle; +inf if none."""
    pts = _as_points(points_m)
    out = np.full(pts.shape[0], np.inf)
    for obstacle in obstacles:
        np.minimum(out, obstacle.distance_m(pts), out=out)
    return out


def nearest_obstacle(obstacles: tuple[Obstacle, ...], point_m: np.ndarray) -> tuple[int, float]:
    """Index of the obstacle nearest to one point (3,) and its signed distance (m)."""
    pts = _as_points(point_m)
    dists = [float(o.distance_m(pts)[0]) for o in obstacles]
    k = int(np.argmin(dists))
    return k, dists[k]


def describe(obstacles: tuple[Obstacle, ...], index: int) -> str:
    """Human-readable name of obstacle `index`, e.g. `obstacles[2] (cylinder 'tower')`."""
    o = obstacles[index]
    label = f" {o.name!r}" if o.name else ""
    return f"obstacles[{index}] ({o.kind}{label})"
