"""Displacement errors of joint samples: error vectors differenced as the op does, ADE and FDE of
each sample, minADE and minFDE of a scene."""

from __future__ import annotations

import numpy as np


def error_vectors_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray) -> np.ndarray:
    """pred - gt of every sample, agent and step, differenced in float32 as the op does.

    (K, M, T, 2), (M, T, 2), (M, T) -> (K, M, T, 2) float64, 0 at invalid ground-truth steps (NaN
    padding there never leaks).
    """
    valid = np.asarray(gt_valid, bool)  # (M, T)
    gt = np.where(valid[..., None], np.asarray(gt_xy_m, float), 0.0).astype(np.float32)  # (M, T, 2)
    diff = (np.asarray(pred_xy_m, np.float32) - gt[None]).astype(np.float64)  # (K, M, T, 2)
    return diff * valid[None, ..., None]


def displacement_errors_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray) -> np.ndarray:
    """Euclidean error of every sample, agent and step: (K, M, T, 2), (M, T, 2), (M, T) -> (K, M, T).

    Entries at invalid ground-truth steps are 0 (mask them with `gt_valid`).
    """
    return np.linalg.norm(error_vectors_m(pred_xy_m, gt_xy_m, gt_valid), axis=-1)


def joint_ade_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray, horizon_step: int) -> np.ndarray:
    """ADE of each joint sample up to a horizon: the mean over agents of each agent's mean error over its valid steps.

    Args: pred_xy_m (K, M, T, 2); gt_xy_m (M, T, 2); gt_valid (M, T) bool; horizon_step: the last
    step included. Returns (K,) in metres, all NaN if some agent has no valid step up to the horizon.
    """
    valid = np.asarray(gt_valid, bool)[:, : horizon_step + 1]  # (M, H)
    errors = displacement_errors_m(pred_xy_m, gt_xy_m, gt_valid)[:, :, : horizon_step + 1]  # (K, M, H)
    counts = valid.sum(axis=1)  # (M,)
    if (counts == 0).any():
        return np.full(errors.shape[0], np.nan)
    return (errors.sum(axis=2) / counts).mean(axis=1)  # (K,)


def joint_fde_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray, horizon_step: int) -> np.ndarray:
    """FDE of each joint sample at the horizon step: the mean over agents of their errors there.

    Shapes as `joint_ade_m`. Returns (K,) metres, all NaN if any agent's ground truth is invalid at
    the horizon step (the op does not fall back to an earlier step).
    """
    errors = displacement_errors_m(pred_xy_m, gt_xy_m, gt_valid)[:, :, horizon_step]  # (K, M)
    if not np.asarray(gt_valid, bool)[:, horizon_step].all():
        return np.full(errors.shape[0], np.nan)
    return errors.mean(axis=1)  # (K,)


def _nanmin(values: np.ndarray) -> float:
    return float(np.min(values)) if np.isfinite(values).all() else float("nan")


def min_ade_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray, horizon_step: int) -> float:
    """minADE of one scene: the smallest `joint_ade_m` over samples (NaN when undefined)."""
    return _nanmin(joint_ade_m(pred_xy_m, gt_xy_m, gt_valid, horizon_step))


def min_fde_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray, horizon_step: int) -> float:
    """minFDE of one scene: the smallest `joint_fde_m` over samples (NaN when undefined)."""
    return _nanmin(joint_fde_m(pred_xy_m, gt_xy_m, gt_valid, horizon_step))
