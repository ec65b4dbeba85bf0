"""Scene compliance as pure numpy (and shapely 2): collisions, gaps, time to collision,
post-encroachment time, off-road, kinematic feasibility, route progress, and a one-rollout summary.

Shapes: A = agents of one rollout, T = steps `dt_s` apart. Step t is at time t * dt_s, counted from
the first step of the arrays given. Positions are metres, headings radians (counter-clockwise from
+x), velocities m/s. Every function on tracks takes `valid` (A, T) bool: the entries of invalid
steps may hold anything (NaN included) and never reach a result; valid entries must be finite,
and a `ScenarioError` names the argument when they are not (or when a shape is wrong).

Layout, waymax style: the maths are pure functions on arrays (`overlaps`, `min_gap_m`,
`time_to_collision_s`, `post_encroachment`, `off_road`, `kinematics`, `progress_m`); results with
several parts are frozen dataclasses; `compliance_summary` combines them for one rollout and an
(influencer, reactor) pair into plain numbers.

Conventions:
- Footprints are oriented boxes, `length_m` along the heading. Boxes that only touch do not overlap
  (`overlaps`, `time_to_collision_s`, the PET occupancy test) but are 0 m apart (`min_gap_m`).
- Pairwise results are (A, A) or (A, A, T) and symmetric. The diagonal (an agent with itself) is
  False for overlaps and inf for gaps and TTC, so `gap[i].min()` is agent i's gap to the others.
- inf means "never": no step where both agents are valid, no collision within the TTC horizon, the
  second agent never reaching the conflict area. nan means "not defined": no conflict area, a
  kinematic quantity without enough valid neighbours. `as_dict()` writes both as None.
- TTC is exact, not sampled: under constant velocity with headings held, the separating-axis gaps
  of two boxes are linear in time, so the set of times at which they overlap is an open interval
  found in closed form (`overlap_interval_s`). TTC is its start, clamped at 0 (0 = overlapping now).
- PET: see `post_encroachment`. Times are sampled steps, so PET is a multiple of `dt_s`, and
  pet_s <= 0 exactly when both agents were inside the conflict area at one common step.
- Kinematics come from positions only (central finite differences) and are defined at steps whose
  neighbours are valid; undefined entries are NaN and False in the matching mask.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import shapely

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.road_edges import RoadEdges, off_road_wosac
from m2i_sim.scenario.geometry import box_corners, boxes_overlap

# Boxes closer than this to touching count as touching, not overlapping (as in `boxes_overlap`).
TOUCH_TOLERANCE_M = 1e-9
# Intersection areas at or below this are numerical slivers, not occupancy.
_SLIVER_AREA_M2 = 1e-9
# Waymax's kinematic-infeasibility limits (waymax.metrics.comfort.KinematicsInfeasibilityMetric).
WAYMAX_ACCEL_LIMIT_MPS2 = 10.4
WAYMAX_CURVATURE_LIMIT_1PM = 0.3


# ----------------------------------------------------------------------------------------------
# Input checks


@dataclasses.dataclass(frozen=True)
class _Tracks:
    """Checked tracks of one rollout; entries of invalid steps are replaced by 0, never NaN."""

    xy_m: np.ndarray  # (A, T, 2)
    heading_rad: np.ndarray  # (A, T)
    length_m: np.ndarray  # (A,), 1.0 for agents never valid
    width_m: np.ndarray  # (A,)
    valid: np.ndarray  # (A, T) bool
    velocity_mps: np.ndarray | None  # (A, T, 2)


def _shape_text(symbols: str, shape: tuple[int, ...]) -> str:
    """'(A, T, 2) = (3, 91, 2)' for messages."""
    sym = "(" + ", ".join(symbols.split()) + ("," if len(shape) == 1 else "") + ")"
    return f"{sym} = {shape}" if sym != str(shape) else sym


def _check_valid(name: str, value: object, ndim: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind != "b":
        raise ScenarioError(f"{name}: expected a bool array, got dtype {arr.dtype}")
    if arr.ndim != ndim:
        raise ScenarioError(f"{name}: expected {ndim} dimensions, got shape {arr.shape}")
    return arr


def _check_float(name: str, value: object, symbols: str, shape: tuple[int, ...],
                 mask: np.ndarray | None = None) -> np.ndarray:
    """A float array of exactly `shape`, finite where `mask` (broadcast from the left) is True.

    Returns a copy with the entries outside `mask` set to 0.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{name}: expected a float array ({exc})") from exc
    if arr.shape != shape:
        raise ScenarioError(f"{name}: expected shape {_shape_text(symbols, shape)}, got {arr.shape}")
    if mask is None:
        mask = np.ones(shape, bool)
    full_mask = np.broadcast_to(mask.reshape(mask.shape + (1,) * (arr.ndim - mask.ndim)), shape)
    bad = full_mask & ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ScenarioError(f"{name}: non-finite value at valid index {where}")
    return np.where(full_mask, arr, 0.0)


def _check_points(name: str, value: object, min_points: int = 2) -> np.ndarray:
    """A finite (n, 2) float array of at least `min_points` points (a polyline)."""
    n_points = np.shape(value)[0] if np.ndim(value) == 2 else 0
    points = _check_float(name, value, "n 2", (n_points, 2))
    if n_points < min_points:
        raise ScenarioError(f"{name}: expected (n, 2) with n >= {min_points}, got shape {np.shape(value)}")
    return points


def _check_size(name: str, value: object) -> float:
    """One positive finite length in metres."""
    try:
        size = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{name}: expected a number of metres, got {value!r}") from exc
    if not (math.isfinite(size) and size > 0):
        raise ScenarioError(f"{name}: expected a positive size, got {value!r}")
    return size


def _check_dt(name: str, value: float) -> float:
    if isinstance(value, bool) or not (isinstance(value, (int, float, np.floating, np.integer))
                                       and math.isfinite(value) and value > 0):
        raise ScenarioError(f"{name}: expected a positive number of seconds, got {value!r}")
    return float(value)


def _check_tracks(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
                  valid: np.ndarray, velocity_mps: np.ndarray | None = None) -> _Tracks:
    valid = _check_valid("valid", valid, 2)
    n_agents, n_steps = valid.shape
    xy = _check_float("xy_m", xy_m, "A T 2", (n_agents, n_steps, 2), valid)
    heading = _check_float("heading_rad", heading_rad, "A T", (n_agents, n_steps), valid)
    seen = valid.any(axis=1)  # (A,) agents valid at some step need a size
    sizes = []
    for name, value in (("length_m", length_m), ("width_m", width_m)):
        size = _check_float(name, value, "A", (n_agents,), seen)
        if (size[seen] <= 0).any():
            raise ScenarioError(f"{name}: expected positive sizes, got {size[seen].min()}")
        sizes.append(np.where(seen, size, 1.0))
    velocity = None
    if velocity_mps is not None:
        velocity = _check_float("velocity_mps", velocity_mps, "A T 2", (n_agents, n_steps, 2), valid)
    return _Tracks(xy, heading, sizes[0], sizes[1], valid, velocity)


def _check_index(name: str, value: int, n: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value < n:
        raise ScenarioError(f"{name}: expected an agent index in [0, {n}), got {value!r}")
    return int(value)


def _json_value(value: object) -> object:
    """Plain JSON value: non-finite floats become None, numpy scalars Python ones."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def dataclass_json(obj: object) -> dict[str, object]:
    """The fields of a dataclass of plain numbers as a JSON-ready dict (inf / nan -> None)."""
    return {f.name: _json_value(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


# ----------------------------------------------------------------------------------------------
# Footprints, overlaps, gaps


def footprints(x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray,
               width_m: np.ndarray) -> np.ndarray:
    """Oriented-box footprints as shapely Polygons; the arguments broadcast to a shape S.

    Returns an object array of shape S; entries with a non-finite input or a non-positive size are
    None (shapely's missing geometry: predicates on it are False, distances NaN).
    """
    x, y, heading, length, width = np.broadcast_arrays(
        *(np.asarray(v, dtype=float) for v in (x_m, y_m, heading_rad, length_m, width_m)))
    out = np.full(x.shape, None, dtype=object)
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(heading) & (length > 0) & (width > 0)
    ok &= np.isfinite(length) & np.isfinite(width)
    if ok.any():
        out[ok] = shapely.polygons(box_corners(x[ok], y[ok], heading[ok], length[ok], width[ok]))  # (N,)
    return out


def _pairs(n_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i, j) of the unordered pairs i < j, each (P,)."""
    return np.triu_indices(n_agents, 1)


def _symmetric(pair_values: np.ndarray, i: np.ndarray, j: np.ndarray, n_agents: int,
               diagonal: float | bool) -> np.ndarray:
    """Scatter (P, ...) values of pairs i < j into a symmetric (A, A, ...) array."""
    out = np.full((n_agents, n_agents) + pair_values.shape[1:], diagonal, dtype=pair_values.dtype)
    out[i, j] = pair_values
    out[j, i] = pair_values
    return out


def overlaps(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
             valid: np.ndarray) -> np.ndarray:
    """Which pairs of footprints overlap at each step: (A, T, 2), (A, T), (A,), (A,), (A, T) -> (A, A, T) bool.

    Symmetric, False on the diagonal and wherever either agent is invalid; touching is not overlapping.
    A centre-distance test (circumscribed circles) skips far pairs before the separating-axis test.
    """
    tr = _check_tracks(xy_m, heading_rad, length_m, width_m, valid)
    n_agents, n_steps = tr.valid.shape
    i, j = _pairs(n_agents)
    radius = 0.5 * np.hypot(tr.length_m, tr.width_m)  # (A,) circumscribed circles
    distance = np.linalg.norm(tr.xy_m[i] - tr.xy_m[j], axis=-1)  # (P, T)
    near = tr.valid[i] & tr.valid[j] & (distance < (radius[i] + radius[j])[:, None])
    p, t = np.nonzero(near)  # candidate (pair, step) entries
    hit = boxes_overlap(tr.xy_m[i[p], t], tr.heading_rad[i[p], t], tr.length_m[i[p]], tr.width_m[i[p]],
                        tr.xy_m[j[p], t], tr.heading_rad[j[p], t], tr.length_m[j[p]], tr.width_m[j[p]],
                        tolerance_m=TOUCH_TOLERANCE_M)
    pair_hits = np.zeros((len(i), n_steps), bool)
    pair_hits[p[hit], t[hit]] = True
    return _symmetric(pair_hits, i, j, n_agents, False)


def min_gap_m(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
              valid: np.ndarray) -> np.ndarray:
    """Smallest footprint-to-footprint distance of each pair over the steps where both are valid.

    Shapes as `overlaps`; returns (A, A) metres, symmetric: 0 for pairs that overlap or touch, inf
    for pairs never valid together and on the diagonal. Exact polygon distances (shapely), computed
    only at the steps that can hold a pair's minimum: a step is skipped when the circumscribed-circle
    lower bound on its gap exceeds the pair's smallest inscribed-circle upper bound.
    """
    tr = _check_tracks(xy_m, heading_rad, length_m, width_m, valid)
    n_agents, n_steps = tr.valid.shape
    i, j = _pairs(n_agents)
    outer = 0.5 * np.hypot(tr.length_m, tr.width_m)  # (A,) circle containing the box
    inner = 0.5 * np.minimum(tr.length_m, tr.width_m)  # (A,) circle inside the box
    both = tr.valid[i] & tr.valid[j]  # (P, T)
    distance = np.linalg.norm(tr.xy_m[i] - tr.xy_m[j], axis=-1)  # (P, T)
    lower = distance - (outer[i] + outer[j])[:, None]
    upper = np.where(both, np.maximum(distance - (inner[i] + inner[j])[:, None], 0.0), np.inf)
    best_upper = upper.min(axis=1, initial=np.inf)  # (P,)
    p, t = np.nonzero(both & (lower <= best_upper[:, None]))
    fp_i = footprints(tr.xy_m[i[p], t, 0], tr.xy_m[i[p], t, 1], tr.heading_rad[i[p], t], tr.length_m[i[p]],
                      tr.width_m[i[p]])
    fp_j = footprints(tr.xy_m[j[p], t, 0], tr.xy_m[j[p], t, 1], tr.heading_rad[j[p], t], tr.length_m[j[p]],
                      tr.width_m[j[p]])
    gaps = np.full((len(i), n_steps), np.inf)
    gaps[p, t] = shapely.distance(fp_i, fp_j)
    return _symmetric(gaps.min(axis=1, initial=np.inf), i, j, n_agents, np.inf)


# ----------------------------------------------------------------------------------------------
# Time to collision


def overlap_interval_s(center_a_m: np.ndarray, heading_a_rad: np.ndarray, velocity_a_mps: np.ndarray,
                       length_a_m: np.ndarray, width_a_m: np.ndarray, center_b_m: np.ndarray,
                       heading_b_rad: np.ndarray, velocity_b_mps: np.ndarray, length_b_m: np.ndarray,
                       width_b_m: np.ndarray,
                       tolerance_m: float = TOUCH_TOLERANCE_M) -> tuple[np.ndarray, np.ndarray]:
    """The open time interval (start_s, end_s) in which two boxes moving at constant velocity overlap.

    Args broadcast: centres and velocities (..., 2), headings and sizes (...). Headings are held.
    Returns (start_s, end_s), each (...), times from now (negative = in the past, +-inf allowed); the
    boxes overlap at time tau iff start_s < tau < end_s, so start_s >= end_s means never.

    The boxes overlap iff no edge normal n of either box separates them: |(c_b - c_a) . n| < r_a(n)
    + r_b(n). Under translation the left side is |s + q tau| with s, q fixed, so each axis allows an
    open interval of tau and the overlap set is their intersection.
    """
    offset = np.asarray(center_b_m, float) - np.asarray(center_a_m, float)  # (..., 2)
    closing = np.asarray(velocity_b_mps, float) - np.asarray(velocity_a_mps, float)  # (..., 2) b relative to a
    ha, hb = np.asarray(heading_a_rad, float), np.asarray(heading_b_rad, float)
    axes = np.stack([np.stack([np.cos(ha), np.sin(ha)], -1), np.stack([-np.sin(ha), np.cos(ha)], -1),
                     np.stack([np.cos(hb), np.sin(hb)], -1), np.stack([-np.sin(hb), np.cos(hb)], -1)],
                    axis=-2)  # (..., 4, 2): a forward, a left, b forward, b left
    la, wa = np.asarray(length_a_m, float) / 2, np.asarray(width_a_m, float) / 2
    lb, wb = np.asarray(length_b_m, float) / 2, np.asarray(width_b_m, float) / 2
    cos, sin = np.abs(np.cos(hb - ha)), np.abs(np.sin(hb - ha))
    # Sum of the two boxes' half extents projected on each normal (a box's own axis gives its half size).
    reach = np.stack(np.broadcast_arrays(la + lb * cos + wb * sin, wa + lb * sin + wb * cos,
                                         lb + la * cos + wa * sin, wb + la * sin + wa * cos),
                     axis=-1) - tolerance_m  # (..., 4)
    s = np.sum(offset[..., None, :] * axes, axis=-1)  # (..., 4) projected offset now
    q = np.sum(closing[..., None, :] * axes, axis=-1)  # (..., 4) its rate of change
    moving = np.abs(q) > 1e-12
    q_safe = np.where(moving, q, 1.0)
    t1, t2 = (-reach - s) / q_safe, (reach - s) / q_safe
    inside_now = np.abs(s) < reach
    lo = np.where(moving, np.minimum(t1, t2), np.where(inside_now, -np.inf, np.inf))
    hi = np.where(moving, np.maximum(t1, t2), np.where(inside_now, np.inf, -np.inf))
    return lo.max(axis=-1), hi.min(axis=-1)


def time_to_collision_s(xy_m: np.ndarray, heading_rad: np.ndarray, velocity_mps: np.ndarray,
                        length_m: np.ndarray, width_m: np.ndarray, valid: np.ndarray, horizon_s: float = 5.0,
                        step_s: float | None = None) -> np.ndarray:
    """Time to collision of every pair from every step, under constant velocity with headings held.

    Args: xy_m (A, T, 2), heading_rad (A, T), velocity_mps (A, T, 2), length_m (A,), width_m (A,),
    valid (A, T); horizon_s: the longest look-ahead; step_s: None for the exact time, or a grid step
    to report the first time k * step_s (k = 0, 1, ...) at which the projected boxes overlap, what a
    sampled check would find (it then misses overlaps shorter than a step, as sampling does).
    Returns (A, A, T) seconds, symmetric: 0 when overlapping now (or touching and closing), inf when
    no overlap within [0, horizon_s], when either agent is invalid at that step, and on the diagonal.
    """
    tr = _check_tracks(xy_m, heading_rad, length_m, width_m, valid, velocity_mps)
    horizon_s = _check_dt("horizon_s", horizon_s)
    if step_s is not None:
        step_s = _check_dt("step_s", step_s)
    n_agents, _ = tr.valid.shape
    i, j = _pairs(n_agents)
    start, end = overlap_interval_s(tr.xy_m[i], tr.heading_rad[i], tr.velocity_mps[i], tr.length_m[i, None],
                                    tr.width_m[i, None], tr.xy_m[j], tr.heading_rad[j], tr.velocity_mps[j],
                                    tr.length_m[j, None], tr.width_m[j, None])  # (P, T) each
    if step_s is None:
        ttc = np.maximum(start, 0.0)
    else:  # first grid time strictly after the start (0 when overlapping now)
        k = np.where(start < 0, 0.0, np.floor(np.where(np.isfinite(start), start, 0.0) / step_s) + 1)
        ttc = np.where(np.isposinf(start), np.inf, k * step_s)
    hit = tr.valid[i] & tr.valid[j] & (ttc < end) & (ttc <= horizon_s)
    return _symmetric(np.where(hit, ttc, np.inf), i, j, n_agents, np.inf)


# ----------------------------------------------------------------------------------------------
# Post-encroachment time


@dataclasses.dataclass(frozen=True)
class PetResult:
    """Post-encroachment time of a pair of agents (a, b) in their conflict area.

    first: who entered the conflict area first, 0 = a, 1 = b, -1 = nobody (no conflict area, or
        neither agent reached it).
    pet_s: entry of the second agent minus the last exit of the first; <= 0 when both were inside at
        one common step (an encroachment, typically a collision); inf when the second agent never
        reached the area within its valid steps; nan when `first` is -1.
    entry_a_s, exit_a_s, entry_b_s, exit_b_s: time of each agent's first and last step inside the
        area (nan for an agent that never was).
    conflict_area_m2: area of the conflict region (0 when none).
    """

    first: int
    pet_s: float
    entry_a_s: float
    exit_a_s: float
    entry_b_s: float
    exit_b_s: float
    conflict_area_m2: float

    @property
    def encroachment(self) -> bool:
        """Both agents were inside the conflict area at a common step."""
        return bool(self.pet_s <= 0)

    def as_dict(self) -> dict[str, object]:
        """JSON-ready fields (inf / nan -> None)."""
        return dataclass_json(self)


def _swept_area(footprints_valid: np.ndarray, path_xy_m: np.ndarray | None, width_m: float,
                name: str) -> shapely.Geometry:
    """Union of an agent's footprints, and of its path's corridor (its width, flat ends) when given."""
    parts = list(footprints_valid)
    if path_xy_m is not None:
        path = _check_points(name, path_xy_m)
        parts.append(shapely.buffer(shapely.linestrings(path), width_m / 2, cap_style="flat"))
    return shapely.union_all(np.array(parts, dtype=object)) if parts else shapely.Polygon()


def post_encroachment(xy_a_m: np.ndarray, heading_a_rad: np.ndarray, length_a_m: float, width_a_m: float,
                      valid_a: np.ndarray, xy_b_m: np.ndarray, heading_b_rad: np.ndarray, length_b_m: float,
                      width_b_m: float, valid_b: np.ndarray, dt_s: float, *,
                      path_a_xy_m: np.ndarray | None = None, path_b_xy_m: np.ndarray | None = None,
                      min_conflict_area_m2: float = 0.01) -> PetResult:
    """Post-encroachment time (PET) of agents a and b: xy (T, 2), heading (T,), valid (T,), sizes floats.

    The conflict area is the intersection of the two swept areas, each the union of the agent's
    footprints over its valid steps; with `path_*_xy_m` (n, 2), the corridor of that intended path
    (the agent's width, flat ends) is added to its swept area, so that an agent which stops short of
    the crossing still has one. An intersection smaller than `min_conflict_area_m2` is no conflict.
    An agent is inside the area at a valid step where its footprint overlaps it with positive area.

    Who is `first`: the agent whose first inside step is earlier; on a tie, the one whose last
    inside step is earlier; on a full tie, a. PET = (first inside step of the second) - (last inside
    step of the first), times dt_s. Edge cases:
    - no conflict area, or neither agent inside it (only possible with paths): first = -1, pet nan;
    - only one agent inside (only possible with paths: the other never got there within its valid
      steps, e.g. it yielded by stopping): first = that agent, pet inf;
    - an agent still inside at its last valid step counts as leaving at that step.
    Without paths both agents always reach a non-empty conflict area (each swept area covers it).
    With sampled steps the continuous-time PET lies in (pet_s - 2 dt_s, pet_s].
    """
    dt_s = _check_dt("dt_s", dt_s)
    if not (math.isfinite(min_conflict_area_m2) and min_conflict_area_m2 >= 0):
        raise ScenarioError(f"min_conflict_area_m2: expected >= 0, got {min_conflict_area_m2}")
    agents = []
    for tag, xy, heading, length, width, valid, path in (
            ("a", xy_a_m, heading_a_rad, length_a_m, width_a_m, valid_a, path_a_xy_m),
            ("b", xy_b_m, heading_b_rad, length_b_m, width_b_m, valid_b, path_b_xy_m)):
        mask = _check_valid(f"valid_{tag}", valid, 1)
        n_steps = mask.shape[0]
        xy = _check_float(f"xy_{tag}_m", xy, "T 2", (n_steps, 2), mask)
        heading = _check_float(f"heading_{tag}_rad", heading, "T", (n_steps,), mask)
        size = (_check_size(f"length_{tag}_m", length), _check_size(f"width_{tag}_m", width))
        steps = np.flatnonzero(mask)  # (V,)
        fps = footprints(xy[steps, 0], xy[steps, 1], heading[steps], size[0], size[1])  # (V,)
        agents.append((steps, fps, _swept_area(fps, path, size[1], f"path_{tag}_xy_m")))

    conflict = shapely.intersection(agents[0][2], agents[1][2])
    area = float(shapely.area(conflict))
    nan = float("nan")
    if area < min_conflict_area_m2 or area == 0:
        return PetResult(-1, nan, nan, nan, nan, nan, 0.0)
    shapely.prepare(conflict)
    spans = []  # (first, last) inside step of each agent, or None
    for steps, fps, _ in agents:
        touching = shapely.intersects(conflict, fps)
        inside = touching.copy()
        inside[touching] = shapely.area(shapely.intersection(fps[touching], conflict)) > _SLIVER_AREA_M2
        inside_steps = steps[inside]
        spans.append((int(inside_steps[0]), int(inside_steps[-1])) if len(inside_steps) else None)

    def times(span: tuple[int, int] | None) -> tuple[float, float]:
        return (span[0] * dt_s, span[1] * dt_s) if span else (nan, nan)

    entry_a, exit_a = times(spans[0])
    entry_b, exit_b = times(spans[1])
    if spans[0] is None and spans[1] is None:
        first, pet = -1, nan
    elif spans[0] is None or spans[1] is None:
        first, pet = (1 if spans[0] is None else 0), float("inf")
    else:
        first = 0 if spans[0] <= spans[1] else 1  # by entry step, then exit step; full tie: a
        second = 1 - first
        pet = (spans[second][0] - spans[first][1]) * dt_s
    return PetResult(first, pet, entry_a, exit_a, entry_b, exit_b, area)


# ----------------------------------------------------------------------------------------------
# Off-road


def drivable_area(lane_centres_m: Sequence[np.ndarray], half_width_m: float | Sequence[float]) -> shapely.Geometry:
    """The drivable area as one shapely geometry: lane centre lines (N_i, 2) buffered by their half widths.

    `half_width_m` is one value for all lanes or one per lane. Line ends are cut flat (a dead end does
    not extend past its last point), bends are rounded. The result is prepared for fast predicates.
    Lanes meeting at an angle leave a thin wedge uncovered on the outside of the joint: keep the
    `off_road` tolerance above it, or pass connected lanes as one polyline.
    """
    if len(lane_centres_m) == 0:
        raise ScenarioError("lane_centres_m: expected at least one lane")
    widths = np.broadcast_to(np.asarray(half_width_m, dtype=float), (len(lane_centres_m),)) \
        if np.ndim(half_width_m) == 0 else np.asarray(half_width_m, dtype=float)
    if widths.shape != (len(lane_centres_m),):
        raise ScenarioError(f"half_width_m: expected one value or {len(lane_centres_m)}, got {widths.shape[0]}")
    if not (np.isfinite(widths).all() and (widths > 0).all()):
        raise ScenarioError(f"half_width_m: expected positive widths, got {widths}")
    lines = []
    for k, centre in enumerate(lane_centres_m):
        lines.append(shapely.linestrings(_check_points(f"lane_centres_m[{k}]", centre)))
    area = shapely.union_all(shapely.buffer(np.array(lines, dtype=object), widths, cap_style="flat"))
    shapely.prepare(area)
    return area


def off_road(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
             valid: np.ndarray, area: shapely.Geometry, tolerance_m2: float = 0.5) -> np.ndarray:
    """Whether each footprint leaves the drivable `area` by more than `tolerance_m2` of its area.

    Shapes as `overlaps`; returns (A, T) bool, False at invalid steps. `area` is prepared in place
    (shapely caches an index on it; the geometry itself does not change).
    """
    tr = _check_tracks(xy_m, heading_rad, length_m, width_m, valid)
    if not isinstance(area, shapely.Geometry):
        raise ScenarioError(f"area: expected a shapely geometry, got {type(area).__name__}")
    if not (math.isfinite(tolerance_m2) and tolerance_m2 >= 0):
        raise ScenarioError(f"tolerance_m2: expected >= 0, got {tolerance_m2}")
    shapely.prepare(area)
    a, t = np.nonzero(tr.valid)
    fps = footprints(tr.xy_m[a, t, 0], tr.xy_m[a, t, 1], tr.heading_rad[a, t], tr.length_m[a], tr.width_m[a])
    out = np.zeros(tr.valid.shape, bool)
    partly_out = ~shapely.covers(area, fps)  # fully covered footprints are on the road
    outside_m2 = shapely.area(shapely.difference(fps[partly_out], area))
    out[a[partly_out], t[partly_out]] = outside_m2 > tolerance_m2
    return out


# ----------------------------------------------------------------------------------------------
# Kinematics


@dataclasses.dataclass(frozen=True)
class Kinematics:
    """Kinematic quantities from positions by central differences, each (A, T); NaN where undefined.

    With d(t) = p(t + 1) - p(t) (the displacement over the step after t):
    speed_mps: |d(t - 1) + d(t)| / (2 dt); accel_mps2: |d(t) - d(t - 1)| / dt^2, the magnitude of
    the acceleration vector (longitudinal and lateral); lon_accel_mps2: (|d(t)| - |d(t - 1)|) / dt^2,
    the rate of change of speed (signed, negative when braking); all three need steps t - 1, t, t + 1
    valid (`speed_valid`, `accel_valid`). jerk_mps3: the magnitude of (a(t + 1) - a(t - 1)) / (2 dt),
    the acceleration vector's rate of change (so steady circling has jerk v^3 / r^2), needs t - 2 ..
    t + 2 valid. curvature_1pm: the signed curvature (left positive) of the circle through p(t - 1),
    p(t), p(t + 1), 2 (d(t - 1) x d(t)) / (|d(t - 1)| |d(t)| |d(t - 1) + d(t)|), exact for points on a
    circle; undefined where either step's speed is below `min_speed_mps` (no meaningful heading).
    """

    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    lon_accel_mps2: np.ndarray
    jerk_mps3: np.ndarray
    curvature_1pm: np.ndarray
    speed_valid: np.ndarray  # (A, T) bool, also the mask of accel_mps2 and lon_accel_mps2
    jerk_valid: np.ndarray
    curvature_valid: np.ndarray

    @property
    def accel_valid(self) -> np.ndarray:
        """Where accel_mps2 and lon_accel_mps2 are defined (the same steps as the speed)."""
        return self.speed_valid


def kinematics(xy_m: np.ndarray, valid: np.ndarray, dt_s: float, min_speed_mps: float = 1.0) -> Kinematics:
    """Speed, acceleration, jerk and curvature of each agent: xy_m (A, T, 2), valid (A, T) -> Kinematics."""
    valid = _check_valid("valid", valid, 2)
    n_agents, n_steps = valid.shape
    xy = _check_float("xy_m", xy_m, "A T 2", (n_agents, n_steps, 2), valid)
    dt_s = _check_dt("dt_s", dt_s)
    if not (math.isfinite(min_speed_mps) and min_speed_mps >= 0):
        raise ScenarioError(f"min_speed_mps: expected >= 0, got {min_speed_mps}")
    nan = np.full((n_agents, n_steps), np.nan)
    speed, accel, lon, jerk, curvature = nan.copy(), nan.copy(), nan.copy(), nan.copy(), nan.copy()
    mask3 = np.zeros((n_agents, n_steps), bool)
    jerk_valid = np.zeros_like(mask3)
    curvature_valid = np.zeros_like(mask3)
    if n_steps >= 3:
        mask3[:, 1:-1] = valid[:, :-2] & valid[:, 1:-1] & valid[:, 2:]
        d_before, d_after = np.diff(xy, axis=1)[:, :-1], np.diff(xy, axis=1)[:, 1:]  # (A, T - 2, 2) at t = 1..T-2
        len_before, len_after = np.linalg.norm(d_before, axis=-1), np.linalg.norm(d_after, axis=-1)
        chord = np.linalg.norm(d_before + d_after, axis=-1)  # (A, T - 2)
        acc_vec = (d_after - d_before) / dt_s**2  # (A, T - 2, 2)
        inner = mask3[:, 1:-1]
        speed[:, 1:-1] = np.where(inner, chord / (2 * dt_s), np.nan)
        accel[:, 1:-1] = np.where(inner, np.linalg.norm(acc_vec, axis=-1), np.nan)
        lon[:, 1:-1] = np.where(inner, (len_after - len_before) / dt_s**2, np.nan)
        moving = inner & (np.minimum(len_before, len_after) >= max(min_speed_mps * dt_s, 1e-9))
        cross = d_before[..., 0] * d_after[..., 1] - d_before[..., 1] * d_after[..., 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            kappa = 2 * cross / (len_before * len_after * chord)
        curvature_valid[:, 1:-1] = moving & np.isfinite(kappa)
        curvature[:, 1:-1] = np.where(curvature_valid[:, 1:-1], kappa, np.nan)
        if n_steps >= 5:  # jerk at t = 2..T-3 from accelerations at t - 1 and t + 1
            jerk_valid[:, 2:-2] = mask3[:, 1:-3] & mask3[:, 3:-1]
            dj = np.linalg.norm(acc_vec[:, 2:] - acc_vec[:, :-2], axis=-1) / (2 * dt_s)  # (A, T - 4)
            jerk[:, 2:-2] = np.where(jerk_valid[:, 2:-2], dj, np.nan)
    return Kinematics(speed, accel, lon, jerk, curvature, mask3, jerk_valid, curvature_valid)


@dataclasses.dataclass(frozen=True)
class Feasibility:
    """Per-agent extremes of `Kinematics` and whether they stay within limits, each (A,).

    Maxima over the defined steps; NaN for an agent with none, whose flags are then True (nothing
    infeasible was seen). The flags compare the acceleration magnitude and |curvature| with the
    limits (<= passes). Waymax applies the same numbers (10.4 m/s^2, 0.3 1/m) to its inverse bicycle
    model's longitudinal acceleration and steering curvature, so `accel_ok` here is stricter in turns.
    """

    max_accel_mps2: np.ndarray
    max_abs_lon_accel_mps2: np.ndarray
    max_abs_curvature_1pm: np.ndarray
    max_jerk_mps3: np.ndarray
    accel_ok: np.ndarray  # bool
    curvature_ok: np.ndarray  # bool


def _masked_max(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Max over axis 1 where mask, NaN for rows without any: (A, T) -> (A,)."""
    out = np.where(mask, values, -np.inf).max(axis=1, initial=-np.inf)
    return np.where(mask.any(axis=1), out, np.nan)


def feasibility(kin: Kinematics, accel_limit_mps2: float = WAYMAX_ACCEL_LIMIT_MPS2,
                curvature_limit_1pm: float = WAYMAX_CURVATURE_LIMIT_1PM) -> Feasibility:
    """Per-agent kinematic extremes and feasibility flags (see `Feasibility`)."""
    max_accel = _masked_max(kin.accel_mps2, kin.accel_valid)
    max_curvature = _masked_max(np.abs(kin.curvature_1pm), kin.curvature_valid)
    return Feasibility(max_accel_mps2=max_accel,
                       max_abs_lon_accel_mps2=_masked_max(np.abs(kin.lon_accel_mps2), kin.accel_valid),
                       max_abs_curvature_1pm=max_curvature,
                       max_jerk_mps3=_masked_max(kin.jerk_mps3, kin.jerk_valid),
                       accel_ok=~(max_accel > accel_limit_mps2),
                       curvature_ok=~(max_curvature > curvature_limit_1pm))


# ----------------------------------------------------------------------------------------------
# Route progress


def progress_m(xy_m: np.ndarray, valid: np.ndarray, route_xy_m: np.ndarray) -> float:
    """Arc length along a route polyline from the first to the last valid position, both projected.

    Args: xy_m (T, 2), valid (T,), route_xy_m (n, 2) with n >= 2. Positions project onto the nearest
    point of the polyline's segments (clamped at its ends). Signed: negative when the agent moved back
    along the route. NaN without any valid step.
    """
    valid = _check_valid("valid", valid, 1)
    xy = _check_float("xy_m", xy_m, "T 2", (valid.shape[0], 2), valid)
    route = _check_points("route_xy_m", route_xy_m)
    steps = np.flatnonzero(valid)
    if len(steps) == 0:
        return float("nan")
    s = shapely.line_locate_point(shapely.linestrings(route), shapely.points(xy[[steps[0], steps[-1]]]))
    return float(s[1] - s[0])


# ----------------------------------------------------------------------------------------------
# One rollout's summary


@dataclasses.dataclass(frozen=True)
class ComplianceSummary:
    """Scene compliance of one rollout for its (influencer, reactor) pair, as plain numbers.

    collided: the reactor overlaps some agent at some step; first_collision_s: the first such time
    (nan if none); pair_collision: the reactor overlaps the influencer at some step;
    num_colliding_pairs: pairs of any agents that overlap at some step.
    min_gap_m, min_ttc_s: of the pair over all steps (0 once they overlap; inf: never valid together /
    never on a collision course within the TTC horizon). pet: `post_encroachment` with a = influencer,
    b = reactor; pet_s and passed_first (0 for the influencer, 1 for the reactor, -1 for no conflict)
    are read off it.
    reactor_off_road_steps: None without a drivable area. reactor_off_road_wosac_steps: the steps off the
    road by Waymo's Sim Agents definition (`road_edges.off_road_wosac`), None without road edges.
    reactor_*: `feasibility` of the reactor.
    """

    influencer: int
    reactor: int
    collided: bool
    first_collision_s: float
    pair_collision: bool
    num_colliding_pairs: int
    min_gap_m: float
    min_ttc_s: float
    pet: PetResult
    reactor_off_road_steps: int | None
    reactor_max_accel_mps2: float
    reactor_max_abs_lon_accel_mps2: float
    reactor_max_abs_curvature_1pm: float
    reactor_max_jerk_mps3: float
    reactor_accel_ok: bool
    reactor_curvature_ok: bool
    reactor_off_road_wosac_steps: int | None = None

    @property
    def pet_s(self) -> float:
        return self.pet.pet_s

    @property
    def passed_first(self) -> int:
        return self.pet.first

    def as_dict(self) -> dict[str, object]:
        """JSON-ready fields (inf / nan -> None), with the PET as `pet_s` and `passed_first`."""
        out = {f.name: _json_value(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "pet"}
        out["pet_s"], out["passed_first"] = _json_value(self.pet_s), _json_value(self.passed_first)
        return out


def compliance_summary(xy_m: np.ndarray, heading_rad: np.ndarray, velocity_mps: np.ndarray, length_m: np.ndarray,
                       width_m: np.ndarray, valid: np.ndarray, dt_s: float, pair: tuple[int, int],
                       area: shapely.Geometry | None = None, *, ttc_horizon_s: float = 5.0,
                       paths_xy_m: tuple[np.ndarray | None, np.ndarray | None] | None = None,
                       off_road_tolerance_m2: float = 0.5, accel_limit_mps2: float = WAYMAX_ACCEL_LIMIT_MPS2,
                       curvature_limit_1pm: float = WAYMAX_CURVATURE_LIMIT_1PM,
                       road_edges: RoadEdges | None = None) -> ComplianceSummary:
    """Compliance of one rollout: tracks as `time_to_collision_s`, `pair` = (influencer, reactor).
    With `road_edges` the reactor's off-road steps are also counted by WOSAC's definition.

    `paths_xy_m` = (influencer path, reactor path), each (n, 2) or None, is passed to
    `post_encroachment` (see there: it lets a reactor that stops short still count as yielding).
    """
    tr = _check_tracks(xy_m, heading_rad, length_m, width_m, valid, velocity_mps)
    dt_s = _check_dt("dt_s", dt_s)
    n_agents = tr.valid.shape[0]
    if len(pair) != 2:
        raise ScenarioError(f"pair: expected (influencer, reactor), got {pair!r}")
    inf_i, rea = _check_index("pair[0]", pair[0], n_agents), _check_index("pair[1]", pair[1], n_agents)
    if inf_i == rea:
        raise ScenarioError(f"pair: influencer and reactor must differ, got {pair!r}")
    args = (tr.xy_m, tr.heading_rad, tr.length_m, tr.width_m, tr.valid)

    hits = overlaps(*args)  # (A, A, T)
    reactor_hits = hits[rea].any(axis=0)  # (T,)
    collision_steps = np.flatnonzero(reactor_hits)
    sub = [inf_i, rea]
    gap = min_gap_m(tr.xy_m[sub], tr.heading_rad[sub], tr.length_m[sub], tr.width_m[sub], tr.valid[sub])
    ttc = time_to_collision_s(tr.xy_m[sub], tr.heading_rad[sub], tr.velocity_mps[sub], tr.length_m[sub],
                              tr.width_m[sub], tr.valid[sub], horizon_s=ttc_horizon_s)
    paths = paths_xy_m if paths_xy_m is not None else (None, None)
    pet = post_encroachment(tr.xy_m[inf_i], tr.heading_rad[inf_i], tr.length_m[inf_i], tr.width_m[inf_i],
                            tr.valid[inf_i], tr.xy_m[rea], tr.heading_rad[rea], tr.length_m[rea], tr.width_m[rea],
                            tr.valid[rea], dt_s, path_a_xy_m=paths[0], path_b_xy_m=paths[1])
    off_road_steps = None
    if area is not None:
        off = off_road(*(x[[rea]] for x in args), area=area, tolerance_m2=off_road_tolerance_m2)
        off_road_steps = int(off.sum())
    wosac_steps = None
    if road_edges is not None:
        wosac_steps = int(off_road_wosac(*(x[[rea]] for x in args), edges=road_edges).sum())
    feas = feasibility(kinematics(tr.xy_m[[rea]], tr.valid[[rea]], dt_s), accel_limit_mps2, curvature_limit_1pm)
    return ComplianceSummary(
        influencer=inf_i, reactor=rea,
        collided=bool(reactor_hits.any()),
        first_collision_s=float(collision_steps[0] * dt_s) if len(collision_steps) else float("nan"),
        pair_collision=bool(hits[inf_i, rea].any()),
        num_colliding_pairs=int(np.triu(hits.any(axis=2), 1).sum()),
        min_gap_m=float(gap[0, 1]), min_ttc_s=float(ttc[0, 1].min(initial=np.inf)),
        pet=pet,
        reactor_off_road_steps=off_road_steps, reactor_off_road_wosac_steps=wosac_steps,
        reactor_max_accel_mps2=float(feas.max_accel_mps2[0]),
        reactor_max_abs_lon_accel_mps2=float(feas.max_abs_lon_accel_mps2[0]),
        reactor_max_abs_curvature_1pm=float(feas.max_abs_curvature_1pm[0]),
        reactor_max_jerk_mps3=float(feas.max_jerk_mps3[0]),
        reactor_accel_ok=bool(feas.accel_ok[0]), reactor_curvature_ok=bool(feas.curvature_ok[0]))
