"""Time to collision, exact under constant velocity with headings held.

The separating-axis gaps of two boxes are then linear in time, so the set of times at which they
overlap is an open interval found in closed form (`overlap_interval_s`); TTC is its start, clamped
at 0 (0 = overlapping now).
"""

from __future__ import annotations

import numpy as np

from m2i_sim.metrics.compliance.checks import check_dt, check_tracks
from m2i_sim.metrics.compliance.overlap import TOUCH_TOLERANCE_M, pairs, symmetric
from m2i_sim.scenario.geometry import Boxes


def overlap_interval_s(a: Boxes, velocity_a_mps: np.ndarray, b: Boxes, velocity_b_mps: np.ndarray,
                       tolerance_m: float = TOUCH_TOLERANCE_M) -> tuple[np.ndarray, np.ndarray]:
    """The open time interval (start_s, end_s) in which two boxes moving at constant velocity overlap.

    Args broadcast: boxes a and b (`Boxes`: centres (..., 2), headings and sizes (...)) and their
    velocities (..., 2), m/s. Headings are held.
    Returns (start_s, end_s), each (...), times from now (negative = in the past, +-inf allowed); the
    boxes overlap at time tau iff start_s < tau < end_s, so start_s >= end_s means never.

    The boxes overlap iff no edge normal n of either box separates them: |(c_b - c_a) . n| < r_a(n)
    + r_b(n). Under translation the left side is |s + q tau| with s, q fixed, so each axis allows an
    open interval of tau and the overlap set is their intersection.
    """
    offset = np.asarray(b.center_m, float) - np.asarray(a.center_m, float)  # (..., 2)
    closing = np.asarray(velocity_b_mps, float) - np.asarray(velocity_a_mps, float)  # (..., 2) b relative to a
    ha, hb = np.asarray(a.heading_rad, float), np.asarray(b.heading_rad, float)
    axes = np.stack([np.stack([np.cos(ha), np.sin(ha)], -1), np.stack([-np.sin(ha), np.cos(ha)], -1),
                     np.stack([np.cos(hb), np.sin(hb)], -1), np.stack([-np.sin(hb), np.cos(hb)], -1)],
                    axis=-2)  # (..., 4, 2): a forward, a left, b forward, b left
    la, wa = np.asarray(a.length_m, float) / 2, np.asarray(a.width_m, float) / 2
    lb, wb = np.asarray(b.length_m, float) / 2, np.asarray(b.width_m, float) / 2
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
    xy, heading, length, width, valid, velocity = check_tracks(xy_m, heading_rad, length_m, width_m, valid, velocity_mps)
    horizon_s = check_dt("horizon_s", horizon_s)
    if step_s is not None:
        step_s = check_dt("step_s", step_s)
    n_agents, _ = valid.shape
    i, j = pairs(n_agents)
    start, end = overlap_interval_s(Boxes(xy[i], heading[i], length[i, None], width[i, None]), velocity[i],
                                    Boxes(xy[j], heading[j], length[j, None], width[j, None]),
                                    velocity[j])  # (P, T) each
    if step_s is None:
        ttc = np.maximum(start, 0.0)
    else:  # first grid time strictly after the start (0 when overlapping now)
        k = np.where(start < 0, 0.0, np.floor(np.where(np.isfinite(start), start, 0.0) / step_s) + 1)
        ttc = np.where(np.isposinf(start), np.inf, k * step_s)
    hit = valid[i] & valid[j] & (ttc < end) & (ttc <= horizon_s)
    return symmetric(np.where(hit, ttc, np.inf), i, j, n_agents, np.inf)
