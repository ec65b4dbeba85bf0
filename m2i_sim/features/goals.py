"""Dense goal candidates (DenseTNT): lane-centre points at most 1 m apart, then a local grid.

Stage one (here, per sample): every lane centre is resampled at <= goal_spacing_m, moved into the agent
frame and kept within goal_radius_m (and no more than goal_behind_m behind the agent); when more than
G remain, the nearest G are kept (ties broken by map order, so the result is deterministic), sorted by
distance. Stage two (the model, at inference): around the best-scoring candidates, `local_grid` lays a
finer square grid so the goal is not tied to lane centres.
"""

from __future__ import annotations

import numpy as np

from m2i_sim.features import map_cache
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.frame import AgentFrame
from m2i_sim.scenario.types import RoadMap, RoadType


def resample_polyline(points_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """(n, 2) -> (m, 2) evenly spaced points along the polyline, consecutive ones <= spacing_m apart."""
    if len(points_m) < 2:
        return np.asarray(points_m, np.float64)
    seg = np.hypot(*np.diff(points_m, axis=0).T)  # (n-1,)
    s = np.concatenate([[0.0], np.cumsum(seg)])  # (n,)
    count = max(int(np.ceil(s[-1] / spacing_m - 1e-9)), 1)
    s_new = np.linspace(0.0, s[-1], count + 1)  # (m,)
    return np.stack([np.interp(s_new, s, points_m[:, 0]), np.interp(s_new, s, points_m[:, 1])], -1)


def lane_points(road: RoadMap, spacing_m: float) -> np.ndarray:
    """(M, 2) scene-frame lane-centre points at <= spacing_m along every lane: computed once per RoadMap object
    and spacing (`map_cache`), read-only."""
    return map_cache.cached(road, ("lane_points", float(spacing_m)), lambda: _lane_points(road, float(spacing_m)))


def _lane_points(road: RoadMap, spacing_m: float) -> np.ndarray:
    lanes = [resample_polyline(p.astype(np.float64), spacing_m) for p in road.polylines_of_type(RoadType.LANE_CENTER)]
    return map_cache.freeze(np.concatenate(lanes) if lanes else np.zeros((0, 2)))


def goal_candidates(road: RoadMap, frame: AgentFrame, config: FeatureConfig) -> np.ndarray:
    """The map's lane centres -> (G_s, 2) float32 agent-frame candidates, nearest first, G_s <= max_goals."""
    points = frame.points_to_local(lane_points(road, config.goal_spacing_m))  # (M, 2)
    dist = np.hypot(points[:, 0], points[:, 1])  # (M,)
    keep = (dist <= config.goal_radius_m) & (points[:, 0] >= -config.goal_behind_m)
    points, dist = points[keep], dist[keep]
    order = np.argsort(dist, kind="stable")[: config.max_goals]
    return points[order].astype(np.float32)  # (G_s, 2)


def nearest_goal(goals_m: np.ndarray, target_xy_m: np.ndarray) -> int:
    """Index of the candidate nearest to target_xy_m (first one on ties), -1 when there is none."""
    if len(goals_m) == 0:
        return -1
    d2 = ((goals_m.astype(np.float64) - target_xy_m) ** 2).sum(-1)  # (G,)
    return int(np.argmin(d2))


def local_grid(points_m: np.ndarray, spacing_m: float, half_size_m: float) -> np.ndarray:
    """DenseTNT's second stage: a square grid around each of K points.

    Each point gets the (2n+1)^2 offsets {-n..n} x {-n..n} * spacing_m with n = floor(half_size_m / spacing_m),
    the point itself included (offset (0, 0) is in the middle of its block).
    Args: points_m (K, 2). Returns (K * (2n+1)^2, 2), point k's block at rows k*(2n+1)^2 ...
    """
    points_m = np.asarray(points_m, np.float64).reshape(-1, 2)
    n = int(np.floor(half_size_m / spacing_m + 1e-9))
    ticks = np.arange(-n, n + 1) * spacing_m  # (2n+1,)
    offsets = np.stack(np.meshgrid(ticks, ticks, indexing="ij"), -1).reshape(-1, 2)  # ((2n+1)^2, 2)
    return (points_m[:, None, :] + offsets[None]).reshape(-1, 2)  # (K * (2n+1)^2, 2)
