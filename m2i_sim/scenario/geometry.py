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


def boxes_overlap(corners_a: np.ndarray, corners_b: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """Whether pairs of convex quadrilaterals (oriented boxes) intersect, by separating axes.

    Args:
      corners_a, corners_b: (*S, 4, 2) corners (broadcastable against each other).
      margin_m: boxes closer than this along every axis count as overlapping (0: touching does not count).
    Returns:
      (*S,) bool, True where the interiors intersect.
    """
    corners_a, corners_b = np.broadcast_arrays(corners_a, corners_b)
    edges = np.concatenate([corners_a[..., 1:3, :] - corners_a[..., 0:2, :],
                            corners_b[..., 1:3, :] - corners_b[..., 0:2, :]], axis=-2)  # (*S, 4, 2)
    axes = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # (*S, 4, 2) edge normals
    axes = axes / np.maximum(np.linalg.norm(axes, axis=-1, keepdims=True), 1e-12)
    proj_a = np.einsum("...ck,...ak->...ac", corners_a, axes)  # (*S, 4 axes, 4 corners)
    proj_b = np.einsum("...ck,...ak->...ac", corners_b, axes)
    separated = (proj_a.max(-1) + margin_m <= proj_b.min(-1)) | (proj_b.max(-1) + margin_m <= proj_a.min(-1))
    return ~separated.any(axis=-1)
