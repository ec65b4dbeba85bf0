"""Oriented-box geometry on numpy arrays (footprints, a vectorised separating-axis overlap test, where
boxes of many agents start to overlap), and the nearest point on a polyline for per-step scalar
projections."""

from __future__ import annotations

import dataclasses
import math

import numpy as np


def box_corners(x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray,
                width_m: np.ndarray) -> np.ndarray:
    """Corners of oriented boxes (front-left, rear-left, rear-right, front-right), broadcast over shape S.

    Returns (*S, 4, 2) corner coordinates, metres.
    """
    cos, sin = np.cos(heading_rad), np.sin(heading_rad)
    half_l, half_w = 0.5 * np.asarray(length_m), 0.5 * np.asarray(width_m)
    # Body-frame corners: (+l, +w), (-l, +w), (-l, -w), (+l, -w).
    sign_l = np.array([1.0, -1.0, -1.0, 1.0])
    sign_w = np.array([1.0, 1.0, -1.0, -1.0])
    dl = half_l[..., None] * sign_l  # (*S, 4)
    dw = half_w[..., None] * sign_w  # (*S, 4)
    cx = np.asarray(x_m)[..., None] + dl * cos[..., None] - dw * sin[..., None]
    cy = np.asarray(y_m)[..., None] + dl * sin[..., None] + dw * cos[..., None]
    return np.stack([cx, cy], axis=-1)  # (*S, 4, 2)


def _box_axes(heading_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit axes of boxes: along the heading and to its left, each (..., 2)."""
    cos_h, sin_h = np.cos(heading_rad), np.sin(heading_rad)
    return np.stack([cos_h, sin_h], -1), np.stack([-sin_h, cos_h], -1)


@dataclasses.dataclass(frozen=True, eq=False)
class Boxes:
    """Oriented rectangles over a shape S (waymax style: a dataclass of arrays, units in the names).

    center_m (*S, 2): centres, metres; heading_rad (*S): the direction of the length, radians;
    length_m (*S): the size along the heading, metres; width_m (*S): across it, metres. Each field
    only has to broadcast to S, as numpy broadcasts (a float for a size or heading shared by all
    boxes, (P, 1) sizes against (P, T) centres); a function may name another layout (`compliance_summary`
    takes tracks' per-agent sizes (A,) with (A, T) headings). Nothing is copied or checked here: the
    functions that take boxes convert and check their fields as they need (these are hot paths).
    """

    center_m: np.ndarray
    heading_rad: np.ndarray | float
    length_m: np.ndarray | float
    width_m: np.ndarray | float


BROAD_PHASE_MARGIN_M = 0.1  # slack of `boxes_overlap`'s centre-distance pre-test (far above rounding)


def boxes_overlap(a: Boxes, b: Boxes, tolerance_m: float = 1e-9) -> np.ndarray:
    """Whether oriented rectangles intersect, by the separating-axis test (broadcasting over any shape).

    Args: boxes a and b (`Boxes`: centres (..., 2); headings, lengths along the heading and widths
    (...)), all fields broadcasting together. Returns (...) bool. Two rectangles are disjoint iff one
    of the four edge normals separates their projections; boxes that only touch (gap within
    `tolerance_m` of 0) do not overlap.

    Most pairs a caller asks about are far apart (a plan checked against another over 8 s, every pair
    of a scene): a box lies within half its diagonal of its centre, so pairs whose centres are further
    apart than the two half diagonals (plus a margin) are disjoint, and only the others go through the
    separating-axis test (`_separating_axis_overlap`; the same answers, a fraction of the work).
    """
    center_a, center_b = np.asarray(a.center_m, float), np.asarray(b.center_m, float)
    offset = center_b - center_a  # (..., 2)
    heading_a, heading_b = np.asarray(a.heading_rad, float), np.asarray(b.heading_rad, float)
    length_a, width_a = np.asarray(a.length_m, float), np.asarray(a.width_m, float)
    length_b, width_b = np.asarray(b.length_m, float), np.asarray(b.width_m, float)
    shape = np.broadcast_shapes(offset.shape[:-1], heading_a.shape, heading_b.shape, length_a.shape, width_a.shape,
                                length_b.shape, width_b.shape)
    reach = 0.5 * (np.hypot(length_a, width_a) + np.hypot(length_b, width_b)) + BROAD_PHASE_MARGIN_M  # (...)
    near = ~(offset[..., 0] ** 2 + offset[..., 1] ** 2 > reach ** 2)  # (...) NaN counts as near
    near = np.broadcast_to(near, shape)
    # The separating-axis test reads the boxes in a frame centred on a's box: a at the origin, b at the offset.
    if near.all():
        return _separating_axis_overlap(Boxes(np.zeros(2), heading_a, length_a, width_a),
                                        Boxes(offset, heading_b, length_b, width_b), tolerance_m, shape)
    hit = np.zeros(shape, bool)
    if near.any():
        def pick(x: np.ndarray, trailing: tuple[int, ...] = ()) -> np.ndarray:
            return np.broadcast_to(x, shape + trailing)[near]

        near_a = Boxes(np.zeros(2), pick(heading_a), pick(length_a), pick(width_a))  # (N,) headings and sizes
        near_b = Boxes(pick(offset, (2,)), pick(heading_b), pick(length_b), pick(width_b))  # (N, 2) centres
        hit[near] = _separating_axis_overlap(near_a, near_b, tolerance_m, (int(near.sum()),))
    return hit


def _separating_axis_overlap(a: Boxes, b: Boxes, tolerance_m: float, shape: tuple[int, ...]) -> np.ndarray:
    """The separating-axis test of `boxes_overlap` -> `shape` bool, on boxes with float64 fields in a frame
    centred on a's box: b.center_m (..., 2) is b's centre minus a's, a.center_m (the origin) is not read."""
    half_a = (a.length_m / 2, a.width_m / 2)
    half_b = (b.length_m / 2, b.width_m / 2)
    axes_a = _box_axes(a.heading_rad)
    axes_b = _box_axes(b.heading_rad)

    def radius(axes: tuple[np.ndarray, np.ndarray], half: tuple[np.ndarray, np.ndarray],
               axis: np.ndarray) -> np.ndarray:
        """Half the extent of a box projected on `axis`."""
        return (half[0] * np.abs(np.sum(axes[0] * axis, -1)) + half[1] * np.abs(np.sum(axes[1] * axis, -1)))

    separated = np.zeros(shape, dtype=bool)
    for axis in (*axes_a, *axes_b):
        gap = np.abs(np.sum(b.center_m * axis, -1)) - radius(axes_a, half_a, axis) - radius(axes_b, half_b, axis)
        separated |= gap >= -tolerance_m
    return ~separated


def overlap_onsets(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
                   valid: np.ndarray) -> np.ndarray:
    """Where the boxes of A agents over T steps start to overlap: the collision search of a rollout.

    Args: xy_m (A, T, 2) centres, heading_rad (A, T), length_m and width_m (A,), valid (A, T) bool (a
    pair overlaps only at steps where both are valid; other entries are never read as overlapping).
    Returns (K, 3) int64 rows (a, b, t), a < b: t is the first step of each run of consecutive steps
    at which the pair's boxes overlap (`boxes_overlap`, touching is not overlapping), ordered by pair,
    then step.
    """
    ii, jj = np.triu_indices(valid.shape[0], 1)  # (P,) each: the pairs a < b
    if not len(ii):
        return np.zeros((0, 3), np.int64)
    length, width = np.asarray(length_m), np.asarray(width_m)
    both = valid[ii] & valid[jj]  # (P, T)
    # (boxes_overlap skips the exact test for pairs too far apart to touch: a 250-agent scene is
    # millions of pairs and steps, a few hundred of them near)
    hit = boxes_overlap(Boxes(xy_m[ii], heading_rad[ii], length[ii, None], width[ii, None]),
                        Boxes(xy_m[jj], heading_rad[jj], length[jj, None], width[jj, None])) & both  # (P, T)
    p, t = np.nonzero(hit & ~np.pad(hit, ((0, 0), (1, 0)))[:, :-1])  # the first step of each run
    return np.stack([ii[p], jj[p], t], axis=-1).astype(np.int64)  # (K, 3)


@dataclasses.dataclass(frozen=True, eq=False)
class FloatPolyline:
    """A polyline and its segments as Python floats, for per-step scalar projections: the closed loop
    projects every vehicle onto its plan and its route every step, on windows of a few dozen points,
    where numpy calls cost more than the sums (and indexing numpy arrays element by element is slow).

    x_m, y_m: (n,) the points; seg_x_m, seg_y_m: (n - 1,) each segment (next point minus this one);
    seg_length_m: (n - 1,) its length; seg_len2_m2: (n - 1,) its squared length, at least 1e-12.
    """

    x_m: list[float]
    y_m: list[float]
    seg_x_m: list[float]
    seg_y_m: list[float]
    seg_length_m: list[float]
    seg_len2_m2: list[float]

    @staticmethod
    def of(x_m: np.ndarray, y_m: np.ndarray) -> FloatPolyline:
        """From (n,) float arrays of the points."""
        dx, dy = x_m[1:] - x_m[:-1], y_m[1:] - y_m[:-1]
        len2 = dx * dx + dy * dy
        return FloatPolyline(x_m.tolist(), y_m.tolist(), dx.tolist(), dy.tolist(), np.sqrt(len2).tolist(),
                             np.maximum(len2, 1e-12).tolist())

    def nearest(self, px_m: float, py_m: float, first: int, stop: int) -> tuple[int, float, float]:
        """The point nearest to (px_m, py_m) on segments first .. stop - 1: (segment k, fraction u along
        it, distance in metres); the first of equally near ones, and the first NaN."""
        x, y, seg_x, seg_y, seg_len2 = self.x_m, self.y_m, self.seg_x_m, self.seg_y_m, self.seg_len2_m2
        best_k, best_u, best_d2 = first, 0.0, math.inf
        for k in range(first, stop):
            ax, ay, sx, sy = x[k], y[k], seg_x[k], seg_y[k]
            u = ((px_m - ax) * sx + (py_m - ay) * sy) / seg_len2[k]
            if u < 0.0:
                u = 0.0
            elif u > 1.0:
                u = 1.0
            ex, ey = px_m - (ax + u * sx), py_m - (ay + u * sy)
            d2 = ex * ex + ey * ey
            if not d2 >= best_d2:  # nearer, or NaN (which numpy's argmin takes, the first one)
                best_k, best_u, best_d2 = k, u, d2
                if math.isnan(d2):
                    break
        return best_k, best_u, math.sqrt(best_d2)
