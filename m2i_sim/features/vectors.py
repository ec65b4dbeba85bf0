"""Vector polylines (VectorNet): agents' histories, road pieces, and the influencer's future.

Every polyline is an array of at most V vectors with C channels and a mask; vectors that do not
exist (an invalid history step, padding) are masked False. Their channels are zero, but consumers
must read the mask: a zero vector is never data.

Channel layout (C = NUM_CHANNELS = 29), all in the target agent's frame:

  0:2   START_XY      start point of the vector, metres
  2:4   END_XY        end point, metres
  4:6   HEADING       sin, cos of the heading at the end (agents: box yaw; road / future: vector direction)
  6:8   VELOCITY      vx, vy at the end, m/s (road: 0)
  8     LENGTH        box length, m (road: 0; influencer future: the influencer's if known, else 0)
  9     WIDTH         box width, m (same rule)
  10:15 AGENT_TYPE    one-hot of `AgentType` 0..4 (road: all 0)
  15    TIME          time of the end point relative to now, seconds (history -0.9..0, future 0.1..8, road 0)
  16:20 ROLE          one-hot: TARGET, OTHER (the other interacting agent), INFLUENCER_FUTURE, CONTEXT
                      (any other agent); road: all 0
  20:29 POLYLINE_TYPE one-hot: AGENT, then each `RoadType` 1..7 in order, then INFLUENCER_FUTURE

Agent history vectors sit in fixed slots: vector j (0..9) ends at history step j + 1 and starts at step j
(or, when step j is invalid, at step j + 1 itself: a zero-length vector). It is real iff step j + 1 is valid,
so slot j always means the same time and a missing step is a masked slot.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from m2i_sim.features import map_cache
from m2i_sim.features.config import NUM_HISTORY_STEPS, NUM_HISTORY_VECTORS, FeatureConfig
from m2i_sim.features.frame import AgentFrame
from m2i_sim.features.goals import resample_polyline
from m2i_sim.scenario.types import AgentType, RoadMap, RoadType, Tracks

START_XY = slice(0, 2)
END_XY = slice(2, 4)
HEADING = slice(4, 6)
VELOCITY = slice(6, 8)
LENGTH = 8
WIDTH = 9
AGENT_TYPE = slice(10, 10 + len(AgentType))  # 10:15
TIME = 15
ROLE = slice(16, 20)
POLYLINE_TYPE = slice(20, 20 + 1 + len(RoadType) + 1)  # 20:29
NUM_CHANNELS = 29

# ROLE one-hot offsets
ROLE_TARGET, ROLE_OTHER, ROLE_INFLUENCER_FUTURE, ROLE_CONTEXT = 0, 1, 2, 3
# POLYLINE_TYPE one-hot offsets: AGENT, RoadType r at offset r (1..7), INFLUENCER_FUTURE last
PTYPE_AGENT = 0
PTYPE_INFLUENCER_FUTURE = 1 + len(RoadType)  # 8


def polyline_type_offset(road_type: int) -> int:
    """POLYLINE_TYPE offset of a `RoadType` code (RoadType values start at 1)."""
    return int(road_type)


@dataclasses.dataclass(frozen=True, eq=False)
class Polyline:
    """One unpadded polyline.

    Attributes:
      vectors:    (V, C) float32, already padded to the config's V.
      mask:       (V,) bool.
      distance_m: closest approach of its real vectors to the target agent now (for ranking).
    """

    vectors: np.ndarray
    mask: np.ndarray
    distance_m: float


def _empty(num_vectors: int) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((num_vectors, NUM_CHANNELS), np.float32), np.zeros(num_vectors, bool)


def _segment_distance_m(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """(n, 2), (n, 2) -> (n,) distance from the origin to each segment."""
    d = end - start
    length2 = np.maximum((d * d).sum(-1), 1e-12)
    t = np.clip(-(start * d).sum(-1) / length2, 0.0, 1.0)
    closest = start + t[:, None] * d  # (n, 2)
    return np.hypot(closest[:, 0], closest[:, 1])


def agent_polyline(tracks: Tracks, agent: int, history: np.ndarray, frame: AgentFrame, role: int,
                   config: FeatureConfig, dt_s: float) -> Polyline | None:
    """The history polyline of one agent, or None when it has no valid step after the first.

    `history` is (11,) int: the scene step of each history slot, -1 where the scene has no such step.
    """
    vectors, mask, distance, has_line = agent_polylines(tracks, np.array([agent]), history, frame,
                                                        np.array([role]), config, dt_s)
    return Polyline(vectors[0], mask[0], float(distance[0])) if has_line[0] else None


def agent_polylines(tracks: Tracks, agents: np.ndarray, history: np.ndarray, frame: AgentFrame,
                    roles: np.ndarray, config: FeatureConfig,
                    dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`agent_polyline` of n agents at once (the builder's path: one set of array ops for all agents).

    Args: agents (n,) indices, roles (n,) ROLE offsets, the rest as in `agent_polyline`.
    Returns vectors (n, V, C) float32, mask (n, V) bool, distance_m (n,) (distance of the last valid
    position now; 0 where there is none) and has_line (n,) bool (False: `agent_polyline` gives None,
    and that agent's rows are all zeros).
    """
    agents = np.asarray(agents, np.int64)
    n, n_vec = len(agents), NUM_HISTORY_VECTORS
    exists = history >= 0
    steps = np.where(exists, history, 0)
    valid = exists & tracks.valid[agents][:, steps]  # (n, 11)
    has_line = valid[:, 1:].any(axis=1)  # (n,)
    xy = frame.points_to_local(np.stack([tracks.x_m[agents][:, steps], tracks.y_m[agents][:, steps]], -1))  # (n, 11, 2)
    vel = frame.vectors_to_local(np.stack([tracks.vx_mps[agents][:, steps], tracks.vy_mps[agents][:, steps]], -1))
    heading = frame.headings_to_local(tracks.heading_rad[agents][:, steps][:, 1:])  # (n, 10) at the vector ends
    start_xy = np.where(valid[:, :-1, None], xy[:, :-1], xy[:, 1:])  # (n, 10, 2): a missing start gives a point vector

    vectors = np.zeros((n, config.max_vectors, NUM_CHANNELS), np.float32)  # (n, V, C)
    mask = np.zeros((n, config.max_vectors), bool)
    mask[:, :n_vec] = valid[:, 1:]
    v = vectors[:, :n_vec]  # (n, 10, C) view
    v[..., START_XY] = start_xy
    v[..., END_XY] = xy[:, 1:]
    v[..., HEADING.start] = np.sin(heading)
    v[..., HEADING.start + 1] = np.cos(heading)
    v[..., VELOCITY] = vel[:, 1:]
    v[..., LENGTH] = tracks.length_m[agents][:, None]
    v[..., WIDTH] = tracks.width_m[agents][:, None]
    rows = np.arange(n)
    v[rows, :, AGENT_TYPE.start + tracks.agent_type[agents].astype(np.int64)] = 1.0
    v[..., TIME] = (np.arange(1, NUM_HISTORY_STEPS) - (NUM_HISTORY_STEPS - 1)) * dt_s
    v[rows, :, ROLE.start + np.asarray(roles, np.int64)] = 1.0
    v[..., POLYLINE_TYPE.start + PTYPE_AGENT] = 1.0
    v[~mask[:, :n_vec]] = 0.0  # masked slots carry nothing (an agent without a line: all zeros)
    last = NUM_HISTORY_STEPS - 1 - np.argmax(valid[:, ::-1], axis=1)  # (n,) last valid slot
    end = xy[rows, last]  # (n, 2)
    distance = np.where(valid.any(axis=1), np.hypot(end[:, 0], end[:, 1]), 0.0)  # (n,)
    return vectors, mask, distance, has_line


@dataclasses.dataclass(frozen=True, eq=False)
class RoadPieces:
    """A map's polylines resampled into vectors of <= road_vector_length_m, in the SCENE frame (N vectors).

    Agent-independent, so it is computed once per (map, length) and reused by every sample of a scene and
    every replan of a closed loop (see `road_pieces` and `map_cache`); the arrays are read-only.

    Attributes:
      start_m, end_m: (N, 2); polyline: (N,) index of the map polyline; road_type: (N,) `RoadType` codes.
    """

    start_m: np.ndarray
    end_m: np.ndarray
    polyline: np.ndarray
    road_type: np.ndarray


def road_pieces(road: RoadMap, vector_length_m: float) -> RoadPieces:
    """The map cut into short vectors: computed once per RoadMap object and length (`map_cache`), read-only."""
    return map_cache.cached(road, ("road_pieces", float(vector_length_m)),
                            lambda: _cut_road(road, float(vector_length_m)))


def _cut_road(road: RoadMap, vector_length_m: float) -> RoadPieces:
    starts, ends, owner = [], [], []
    for i in range(road.num_polylines):
        pts = resample_polyline(road.polyline(i).astype(np.float64), vector_length_m)  # (m, 2)
        if len(pts) == 1:
            pts = np.concatenate([pts, pts])  # (2, 2): single-point features become one point vector
        starts.append(pts[:-1])
        ends.append(pts[1:])
        owner.append(np.full(len(pts) - 1, i))
    if starts:
        polyline = np.concatenate(owner)
        arrays = (np.concatenate(starts), np.concatenate(ends), polyline, road.polyline_type[polyline].astype(np.int64))
    else:
        arrays = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64))
    return RoadPieces(*(map_cache.freeze(a) for a in arrays))


def road_polylines(pieces: RoadPieces, frame: AgentFrame,
                   config: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Road vectors within radius_m of the agent, grouped into polylines of at most V vectors.

    Each run of consecutive kept vectors of one map polyline is cut into chunks of V; polylines come out
    in map order. Returns vectors (L_r, V, C) float32, mask (L_r, V) bool, distance_m (L_r,) (closest approach).
    """
    V = config.max_vectors
    start = frame.points_to_local(pieces.start_m)  # (N, 2)
    end = frame.points_to_local(pieces.end_m)  # (N, 2)
    dist = _segment_distance_m(start, end)  # (N,)
    keep = np.flatnonzero(dist <= config.radius_m)  # (K,)
    if len(keep) == 0:
        return np.zeros((0, V, NUM_CHANNELS), np.float32), np.zeros((0, V), bool), np.zeros(0)
    owner = pieces.polyline[keep]
    new_run = np.concatenate([[True], (np.diff(keep) > 1) | (np.diff(owner) != 0)])  # (K,)
    run_start = np.flatnonzero(new_run)
    run_id = np.cumsum(new_run) - 1  # (K,)
    pos = np.arange(len(keep)) - run_start[run_id]  # position within the run
    chunk_key = run_id * (len(keep) + 1) + pos // V
    new_chunk = np.concatenate([[True], np.diff(chunk_key) != 0])
    line = np.cumsum(new_chunk) - 1  # (K,) output polyline of each vector
    slot = pos % V
    count = int(line[-1]) + 1

    s, e = start[keep], end[keep]
    d = e - s
    length = np.hypot(d[:, 0], d[:, 1])
    safe = np.maximum(length, 1e-12)
    rows = np.zeros((len(keep), NUM_CHANNELS), np.float32)  # (K, C) the kept vectors, then one scatter
    rows[:, START_XY] = s
    rows[:, END_XY] = e
    rows[:, HEADING.start] = np.where(length > 0, d[:, 1] / safe, 0.0)
    rows[:, HEADING.start + 1] = np.where(length > 0, d[:, 0] / safe, 1.0)
    rows[np.arange(len(keep)), POLYLINE_TYPE.start + pieces.road_type[keep]] = 1.0  # offset r for RoadType r
    vectors = np.zeros((count, V, NUM_CHANNELS), np.float32)  # (L_r, V, C)
    vectors[line, slot] = rows
    mask = np.zeros((count, V), bool)
    mask[line, slot] = True
    distance = np.minimum.reduceat(dist[keep], np.flatnonzero(new_chunk))  # (L_r,)
    return vectors, mask, distance


@functools.lru_cache(maxsize=32)
def _future_vector_steps(num_steps: int, num_vectors: int) -> tuple[np.ndarray, np.ndarray]:
    """The (start, end) future steps of the influencer-future vectors (computed once per size, read-only)."""
    idx = np.unique(np.linspace(0, num_steps - 1, num_vectors + 1).round().astype(int))  # (<= V+1,)
    a, b = idx[:-1].copy(), idx[1:].copy()
    a.flags.writeable = b.flags.writeable = False
    return a, b


def influencer_future_polyline(future_local_m: np.ndarray, future_valid: np.ndarray, config: FeatureConfig,
                               dt_s: float, length_m: float = 0.0, width_m: float = 0.0,
                               agent_type: int | None = None) -> Polyline | None:
    """The influencer's future (T_f, 2) in the agent frame, subsampled into V vectors.

    Vector k joins future steps idx[k] -> idx[k + 1] with idx = linspace(0, T_f - 1, V + 1); it is real
    iff both steps are valid.
    """
    V = config.max_vectors
    a, b = _future_vector_steps(len(future_local_m), V)  # (n,) each, n <= V
    mask_n = future_valid[a] & future_valid[b]
    if not mask_n.any():
        return None
    start, end = future_local_m[a], future_local_m[b]  # (n, 2)
    d = end - start
    length = np.hypot(d[:, 0], d[:, 1])
    vectors, mask = _empty(V)
    n = len(a)
    mask[:n] = mask_n
    vectors[:n, START_XY] = start
    vectors[:n, END_XY] = end
    vectors[:n, HEADING.start] = np.where(length > 0, d[:, 1] / np.maximum(length, 1e-12), 0.0)
    vectors[:n, HEADING.start + 1] = np.where(length > 0, d[:, 0] / np.maximum(length, 1e-12), 1.0)
    vectors[:n, VELOCITY] = d / ((b - a)[:, None] * dt_s)
    vectors[:n, LENGTH] = length_m
    vectors[:n, WIDTH] = width_m
    if agent_type is not None:
        vectors[:n, AGENT_TYPE.start + int(agent_type)] = 1.0
    vectors[:n, TIME] = (b + 1) * dt_s  # future step i is (i + 1) steps after now
    vectors[:n, ROLE.start + ROLE_INFLUENCER_FUTURE] = 1.0
    vectors[:n, POLYLINE_TYPE.start + PTYPE_INFLUENCER_FUTURE] = 1.0
    vectors[:n][~mask_n] = 0.0
    distance = float(_segment_distance_m(start[mask_n], end[mask_n]).min())
    return Polyline(vectors, mask, distance)
