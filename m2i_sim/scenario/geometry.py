"""Oriented-box geometry on numpy arrays: footprints and a vectorised separating-axis overlap test."""

from __future__ import annotations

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


def boxes_overlap(center_a_m: np.ndarray, heading_a_rad: np.ndarray, length_a_m: np.ndarray, width_a_m: np.ndarray,
                  center_b_m: np.ndarray, heading_b_rad: np.ndarray, length_b_m: np.ndarray, width_b_m: np.ndarray,
                  tolerance_m: float = 1e-9) -> np.ndarray:
    """Whether oriented rectangles intersect, by the separating-axis test (broadcasting over any shape).

    Args: centres (..., 2); headings, lengths (along the heading) and widths (...). Returns (...) bool.
    Two rectangles are disjoint iff one of the four edge normals separates their projections; boxes
    that only touch (gap within `tolerance_m` of 0) do not overlap.
    """
    center_a, center_b = np.asarray(center_a_m, float), np.asarray(center_b_m, float)
    offset = center_b - center_a  # (..., 2)
    heading_a, heading_b = np.asarray(heading_a_rad, float), np.asarray(heading_b_rad, float)
    half_a = (np.asarray(length_a_m, float) / 2, np.asarray(width_a_m, float) / 2)
    half_b = (np.asarray(length_b_m, float) / 2, np.asarray(width_b_m, float) / 2)
    axes_a = _box_axes(heading_a)
    axes_b = _box_axes(heading_b)

    def radius(axes: tuple[np.ndarray, np.ndarray], half: tuple[np.ndarray, np.ndarray],
               axis: np.ndarray) -> np.ndarray:
        """Half the extent of a box projected on `axis`."""
        return (half[0] * np.abs(np.sum(axes[0] * axis, -1)) + half[1] * np.abs(np.sum(axes[1] * axis, -1)))

    separated = np.zeros(np.broadcast_shapes(offset.shape[:-1], heading_a.shape, heading_b.shape,
                                             half_a[0].shape, half_a[1].shape, half_b[0].shape, half_b[1].shape),
                         dtype=bool)
    for axis in (*axes_a, *axes_b):
        gap = np.abs(np.sum(offset * axis, -1)) - radius(axes_a, half_a, axis) - radius(axes_b, half_b, axis)
        separated |= gap >= -tolerance_m
    return ~separated
