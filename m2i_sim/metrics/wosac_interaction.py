"""Waymo Sim Agents' (WOSAC) interaction definitions, as named alternatives to the project's own.

The project's collision test uses sharp box corners, and its TTC takes the minimum over every partner
(`metrics.compliance`). WOSAC's metrics define both differently; to compare scores with that benchmark,
this module computes them its way (facts from the WOSAC metric definitions, no code of theirs):

- **Collisions with rounded corners.** Each box is shrunk on all sides by
  r = CORNER_ROUNDING_FACTOR * min(length, width) / 2 into a rectangular core, and the object is the set
  of points within r of its core (0 would be the sharp box, 1 a capsule; 0.7 fits most vehicle
  outlines). Two objects collide when the distance between their cores is below r_a + r_b (cores that
  overlap included). Rounded boxes collide less often than sharp ones: corners that only graze do not.
- **TTC to the object in front only.** In the evaluated object's frame, another object is "in front"
  when its box starts ahead of the front bumper (longitudinal gap > 0), their headings differ by at most
  MAX_HEADING_DIFF_RAD, their boxes overlap laterally, and either the lateral overlap exceeds
  SMALL_OVERLAP_M or the headings differ by at most SMALL_OVERLAP_HEADING_DIFF_RAD (a tailgating
  situation, not a crossing). Of those, the nearest one counts: TTC = gap / (own speed - its speed)
  when closing, capped at MAX_TTC_S, else MAX_TTC_S. The other box's extent along and across the
  evaluated heading is its half length and width projected by |cos| and |sin| of the heading difference.
  As WOSAC does, the heading difference is |heading_other - heading_own| of headings wrapped to
  [-pi, pi) and is not wrapped again, so two objects heading nearly due west (about +pi and -pi) are not
  aligned: a quirk of the definition kept for agreement.

Both take (A, T) arrays and score the agents asked for against every other valid object.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import shapely

from m2i_sim.metrics.compliance.overlap import footprints

CORNER_ROUNDING_FACTOR = 0.7
MAX_TTC_S = 5.0
MAX_HEADING_DIFF_RAD = math.radians(75.0)
SMALL_OVERLAP_HEADING_DIFF_RAD = math.radians(10.0)
SMALL_OVERLAP_M = 0.5  # lateral overlap (metres) below which the tighter heading condition applies


def rounded_box_collisions(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
                           valid: np.ndarray, agents: Sequence[int]) -> np.ndarray:
    """(len(agents), T) bool: each agent's rounded box overlaps another valid object's at that step.

    Args: xy_m (A, T, 2), heading_rad (A, T), length_m and width_m (A,), valid (A, T).
    """
    num = xy_m.shape[0]
    radius = CORNER_ROUNDING_FACTOR * np.minimum(length_m, width_m) / 2.0  # (A,)
    core_length, core_width = length_m - 2.0 * radius, width_m - 2.0 * radius  # (A,)
    out = np.zeros((len(agents), xy_m.shape[1]), bool)
    for row, agent in enumerate(agents):
        others = np.array([k for k in range(num) if k != agent], np.int64)
        if not len(others):
            continue
        both = valid[agent][None, :] & valid[others]  # (O, T)
        reach = 0.5 * np.hypot(length_m[agent], width_m[agent]) + 0.5 * np.hypot(length_m[others], width_m[others])
        near = both & (np.hypot(*np.moveaxis(xy_m[others] - xy_m[agent][None], -1, 0)) <= reach[:, None])  # (O, T)
        o, t = np.nonzero(near)
        if not len(o):
            continue
        k = others[o]
        core_a = footprints(xy_m[agent, t, 0], xy_m[agent, t, 1], heading_rad[agent, t], core_length[agent],
                            core_width[agent])  # (N,) polygons
        core_b = footprints(xy_m[k, t, 0], xy_m[k, t, 1], heading_rad[k, t], core_length[k], core_width[k])
        hit = shapely.distance(core_a, core_b) < radius[agent] + radius[k]  # (N,); overlapping cores: 0
        np.logical_or.at(out[row], t, hit)
    return out


def _wrapped(angle_rad: np.ndarray) -> np.ndarray:
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def ttc_to_object_in_front_s(xy_m: np.ndarray, heading_rad: np.ndarray, speed_mps: np.ndarray,
                             length_m: np.ndarray, width_m: np.ndarray, valid: np.ndarray,
                             agents: Sequence[int]) -> np.ndarray:
    """(len(agents), T) WOSAC's time to collision with the object in front, seconds, capped at MAX_TTC_S
    (MAX_TTC_S where nothing is in front, the agent is invalid, or it is not closing).

    Args: xy_m (A, T, 2), heading_rad (A, T), speed_mps (A, T), length_m and width_m (A,), valid (A, T).
    """
    heading = _wrapped(heading_rad)  # (A, T), as logged headings are
    out = np.full((len(agents), xy_m.shape[1]), MAX_TTC_S)
    for row, agent in enumerate(agents):
        others = np.array([k for k in range(xy_m.shape[0]) if k != agent], np.int64)
        if not len(others):
            continue
        diff = np.abs(heading[others] - heading[agent][None])  # (O, T), not re-wrapped (WOSAC)
        cos_d, sin_d = np.abs(np.cos(diff)), np.abs(np.sin(diff))
        half_l, half_w = 0.5 * length_m[others][:, None], 0.5 * width_m[others][:, None]  # (O, 1)
        along = half_l * cos_d + half_w * sin_d  # (O, T): the other box's extent along our heading
        across = half_l * sin_d + half_w * cos_d  # (O, T): and across it
        rel = xy_m[others] - xy_m[agent][None]  # (O, T, 2)
        c, s = np.cos(heading[agent]), np.sin(heading[agent])  # (T,)
        forward = rel[..., 0] * c + rel[..., 1] * s  # (O, T)
        left = -rel[..., 0] * s + rel[..., 1] * c  # (O, T)
        gap = forward - 0.5 * length_m[agent] - along  # (O, T) longitudinal gap
        lateral = np.abs(left) - 0.5 * width_m[agent] - across  # (O, T) < 0: the boxes overlap laterally
        ahead = ((gap > 0.0) & (diff <= MAX_HEADING_DIFF_RAD) & (lateral < 0.0)
                 & ((lateral < -SMALL_OVERLAP_M) | (diff <= SMALL_OVERLAP_HEADING_DIFF_RAD))
                 & valid[others] & valid[agent][None])  # (O, T)
        masked = np.where(ahead, gap, np.inf)  # (O, T)
        nearest = masked.argmin(axis=0)  # (T,)
        steps = np.arange(xy_m.shape[1])
        distance = masked[nearest, steps]  # (T,)
        closing = speed_mps[agent] - speed_mps[others[nearest], steps]  # (T,)
        found = np.isfinite(distance) & (closing > 0.0)
        out[row] = np.where(found, np.minimum(distance / np.where(found, closing, 1.0), MAX_TTC_S), MAX_TTC_S)
    return out
