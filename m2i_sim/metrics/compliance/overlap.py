"""Footprints as shapely polygons, and which pairs of them overlap or how close they come.

Pairwise results are (A, A, ...) and symmetric (`symmetric`); the helpers `pairs` and `symmetric`
are shared with the time to collision.
"""

from __future__ import annotations

import numpy as np
import shapely

from m2i_sim.metrics.compliance.checks import check_tracks
from m2i_sim.scenario.geometry import Boxes, box_corners, boxes_overlap

# Boxes closer than this to touching count as touching, not overlapping (as in `boxes_overlap`).
TOUCH_TOLERANCE_M = 1e-9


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


def pairs(n_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i, j) of the unordered pairs i < j, each (P,)."""
    return np.triu_indices(n_agents, 1)


def symmetric(pair_values: np.ndarray, i: np.ndarray, j: np.ndarray, n_agents: int,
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
    xy, heading, length, width, valid, _ = check_tracks(xy_m, heading_rad, length_m, width_m, valid)
    n_agents, n_steps = valid.shape
    i, j = pairs(n_agents)
    radius = 0.5 * np.hypot(length, width)  # (A,) circumscribed circles
    distance = np.linalg.norm(xy[i] - xy[j], axis=-1)  # (P, T)
    near = valid[i] & valid[j] & (distance < (radius[i] + radius[j])[:, None])
    p, t = np.nonzero(near)  # candidate (pair, step) entries
    hit = boxes_overlap(Boxes(xy[i[p], t], heading[i[p], t], length[i[p]], width[i[p]]),
                        Boxes(xy[j[p], t], heading[j[p], t], length[j[p]], width[j[p]]),
                        tolerance_m=TOUCH_TOLERANCE_M)  # (N,) of the candidates
    pair_hits = np.zeros((len(i), n_steps), bool)
    pair_hits[p[hit], t[hit]] = True
    return symmetric(pair_hits, i, j, n_agents, False)


def min_gap_m(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
              valid: np.ndarray) -> np.ndarray:
    """Smallest footprint-to-footprint distance of each pair over the steps where both are valid.

    Shapes as `overlaps`; returns (A, A) metres, symmetric: 0 for pairs that overlap or touch, inf
    for pairs never valid together and on the diagonal. Exact polygon distances (shapely), computed
    only at the steps that can hold a pair's minimum: a step is skipped when the circumscribed-circle
    lower bound on its gap exceeds the pair's smallest inscribed-circle upper bound.
    """
    xy, heading, length, width, valid, _ = check_tracks(xy_m, heading_rad, length_m, width_m, valid)
    n_agents, n_steps = valid.shape
    i, j = pairs(n_agents)
    outer = 0.5 * np.hypot(length, width)  # (A,) circle containing the box
    inner = 0.5 * np.minimum(length, width)  # (A,) circle inside the box
    both = valid[i] & valid[j]  # (P, T)
    distance = np.linalg.norm(xy[i] - xy[j], axis=-1)  # (P, T)
    lower = distance - (outer[i] + outer[j])[:, None]
    upper = np.where(both, np.maximum(distance - (inner[i] + inner[j])[:, None], 0.0), np.inf)
    best_upper = upper.min(axis=1, initial=np.inf)  # (P,)
    p, t = np.nonzero(both & (lower <= best_upper[:, None]))
    fp_i = footprints(xy[i[p], t, 0], xy[i[p], t, 1], heading[i[p], t], length[i[p]],
                      width[i[p]])
    fp_j = footprints(xy[j[p], t, 0], xy[j[p], t, 1], heading[j[p], t], length[j[p]],
                      width[j[p]])
    gaps = np.full((len(i), n_steps), np.inf)
    gaps[p, t] = shapely.distance(fp_i, fp_j)
    return symmetric(gaps.min(axis=1, initial=np.inf), i, j, n_agents, np.inf)
