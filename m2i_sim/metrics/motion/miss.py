"""Miss rate: whether a joint sample hits, every agent's error at the horizon step within the
lateral and longitudinal thresholds in its ground-truth heading frame, scaled by its speed."""

from __future__ import annotations

import numpy as np

from m2i_sim.metrics.motion.displacement import error_vectors_m
from m2i_sim.metrics.motion.float32 import f32


def speed_scale(speed_mps: np.ndarray | float, lower_mps: float = 1.4, upper_mps: float = 11.0,
                min_scale: float = 0.5) -> np.ndarray:
    """Miss-threshold scale: `min_scale` below `lower_mps`, 1 above `upper_mps`, linear between. (...) -> (...).

    Speeds and bounds are read as the op's floats.
    """
    lower, upper = float(np.float32(lower_mps)), float(np.float32(upper_mps))
    low = float(np.float32(min_scale))
    return np.interp(f32(speed_mps), [lower, upper], [low, 1.0])


def lateral_longitudinal_errors_m(error_xy_m: np.ndarray, gt_heading_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate an error (pred - gt, world frame) into the ground-truth heading frame.

    Args broadcast: error_xy_m (..., 2), gt_heading_rad (...).
    Returns (lateral_m, longitudinal_m), each (...): longitudinal along the heading, lateral to its left.
    """
    error = np.asarray(error_xy_m, float)  # (..., 2)
    cos_h, sin_h = np.cos(gt_heading_rad), np.sin(gt_heading_rad)
    longitudinal = cos_h * error[..., 0] + sin_h * error[..., 1]
    lateral = -sin_h * error[..., 0] + cos_h * error[..., 1]
    return lateral, longitudinal


def joint_hits(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_heading_rad: np.ndarray, gt_valid: np.ndarray,
               horizon_step: int, lateral_threshold_m: float, longitudinal_threshold_m: float,
               scale: np.ndarray | float = 1.0) -> np.ndarray | None:
    """Which joint samples hit at the horizon step: every agent within both thresholds.

    Args:
        pred_xy_m: (K, M, T, 2); gt_xy_m: (M, T, 2); gt_heading_rad: (M, T); gt_valid: (M, T) bool.
        horizon_step: the step evaluated.
        lateral_threshold_m, longitudinal_threshold_m: the horizon's unscaled thresholds.
        scale: (M,) or a scalar: each agent's `speed_scale`; its errors are divided by it.
    Returns:
        (K,) bool, or None if any agent's ground truth is invalid at the horizon step.
    """
    valid = np.asarray(gt_valid, bool)
    if not valid[:, horizon_step].all():
        return None
    error = error_vectors_m(np.asarray(pred_xy_m)[:, :, horizon_step: horizon_step + 1],
                            np.asarray(gt_xy_m)[:, horizon_step: horizon_step + 1],
                            valid[:, horizon_step: horizon_step + 1])[:, :, 0]  # (K, M, 2)
    lateral, longitudinal = lateral_longitudinal_errors_m(
        error, f32(gt_heading_rad)[None, :, horizon_step])  # (K, M) each
    scale = np.asarray(scale, float)
    within = ((np.abs(lateral / scale) <= float(np.float32(lateral_threshold_m)))
              & (np.abs(longitudinal / scale) <= float(np.float32(longitudinal_threshold_m))))  # (K, M)
    return within.all(axis=1)  # (K,)
