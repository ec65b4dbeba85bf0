"""Hand-made pair features for the relation baseline: where two agents' lane paths meet, and when
each would get there.

The relation predictor's product model learns from polylines and rasters. To tell how much of its
error is a feature or capacity problem and how much a data problem, `benchmarks/relation_baseline.py`
fits a small classifier to a few dozen numbers per ordered pair that a driver would look at. They are
computed here from the 11-step history and the map only (nothing of the future):

- kinematics of each agent now: speed, mean acceleration over the last 0.5 s, yaw rate;
- the pair's relative pose: distance, the second agent's position and heading in the first's frame;
- the closest approach of constant-velocity extrapolations over 8 s (the relation label's own
  heuristic, applied to a guess of the future): distance and each agent's time to it;
- lane paths: each agent's possible paths along the lane graph (`lane_paths`: from the lane centre
  it is on, following successors up to `PATH_LENGTH_M`); over all pairs of paths, the closest
  approach of the two path polylines, each agent's arc length to it and time to get there at its
  current speed and acceleration, and how many path pairs conflict at all (within `CONFLICT_M`).

Everything is in metres, seconds and radians, and every feature is finite (a missing quantity gets
a documented stand-in: `FAR_M`, `NEVER_S`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.scenario.types import RoadMap, RoadType, Scenario

PATH_LENGTH_M = 120.0  # how far ahead a lane path goes (8 s at 15 m/s)
MAX_PATHS = 12  # lane paths kept per agent (breadth first); a highway's lane changes branch fast
CONFLICT_M = 2.5  # paths whose centre lines come this close can hold two cars at once
FAR_M = 200.0  # stand-in distance where two paths or extrapolations never come close
NEVER_S = 20.0  # stand-in time for "does not get there" (stops first, or no conflict)
HORIZON_S = 8.0
MAX_LANE_HEADING_RAD = np.pi / 4  # a lane is the agent's only when it points within 45 degrees of its heading
MAX_LANE_DISTANCE_M = 3.0
FEATURE_NAMES: tuple[str, ...] = (
    "speed_a_mps", "accel_a_mps2", "yaw_rate_a_rps", "speed_b_mps", "accel_b_mps2", "yaw_rate_b_rps",
    "distance_m", "b_x_in_a_m", "b_y_in_a_m", "b_heading_cos", "b_heading_sin",
    "cv_closest_m", "cv_time_a_s", "cv_time_b_s", "cv_time_diff_s",
    "path_closest_m", "path_s_a_m", "path_s_b_m", "path_time_a_s", "path_time_b_s", "path_time_diff_s",
    "first_conflict_time_a_s", "first_conflict_time_b_s", "first_conflict_time_diff_s",
    "conflicting_path_share", "num_paths_a", "num_paths_b", "on_lane_a", "on_lane_b",
)


@dataclasses.dataclass(frozen=True)
class AgentNow:
    """One agent at the current step: position (2,), heading, speed, acceleration, yaw rate."""

    xy_m: np.ndarray
    heading_rad: float
    speed_mps: float
    accel_mps2: float
    yaw_rate_rps: float


def agent_now(scene: Scenario, agent: int, window_steps: int = 5) -> AgentNow:
    """The agent's state now, with acceleration and yaw rate as means over the last `window_steps`
    valid steps (0 where the history is too short)."""
    t = scene.tracks
    now = scene.current_index
    valid = t.valid[agent, : now + 1]
    speed = np.hypot(t.vx_mps[agent, : now + 1], t.vy_mps[agent, : now + 1])  # (now + 1,)
    back = now - window_steps
    has_window = back >= 0 and bool(valid[back]) and bool(valid[now])
    span_s = window_steps * scene.dt_s
    accel = float(speed[now] - speed[back]) / span_s if has_window else 0.0
    turn = (float(np.angle(np.exp(1j * (t.heading_rad[agent, now] - t.heading_rad[agent, back])))) / span_s
            if has_window else 0.0)
    return AgentNow(np.array([t.x_m[agent, now], t.y_m[agent, now]], np.float64), float(t.heading_rad[agent, now]),
                    float(speed[now]), accel, turn)


def _polyline_from(points: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, float]:
    """The rest of `points` (n, 2) from the projection of `xy` onto it, and the distance to it."""
    seg = np.diff(points, axis=0)  # (n - 1, 2)
    seg_len2 = np.maximum((seg ** 2).sum(axis=1), 1e-12)
    u = np.clip(((xy - points[:-1]) * seg).sum(axis=1) / seg_len2, 0.0, 1.0)  # (n - 1,)
    foot = points[:-1] + u[:, None] * seg  # (n - 1, 2)
    distance = np.hypot(*(foot - xy).T)
    k = int(np.argmin(distance))
    return np.vstack([foot[k], points[k + 1:]]), float(distance[k])


def _length(points: np.ndarray) -> float:
    return float(np.hypot(*np.diff(points, axis=0).T).sum()) if len(points) > 1 else 0.0


def lane_paths(road: RoadMap, now: AgentNow, path_length_m: float = PATH_LENGTH_M,
               max_paths: int = MAX_PATHS) -> list[np.ndarray]:
    """The agent's possible paths (each (n, 2), starting at its projection onto its lane) along the
    lane graph, breadth first, each up to `path_length_m` or a lane without successors; [] when no
    lane centre within `MAX_LANE_DISTANCE_M` points within `MAX_LANE_HEADING_RAD` of its heading."""
    lanes = np.flatnonzero(road.polyline_type == RoadType.LANE_CENTER)
    best, best_d = None, MAX_LANE_DISTANCE_M
    for lane in lanes:
        points = road.polyline(int(lane))
        if len(points) < 2:
            continue
        rest, d = _polyline_from(points, now.xy_m)
        if d > best_d:
            continue
        direction = (rest[1] - rest[0]) if len(rest) > 1 else (points[-1] - points[-2])
        if abs(np.angle(np.exp(1j * (np.arctan2(direction[1], direction[0]) - now.heading_rad)))) > MAX_LANE_HEADING_RAD:
            continue
        best, best_d = (int(lane), rest), d
    if best is None:
        return []
    index_of = {int(road.polyline_id[i]): int(i) for i in lanes}
    successors: dict[int, list[int]] = {}
    for src, dst in road.lane_successors:
        if int(src) in index_of and int(dst) in index_of:
            successors.setdefault(index_of[int(src)], []).append(index_of[int(dst)])
    frontier = [(best[0], best[1])]  # (last lane index, path so far)
    done: list[np.ndarray] = []
    while frontier and len(done) + len(frontier) <= 4 * max_paths:
        lane, path = frontier.pop(0)
        nexts = successors.get(lane, [])
        if _length(path) >= path_length_m or not nexts:
            done.append(path)
            continue
        for nxt in nexts:
            frontier.append((nxt, np.vstack([path, road.polyline(nxt)])))
    done.extend(path for _, path in frontier)
    return [_cut(path, path_length_m) for path in done[:max_paths]]


def _cut(path: np.ndarray, length_m: float) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    keep = s <= length_m
    return path[: max(int(keep.sum()), 2)]


def _arc(path: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])


def time_to_cover_s(distance_m: float, speed_mps: float, accel_mps2: float) -> float:
    """When an agent at `speed_mps` with constant `accel_mps2` (speed floored at 0) has driven
    `distance_m`; `NEVER_S` if it stops first or needs longer."""
    if distance_m <= 0.0:
        return 0.0
    if abs(accel_mps2) < 1e-6:
        return distance_m / speed_mps if speed_mps > 1e-6 and distance_m / speed_mps < NEVER_S else NEVER_S
    disc = speed_mps ** 2 + 2.0 * accel_mps2 * distance_m
    if disc < 0.0:
        return NEVER_S  # brakes to a stop before getting there
    t = (-speed_mps + np.sqrt(disc)) / accel_mps2
    return float(t) if 0.0 <= t < NEVER_S else NEVER_S


DENSIFY_STEP_M = 2.0


def _densify(path: np.ndarray, step_m: float = DENSIFY_STEP_M) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step_m` along a polyline (n, 2), and their arc lengths."""
    s = _arc(path)
    grid = np.arange(0.0, s[-1] + 1e-9, step_m) if s[-1] > 0 else np.zeros(1)
    return np.stack([np.interp(grid, s, path[:, 0]), np.interp(grid, s, path[:, 1])], axis=-1), grid


def _stacked(paths: list[np.ndarray], pad_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Densified paths padded to one length: points (P, N, 2) (padding at (pad_m, pad_m), far from
    any map) and arc lengths (P, N) (padding inf)."""
    dense = [_densify(p) for p in paths]
    n = max(len(s) for _, s in dense)
    xy = np.full((len(paths), n, 2), pad_m)
    arc = np.full((len(paths), n), np.inf)
    for k, (points, s) in enumerate(dense):
        xy[k, : len(s)], arc[k, : len(s)] = points, s
    return xy, arc


@dataclasses.dataclass(frozen=True)
class PathMeeting:
    """Where two agents' lane paths meet, over every pair of their paths (Pa, Pb).

    closest_m: each pair's closest distance; s_a_m, s_b_m: the arc lengths of that closest point;
    first_a_m, first_b_m: the arc lengths of the first point (least s_a + s_b) where the paths come
    within `CONFLICT_M` (inf: they never do)."""

    closest_m: np.ndarray
    s_a_m: np.ndarray
    s_b_m: np.ndarray
    first_a_m: np.ndarray
    first_b_m: np.ndarray


def path_meeting(paths_a: list[np.ndarray], paths_b: list[np.ndarray]) -> PathMeeting:
    """`PathMeeting` of two agents' lane paths (both lists non-empty), on points 2 m apart."""
    xa, sa = _stacked(paths_a, 1e7)  # (Pa, Na, 2), (Pa, Na)
    xb, sb = _stacked(paths_b, -1e7)  # (Pb, Nb, 2), (Pb, Nb): padding far from a's too
    d = np.hypot(xa[:, None, :, None, 0] - xb[None, :, None, :, 0],
                 xa[:, None, :, None, 1] - xb[None, :, None, :, 1])  # (Pa, Pb, Na, Nb)
    pa, pb, na, nb = d.shape
    flat = d.reshape(pa, pb, na * nb)
    k = flat.argmin(axis=-1)  # (Pa, Pb)
    i, j = np.unravel_index(k, (na, nb))
    rows_a = np.arange(pa)[:, None]
    rows_b = np.arange(pb)[None, :]
    total = sa[:, None, :, None] + sb[None, :, None, :]  # (Pa, Pb, Na, Nb)
    total = np.where(d <= CONFLICT_M, total, np.inf).reshape(pa, pb, na * nb)
    first = total.argmin(axis=-1)
    fi, fj = np.unravel_index(first, (na, nb))
    met = np.isfinite(total.min(axis=-1))
    return PathMeeting(flat.min(axis=-1), sa[rows_a, i], sb[rows_b, j],
                       np.where(met, sa[rows_a, fi], np.inf), np.where(met, sb[rows_b, fj], np.inf))


def _cv_closest(a: AgentNow, b: AgentNow, dt_s: float) -> tuple[float, float, float]:
    """Closest approach of constant-velocity extrapolations (any two times, as the label): distance,
    each agent's time to its point."""
    t = np.arange(1, int(round(HORIZON_S / dt_s)) + 1) * dt_s  # (T,)
    pa = a.xy_m + t[:, None] * a.speed_mps * np.array([np.cos(a.heading_rad), np.sin(a.heading_rad)])
    pb = b.xy_m + t[:, None] * b.speed_mps * np.array([np.cos(b.heading_rad), np.sin(b.heading_rad)])
    d = np.hypot(pa[:, None, 0] - pb[None, :, 0], pa[:, None, 1] - pb[None, :, 1])  # (T, T)
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(d[i, j]), float(t[i]), float(t[j])


def pair_features(scene: Scenario, first: int, second: int) -> np.ndarray:
    """(len(FEATURE_NAMES),) float64 features of the ordered pair (first, second), all finite."""
    a, b = agent_now(scene, first), agent_now(scene, second)
    rel = b.xy_m - a.xy_m
    c, s = np.cos(a.heading_rad), np.sin(a.heading_rad)
    dh = b.heading_rad - a.heading_rad
    cv_d, cv_ta, cv_tb = _cv_closest(a, b, scene.dt_s)
    paths_a, paths_b = lane_paths(scene.road, a), lane_paths(scene.road, b)
    best = (FAR_M, 0.0, 0.0)
    first_conflict = (NEVER_S, NEVER_S)
    conflicting = 0
    if paths_a and paths_b:
        meeting = path_meeting(paths_a, paths_b)
        k = np.unravel_index(int(meeting.closest_m.argmin()), meeting.closest_m.shape)
        best = (float(meeting.closest_m[k]), float(meeting.s_a_m[k]), float(meeting.s_b_m[k]))
        for ia, ib in zip(*np.nonzero(np.isfinite(meeting.first_a_m))):
            conflicting += 1
            times = (time_to_cover_s(float(meeting.first_a_m[ia, ib]), a.speed_mps, a.accel_mps2),
                     time_to_cover_s(float(meeting.first_b_m[ia, ib]), b.speed_mps, b.accel_mps2))
            if min(times) < min(first_conflict):
                first_conflict = times
    ta = time_to_cover_s(best[1], a.speed_mps, a.accel_mps2)
    tb = time_to_cover_s(best[2], b.speed_mps, b.accel_mps2)
    num_pairs = max(len(paths_a) * len(paths_b), 1)
    values = (a.speed_mps, a.accel_mps2, a.yaw_rate_rps, b.speed_mps, b.accel_mps2, b.yaw_rate_rps,
              float(np.hypot(*rel)), c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], np.cos(dh), np.sin(dh),
              min(cv_d, FAR_M), cv_ta, cv_tb, cv_ta - cv_tb,
              min(best[0], FAR_M), best[1], best[2], ta, tb, ta - tb,
              first_conflict[0], first_conflict[1], first_conflict[0] - first_conflict[1],
              conflicting / num_pairs, len(paths_a), len(paths_b), float(bool(paths_a)), float(bool(paths_b)))
    return np.asarray(values, np.float64)
