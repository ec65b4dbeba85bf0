"""Dense goal candidates (DenseTNT): lane-centre points at most 1 m apart, then a local grid.

Stage one (here, per sample): every lane centre is resampled at <= goal_spacing_m, moved into the agent
frame and kept within goal_radius_m (and no more than goal_behind_m behind the agent); when more than
G remain, the nearest G are kept (ties broken by map order, so the result is deterministic), sorted by
distance. On a dense real map the nearest G can all lie within 53-73 m (1600 of the 5,200 lane points of
the shared Scenario-proto file), short of where a car at 10 m/s is in 8 s; when they fall short of
goal_min_reach_m, every candidate within DENSE_GOAL_RADIUS_M is kept and the farther ones are thinned to
the nearest one per grid cell, on the finest grid of THINNING_CELLS_M that leaves G or fewer. Stage two
(the model, at inference): around the best-scoring candidates, `local_grid` lays a finer square grid so
the goal is not tied to lane centres.
"""

from __future__ import annotations

import numpy as np

from m2i_sim.features import map_cache
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.frame import AgentFrame
from m2i_sim.scenario.types import RoadMap, RoadType

DENSE_GOAL_RADIUS_M = 40.0  # candidates this near are never thinned
THINNING_CELLS_M = (1.5, 2.0, 3.0, 4.0, 6.0, 8.0)  # grids tried for the farther ones, finest first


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
    order = np.argsort(dist, kind="stable")  # (M_kept,) nearest first
    if len(order) > config.max_goals and dist[order[config.max_goals - 1]] < config.goal_min_reach_m:
        order = _thinned(points, dist, order, config.max_goals)
    order = order[: config.max_goals]
    return points[order].astype(np.float32)  # (G_s, 2)


def _thinned(points: np.ndarray, dist: np.ndarray, order: np.ndarray, max_goals: int) -> np.ndarray:
    """`order` (nearest first) with the candidates beyond DENSE_GOAL_RADIUS_M thinned to the nearest one per
    cell of the finest `THINNING_CELLS_M` grid (agent frame) that leaves `max_goals` or fewer in all (the
    coarsest when none does; the caller then keeps the nearest `max_goals`); still nearest first."""
    near, far = order[dist[order] <= DENSE_GOAL_RADIUS_M], order[dist[order] > DENSE_GOAL_RADIUS_M]
    kept = far
    for cell_m in THINNING_CELLS_M:
        cells = np.floor(points[far] / cell_m).astype(np.int64)  # (F, 2)
        _, first = np.unique(cells, axis=0, return_index=True)  # the first, i.e. nearest, of each cell
        kept = far[np.sort(first)]
        if len(near) + len(kept) <= max_goals:
            break
    return np.concatenate([near, kept])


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
