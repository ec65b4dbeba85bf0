"""WOMD-style motion metrics (minADE, minFDE, miss rate, overlap rate, mAP) as pure numpy.

Shapes: K = samples (joint samples in the joint case), M = agents predicted jointly (2 for the
interactive pair, 1 for the marginal case), T = future steps (step 0 is one `dt_s` after the
current step), O = other objects in the scene. Positions are metres, headings radians
(counter-clockwise from +x), speeds m/s.

The marginal case is the joint case with M = 1: `marginal_scene` and the `marginal_*` helpers add
the agent axis and call the joint code, so there is one implementation of every metric.

Layout, waymax style: the metric maths are pure functions on arrays (`joint_ade_m`, `joint_hits`,
`boxes_overlap`, `average_precision`, ...); `MotionScene` bundles one scene's arrays and validates
them; `evaluate_scene` turns a scene into a `SceneResult` of per-horizon numbers; and
`MotionMetricsAccumulator` keeps those results and summarises them (mAP needs the whole set).

Decisions (where WOMD leaves room or we could not verify its exact behaviour):
- Horizon step: a horizon of h seconds is future index round(h / dt_s) - 1 (3/5/8 s at 10 Hz:
  29/49/79). minADE and overlap use all steps 0..index, minFDE, miss and mAP only that step.
- minADE of a sample pools every valid (agent, step) pair up to the horizon and averages them; a
  scene without any valid step has no minADE (NaN, left out of the mean).
- Ground truth invalid at the horizon step: minFDE, miss and mAP are not defined for that scene at
  that horizon, and the scene is left out of those three means (it still counts for minADE and
  overlap). We do not fall back to the last valid step: that would score an "8 s" error at an
  earlier time against the 8 s thresholds, and the ground-truth heading that rotates the error is
  only known where the ground truth is valid. In a joint scene, one invalid agent excludes the scene.
- Joint minFDE of a sample: the mean over agents of their errors at the horizon step.
- Miss: a sample hits when every agent's error, rotated into that agent's ground-truth heading at
  the horizon step, is within (<=) both the lateral and the longitudinal threshold scaled by that
  agent's own speed scale (speed at the current step). A scene is a miss when no sample hits.
- Overlap: only the most likely sample (highest score, the first on ties). Each agent's box has its
  ground-truth length and width, and a heading from consecutive predicted positions (from the
  current position for step 0), keeping the previous heading when a step is shorter than
  `min_heading_step_m` (the current heading before the first long-enough step). It is tested at the
  steps up to the horizon where that agent's ground truth is valid, against every other object
  valid at that step and against the other agents of the same sample. Touching is not overlapping.
- mAP bucket of a joint scene: the trajectory type of its first agent (index 0), classified on the
  ground truth from the current step to the last valid future step (`trajectory_type.py`).
- mAP: per scene, samples sorted by score; the first hit is the true positive, later hits are false
  positives. Per bucket, all samples of its scenes are pooled and sorted by score (stable: scene
  order then sample order break ties), recall counts one positive per scene, AP is the area under
  the precision envelope (VOC interpolation); mAP is the mean over non-empty buckets. Pooling
  compares scores across scenes, so feed one kind of score for all scenes (log-probabilities and
  probabilities give the same result, per-scene normalisation does not).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import numpy as np

from m2i_sim.errors import ScenarioError, SpecError
from m2i_sim.metrics.trajectory_type import (
    MAP_BUCKETS,
    TrajectoryType,
    classify_trajectory,
    map_bucket,
)
from m2i_sim.scenario.geometry import boxes_overlap

# The WOMD benchmark's miss thresholds (lateral, longitudinal) in metres before speed scaling.
WOMD_MISS_THRESHOLDS_M: Mapping[float, tuple[float, float]] = {3.0: (1.0, 2.0), 5.0: (1.8, 3.6), 8.0: (3.0, 6.0)}


# ----------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class MotionMetricsConfig:
    """What to measure; the defaults are the WOMD benchmark's.

    `lateral_miss_threshold_m[i]` and `longitudinal_miss_threshold_m[i]` belong to `horizons_s[i]`.
    """

    dt_s: float = 0.1  # time between future steps
    horizons_s: tuple[float, ...] = (3.0, 5.0, 8.0)
    lateral_miss_threshold_m: tuple[float, ...] = (1.0, 1.8, 3.0)
    longitudinal_miss_threshold_m: tuple[float, ...] = (2.0, 3.6, 6.0)
    # Speed scale on the thresholds: `min_speed_scale` below the lower speed, 1 above the upper one.
    speed_scale_lower_mps: float = 1.4
    speed_scale_upper_mps: float = 11.0
    min_speed_scale: float = 0.5
    # Overlap boxes keep their previous heading over steps shorter than this (our choice, not WOMD's).
    min_heading_step_m: float = 0.05

    def __post_init__(self) -> None:
        if not (self.dt_s > 0 and math.isfinite(self.dt_s)):
            raise SpecError(f"dt_s: expected a positive number of seconds, got {self.dt_s}")
        if not self.horizons_s:
            raise SpecError("horizons_s: expected at least one horizon")
        for name in ("lateral_miss_threshold_m", "longitudinal_miss_threshold_m"):
            values = getattr(self, name)
            if len(values) != len(self.horizons_s):
                raise SpecError(f"{name}: expected {len(self.horizons_s)} values (one per horizon), got {len(values)}")
            if any(not v > 0 for v in values):
                raise SpecError(f"{name}: thresholds must be positive, got {values}")
        if len(set(self.horizons_s)) != len(self.horizons_s):
            raise SpecError(f"horizons_s: horizons must be distinct, got {self.horizons_s}")
        for h in self.horizons_s:
            horizon_step_index(h, self.dt_s)  # raises SpecError if not a whole number of steps
        if not 0 <= self.speed_scale_lower_mps < self.speed_scale_upper_mps:
            raise SpecError("speed_scale_lower_mps/speed_scale_upper_mps: expected 0 <= lower < upper, got "
                            f"{self.speed_scale_lower_mps}, {self.speed_scale_upper_mps}")
        if not 0 < self.min_speed_scale <= 1:
            raise SpecError(f"min_speed_scale: expected a value in (0, 1], got {self.min_speed_scale}")
        if not self.min_heading_step_m >= 0:
            raise SpecError(f"min_heading_step_m: expected >= 0, got {self.min_heading_step_m}")

    @property
    def horizon_steps(self) -> tuple[int, ...]:
        """The future index of each horizon (29, 49, 79 for the defaults)."""
        return tuple(horizon_step_index(h, self.dt_s) for h in self.horizons_s)


def horizon_step_index(horizon_s: float, dt_s: float) -> int:
    """The future index evaluated for a horizon: round(horizon_s / dt_s) - 1 (future step 0 is at dt_s).

    Raises:
        SpecError: if the horizon is not a positive whole number of steps.
    """
    steps = horizon_s / dt_s
    whole = round(steps)
    if whole < 1 or abs(steps - whole) > 1e-6 * max(1.0, abs(steps)):
        raise SpecError(f"horizons_s: {horizon_s} s is not a positive whole number of {dt_s} s steps")
    return int(whole) - 1


# ----------------------------------------------------------------------------------------------
# Displacement errors


def _masked_gt(gt_xy_m: np.ndarray, gt_valid: np.ndarray) -> np.ndarray:
    """Ground truth with invalid steps set to 0, so NaN padding never leaks into sums."""
    return np.where(gt_valid[..., None], gt_xy_m, 0.0)


def displacement_errors_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray) -> np.ndarray:
    """Euclidean error of every sample, agent and step: (K, M, T, 2), (M, T, 2), (M, T) -> (K, M, T).

    Entries at invalid ground-truth steps are 0 (mask them with `gt_valid`).
    """
    valid = np.asarray(gt_valid, bool)  # (M, T)
    gt = _masked_gt(np.asarray(gt_xy_m, float), valid)  # (M, T, 2)
    return np.linalg.norm(np.asarray(pred_xy_m, float) - gt[None], axis=-1) * valid[None]  # (K, M, T)


def joint_ade_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray, horizon_step: int) -> np.ndarray:
    """ADE of each joint sample up to a horizon: the mean error over valid (agent, step) pairs.

    Args: pred_xy_m (K, M, T, 2); gt_xy_m (M, T, 2); gt_valid (M, T) bool; horizon_step: the last
    future index included. Returns (K,) in metres, all NaN if no step up to the horizon is valid.
    """
    valid = np.asarray(gt_valid, bool)[:, : horizon_step + 1]  # (M, H)
    count = int(valid.sum())
    errors = displacement_errors_m(pred_xy_m, gt_xy_m, gt_valid)[:, :, : horizon_step + 1]  # (K, M, H)
    if count == 0:
        return np.full(errors.shape[0], np.nan)
    return errors.sum(axis=(1, 2)) / count  # (K,)


def joint_fde_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray, horizon_step: int) -> np.ndarray:
    """FDE of each joint sample at the horizon step: the mean over agents of their errors there.

    Shapes as `joint_ade_m`. Returns (K,) metres, all NaN if any agent's ground truth is invalid at
    the horizon step (see the module docstring: no fall-back to an earlier step).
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


# ----------------------------------------------------------------------------------------------
# Miss rate


def speed_scale(speed_mps: np.ndarray | float, lower_mps: float = 1.4, upper_mps: float = 11.0,
                min_scale: float = 0.5) -> np.ndarray:
    """Miss-threshold scale: `min_scale` below `lower_mps`, 1 above `upper_mps`, linear between. (...) -> (...)."""
    return np.interp(np.asarray(speed_mps, float), [lower_mps, upper_mps], [min_scale, 1.0])


def lateral_longitudinal_errors_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray,
                                  gt_heading_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate the error pred - gt into the ground-truth heading frame.

    Args broadcast: pred_xy_m (..., 2), gt_xy_m (..., 2), gt_heading_rad (...).
    Returns (lateral_m, longitudinal_m), each (...): longitudinal along the heading, lateral to its left.
    """
    error = np.asarray(pred_xy_m, float) - np.asarray(gt_xy_m, float)  # (..., 2)
    cos_h, sin_h = np.cos(gt_heading_rad), np.sin(gt_heading_rad)
    longitudinal = cos_h * error[..., 0] + sin_h * error[..., 1]
    lateral = -sin_h * error[..., 0] + cos_h * error[..., 1]
    return lateral, longitudinal


def joint_hits(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_heading_rad: np.ndarray, gt_valid: np.ndarray,
               horizon_step: int, lateral_threshold_m: np.ndarray | float,
               longitudinal_threshold_m: np.ndarray | float) -> np.ndarray | None:
    """Which joint samples hit at the horizon step: every agent within both of its thresholds.

    Args:
        pred_xy_m: (K, M, T, 2); gt_xy_m: (M, T, 2); gt_heading_rad: (M, T); gt_valid: (M, T) bool.
        horizon_step: the future index evaluated.
        lateral_threshold_m, longitudinal_threshold_m: (M,) or scalars, already speed-scaled
            (see `scaled_miss_thresholds_m`).
    Returns:
        (K,) bool, or None if any agent's ground truth is invalid at the horizon step.
    """
    if not np.asarray(gt_valid, bool)[:, horizon_step].all():
        return None
    lateral, longitudinal = lateral_longitudinal_errors_m(
        np.asarray(pred_xy_m, float)[:, :, horizon_step],  # (K, M, 2)
        np.asarray(gt_xy_m, float)[None, :, horizon_step],  # (1, M, 2)
        np.asarray(gt_heading_rad, float)[None, :, horizon_step])  # (1, M)
    within = (np.abs(lateral) <= lateral_threshold_m) & (np.abs(longitudinal) <= longitudinal_threshold_m)  # (K, M)
    return within.all(axis=1)  # (K,)


def scaled_miss_thresholds_m(config: MotionMetricsConfig, horizon_index: int,
                             current_speed_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each agent's (lateral, longitudinal) thresholds at `config.horizons_s[horizon_index]`: (M,) -> (M,), (M,)."""
    scale = speed_scale(current_speed_mps, config.speed_scale_lower_mps, config.speed_scale_upper_mps,
                        config.min_speed_scale)  # (M,)
    return (config.lateral_miss_threshold_m[horizon_index] * scale,
            config.longitudinal_miss_threshold_m[horizon_index] * scale)


# ----------------------------------------------------------------------------------------------
# Overlap


def headings_from_positions_rad(xy_m: np.ndarray, start_xy_m: np.ndarray, start_heading_rad: np.ndarray,
                                min_step_m: float) -> np.ndarray:
    """Headings of a predicted track from consecutive positions.

    Args: xy_m (M, T, 2); start_xy_m (M, 2) and start_heading_rad (M,): the current state.
    Returns (M, T): the direction of the step into each position; a step shorter than (or equal to)
    `min_step_m` keeps the previous heading (the start heading before the first long-enough step).
    """
    xy = np.asarray(xy_m, float)
    previous = np.concatenate([np.asarray(start_xy_m, float)[:, None], xy[:, :-1]], axis=1)  # (M, T, 2)
    step = xy - previous  # (M, T, 2)
    candidates = np.concatenate([np.asarray(start_heading_rad, float)[:, None],
                                 np.arctan2(step[..., 1], step[..., 0])], axis=1)  # (M, T + 1)
    moving = np.concatenate([np.ones((xy.shape[0], 1), bool), np.linalg.norm(step, axis=-1) > min_step_m], axis=1)
    source = np.maximum.accumulate(np.where(moving, np.arange(xy.shape[1] + 1), 0), axis=1)  # last long step
    return np.take_along_axis(candidates, source, axis=1)[:, 1:]  # (M, T)


def sample_overlap_steps(pred_xy_m: np.ndarray, pred_heading_rad: np.ndarray, length_m: np.ndarray,
                         width_m: np.ndarray, agent_valid: np.ndarray, others_xy_m: np.ndarray,
                         others_heading_rad: np.ndarray, others_length_m: np.ndarray, others_width_m: np.ndarray,
                         others_valid: np.ndarray) -> np.ndarray:
    """At which steps each agent of one joint sample overlaps something.

    Args:
        pred_xy_m (M, T, 2), pred_heading_rad (M, T): the sample's boxes (see `headings_from_positions_rad`).
        length_m, width_m (M,): the agents' ground-truth sizes.
        agent_valid (M, T) bool: steps at which each agent is tested (its ground-truth validity).
        others_xy_m (O, T, 2), others_heading_rad (O, T), others_length_m, others_width_m (O,),
        others_valid (O, T) bool: the ground-truth boxes of every other object.
    Returns:
        (M, T) bool: the agent's box intersects another object's valid box, or another agent's box
        (both agents tested at that step), at that step.
    """
    xy, heading = np.asarray(pred_xy_m, float), np.asarray(pred_heading_rad, float)  # (M, T, 2), (M, T)
    valid = np.asarray(agent_valid, bool)  # (M, T)
    length, width = np.asarray(length_m, float), np.asarray(width_m, float)  # (M,)
    others_ok = np.asarray(others_valid, bool)  # (O, T)
    others_xy = np.where(others_ok[..., None], np.asarray(others_xy_m, float), 0.0)  # (O, T, 2), no NaN padding
    others_heading = np.where(others_ok, np.asarray(others_heading_rad, float), 0.0)  # (O, T)

    versus_others = boxes_overlap(
        xy[:, None], heading[:, None], length[:, None, None], width[:, None, None],
        others_xy[None], others_heading[None], np.asarray(others_length_m, float)[None, :, None],
        np.asarray(others_width_m, float)[None, :, None])  # (M, O, T)
    versus_others &= valid[:, None] & others_ok[None]
    versus_agents = boxes_overlap(
        xy[:, None], heading[:, None], length[:, None, None], width[:, None, None],
        xy[None], heading[None], length[None, :, None], width[None, :, None])  # (M, M, T)
    versus_agents &= valid[:, None] & valid[None] & ~np.eye(len(length), dtype=bool)[..., None]
    return versus_others.any(axis=1) | versus_agents.any(axis=1)  # (M, T)


def sample_overlaps(pred_xy_m: np.ndarray, pred_heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
                    agent_valid: np.ndarray, others_xy_m: np.ndarray, others_heading_rad: np.ndarray,
                    others_length_m: np.ndarray, others_width_m: np.ndarray, others_valid: np.ndarray,
                    horizon_step: int) -> np.ndarray:
    """Which agents of one joint sample overlap something at some step 0..horizon_step: (M,) bool.

    Arguments as `sample_overlap_steps`; only the steps up to the horizon are tested.
    """
    steps = slice(0, horizon_step + 1)
    return sample_overlap_steps(
        np.asarray(pred_xy_m)[:, steps], np.asarray(pred_heading_rad)[:, steps], length_m, width_m,
        np.asarray(agent_valid)[:, steps], np.asarray(others_xy_m)[:, steps], np.asarray(others_heading_rad)[:, steps],
        others_length_m, others_width_m, np.asarray(others_valid)[:, steps]).any(axis=1)  # (M,)


# ----------------------------------------------------------------------------------------------
# Average precision


def greedy_true_positives(scores: np.ndarray, hits: np.ndarray) -> np.ndarray:
    """One scene's true positives: only its highest-scored hit (stable on ties). (K,), (K,) -> (K,) bool."""
    scores, hits = np.asarray(scores, float), np.asarray(hits, bool)
    true_positive = np.zeros(hits.shape, bool)
    order = np.argsort(-scores, kind="stable")
    first = np.flatnonzero(hits[order])
    if first.size:
        true_positive[order[first[0]]] = True
    return true_positive


def average_precision(scores: np.ndarray, true_positive: np.ndarray, num_positives: int) -> float:
    """VOC-interpolated AP: the area under the precision envelope of the score-ranked list.

    Args: scores (N,), true_positive (N,) bool (at most `num_positives` True), num_positives: the
    number of ground-truth positives (scenes). Returns NaN when `num_positives` is 0.
    """
    if num_positives <= 0:
        return float("nan")
    scores, true_positive = np.asarray(scores, float), np.asarray(true_positive, bool)
    if true_positive.sum() > num_positives:
        raise ScenarioError(f"true_positive: {int(true_positive.sum())} true positives for {num_positives} positives")
    ranked = true_positive[np.argsort(-scores, kind="stable")]  # (N,)
    cum_tp = np.cumsum(ranked)
    precision = cum_tp / np.arange(1, ranked.size + 1)
    recall = cum_tp / num_positives
    envelope = np.maximum.accumulate(precision[::-1])[::-1]  # best precision at this recall or beyond
    recall_gain = np.diff(recall, prepend=0.0)
    return float(np.sum(recall_gain * envelope))


def mean_average_precision(buckets: Sequence[TrajectoryType], scores: Sequence[np.ndarray],
                           hits: Sequence[np.ndarray]) -> tuple[float, dict[TrajectoryType, float]]:
    """mAP over scenes: per-bucket AP with greedy first-true-positive per scene, mean over non-empty buckets.

    Args: one entry per scene: its mAP bucket, scores (K,) and hits (K,) (K may differ per scene).
    Returns (mAP, {bucket: AP} for the non-empty buckets); mAP is NaN when there is no scene.
    """
    if not len(buckets) == len(scores) == len(hits):
        raise ScenarioError(f"buckets/scores/hits: expected one entry per scene, got {len(buckets)}, "
                            f"{len(scores)}, {len(hits)}")
    per_bucket: dict[TrajectoryType, float] = {}
    for bucket in MAP_BUCKETS:
        members = [i for i, b in enumerate(buckets) if map_bucket(b) is bucket]
        if not members:
            continue
        pooled_scores = np.concatenate([np.asarray(scores[i], float) for i in members])
        pooled_tp = np.concatenate([greedy_true_positives(scores[i], hits[i]) for i in members])
        per_bucket[bucket] = average_precision(pooled_scores, pooled_tp, len(members))
    mean = float(np.mean(list(per_bucket.values()))) if per_bucket else float("nan")
    return mean, per_bucket


# ----------------------------------------------------------------------------------------------
# One scene's arrays


def _shape_text(shape: tuple[int | str, ...]) -> str:
    """A shape as numpy prints it, with letters for named sizes: (K, M, T, 2), (K,)."""
    inner = ", ".join(str(s) for s in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def _array(name: str, value: object, shape: tuple[int | str, ...], dims: dict[str, int], kind: str) -> np.ndarray:
    """Check one input's shape (letters bind sizes shared between inputs) and dtype ('f' or 'b')."""
    arr = np.asarray(value)
    want = _shape_text(shape)
    if kind == "b" and arr.dtype.kind != "b":
        raise ScenarioError(f"{name}: expected a bool array of shape {want}, got dtype {arr.dtype}")
    if kind == "f":
        if arr.dtype.kind not in "fiu":
            raise ScenarioError(f"{name}: expected a float array of shape {want}, got dtype {arr.dtype}")
        arr = arr.astype(float)
    if arr.ndim != len(shape):
        raise ScenarioError(f"{name}: expected shape {want}, got {arr.shape}")
    for size, actual in zip(shape, arr.shape):
        expected = size if isinstance(size, int) else dims.setdefault(size, actual)
        if expected != actual:
            bound = _shape_text(tuple(s if isinstance(s, int) else dims.get(s, s) for s in shape))
            raise ScenarioError(f"{name}: expected shape {want} = {bound}, got {arr.shape}")
    return arr


def _finite(name: str, arr: np.ndarray, where: np.ndarray | None = None) -> None:
    """Require finite values (only where `where` is True, broadcast over trailing axes)."""
    bad = ~np.isfinite(arr)
    if where is not None:
        bad &= where.reshape(where.shape + (1,) * (arr.ndim - where.ndim))
    if bad.any():
        raise ScenarioError(f"{name}: non-finite value at index {tuple(np.argwhere(bad)[0].tolist())}")


@dataclasses.dataclass(frozen=True, eq=False)
class MotionScene:
    """One scene's predictions and ground truth, validated on construction.

    Fields (K samples, M agents, T future steps, O other objects; array-likes are converted):
        pred_xy_m (K, M, T, 2): predicted positions; joint sample k is pred_xy_m[k].
        scores (K,): sample scores or log-probabilities (higher is more likely).
        gt_xy_m (M, T, 2), gt_heading_rad (M, T), gt_speed_mps (M, T): ground-truth future; any value
            (NaN included) is allowed where gt_valid is False.
        gt_valid (M, T) bool.
        current_xy_m (M, 2), current_heading_rad (M,), current_speed_mps (M,): the state at the
            current step (the speed scales the miss thresholds; the rest seeds overlap headings and
            the trajectory type).
        length_m, width_m (M,): the agents' ground-truth box sizes.
        others_*: the ground-truth boxes of every other object: others_xy_m (O, T, 2),
            others_heading_rad (O, T), others_length_m (O,), others_width_m (O,), others_valid (O, T);
            leave all out for no other object.
    """

    pred_xy_m: np.ndarray
    scores: np.ndarray
    gt_xy_m: np.ndarray
    gt_heading_rad: np.ndarray
    gt_speed_mps: np.ndarray
    gt_valid: np.ndarray
    current_xy_m: np.ndarray
    current_heading_rad: np.ndarray
    current_speed_mps: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    others_xy_m: np.ndarray | None = None
    others_heading_rad: np.ndarray | None = None
    others_length_m: np.ndarray | None = None
    others_width_m: np.ndarray | None = None
    others_valid: np.ndarray | None = None

    def __post_init__(self) -> None:
        others = ("others_xy_m", "others_heading_rad", "others_length_m", "others_width_m", "others_valid")
        given = [getattr(self, name) is not None for name in others]
        if any(given) and not all(given):
            missing = [name for name, g in zip(others, given) if not g]
            raise ScenarioError(f"{', '.join(missing)}: give all others_* arrays or none")
        dims: dict[str, int] = {}
        spec: tuple[tuple[str, tuple[int | str, ...], str], ...] = (
            ("pred_xy_m", ("K", "M", "T", 2), "f"), ("scores", ("K",), "f"), ("gt_xy_m", ("M", "T", 2), "f"),
            ("gt_heading_rad", ("M", "T"), "f"), ("gt_speed_mps", ("M", "T"), "f"), ("gt_valid", ("M", "T"), "b"),
            ("current_xy_m", ("M", 2), "f"), ("current_heading_rad", ("M",), "f"),
            ("current_speed_mps", ("M",), "f"), ("length_m", ("M",), "f"), ("width_m", ("M",), "f"))
        for name, shape, kind in spec:
            object.__setattr__(self, name, _array(name, getattr(self, name), shape, dims, kind))
        for name in ("K", "M", "T"):
            if dims[name] < 1:
                raise ScenarioError(f"pred_xy_m: expected at least one entry on axis {name}, "
                                    f"got shape {self.pred_xy_m.shape}")
        if not all(given):
            t = dims["T"]
            object.__setattr__(self, "others_xy_m", np.zeros((0, t, 2)))
            object.__setattr__(self, "others_heading_rad", np.zeros((0, t)))
            object.__setattr__(self, "others_length_m", np.zeros(0))
            object.__setattr__(self, "others_width_m", np.zeros(0))
            object.__setattr__(self, "others_valid", np.zeros((0, t), bool))
        else:
            for name, shape, kind in (("others_xy_m", ("O", "T", 2), "f"), ("others_heading_rad", ("O", "T"), "f"),
                                      ("others_length_m", ("O",), "f"), ("others_width_m", ("O",), "f"),
                                      ("others_valid", ("O", "T"), "b")):
                object.__setattr__(self, name, _array(name, getattr(self, name), shape, dims, kind))
        for name in ("pred_xy_m", "scores", "current_xy_m", "current_heading_rad", "current_speed_mps",
                     "length_m", "width_m", "others_length_m", "others_width_m"):
            _finite(name, getattr(self, name))
        for name in ("gt_xy_m", "gt_heading_rad", "gt_speed_mps"):
            _finite(name, getattr(self, name), self.gt_valid)
        for name in ("others_xy_m", "others_heading_rad"):
            _finite(name, getattr(self, name), self.others_valid)
        for name in ("length_m", "width_m", "others_length_m", "others_width_m"):
            if (getattr(self, name) <= 0).any():
                raise ScenarioError(f"{name}: box sizes must be positive, got {getattr(self, name)}")

    @property
    def num_samples(self) -> int:
        return self.pred_xy_m.shape[0]

    @property
    def num_agents(self) -> int:
        return self.pred_xy_m.shape[1]

    @property
    def num_steps(self) -> int:
        return self.pred_xy_m.shape[2]


def marginal_scene(pred_xy_m: np.ndarray, scores: np.ndarray, gt_xy_m: np.ndarray, gt_heading_rad: np.ndarray,
                   gt_speed_mps: np.ndarray, gt_valid: np.ndarray, current_xy_m: np.ndarray,
                   current_heading_rad: float, current_speed_mps: float, length_m: float, width_m: float,
                   others_xy_m: np.ndarray | None = None, others_heading_rad: np.ndarray | None = None,
                   others_length_m: np.ndarray | None = None, others_width_m: np.ndarray | None = None,
                   others_valid: np.ndarray | None = None) -> MotionScene:
    """A single-agent scene as a joint scene with M = 1.

    Shapes: pred_xy_m (K, T, 2); scores (K,); gt_xy_m (T, 2); gt_heading_rad, gt_speed_mps,
    gt_valid (T,); current_xy_m (2,); scalars for the current heading, speed and box size; others_*
    as in `MotionScene`.
    """
    pred = np.asarray(pred_xy_m)
    if pred.ndim != 3:
        raise ScenarioError(f"pred_xy_m: expected shape (K, T, 2) for a marginal scene, got {pred.shape}")
    return MotionScene(
        pred_xy_m=pred[:, None], scores=scores, gt_xy_m=np.asarray(gt_xy_m)[None],
        gt_heading_rad=np.asarray(gt_heading_rad)[None], gt_speed_mps=np.asarray(gt_speed_mps)[None],
        gt_valid=np.asarray(gt_valid)[None], current_xy_m=np.asarray(current_xy_m)[None],
        current_heading_rad=np.atleast_1d(current_heading_rad), current_speed_mps=np.atleast_1d(current_speed_mps),
        length_m=np.atleast_1d(length_m), width_m=np.atleast_1d(width_m), others_xy_m=others_xy_m,
        others_heading_rad=others_heading_rad, others_length_m=others_length_m, others_width_m=others_width_m,
        others_valid=others_valid)


def marginal_min_ade_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray, horizon_step: int) -> float:
    """`min_ade_m` for one agent: (K, T, 2), (T, 2), (T,)."""
    return min_ade_m(np.asarray(pred_xy_m)[:, None], np.asarray(gt_xy_m)[None], np.asarray(gt_valid)[None],
                     horizon_step)


def marginal_min_fde_m(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_valid: np.ndarray, horizon_step: int) -> float:
    """`min_fde_m` for one agent: (K, T, 2), (T, 2), (T,)."""
    return min_fde_m(np.asarray(pred_xy_m)[:, None], np.asarray(gt_xy_m)[None], np.asarray(gt_valid)[None],
                     horizon_step)


def marginal_hits(pred_xy_m: np.ndarray, gt_xy_m: np.ndarray, gt_heading_rad: np.ndarray, gt_valid: np.ndarray,
                  horizon_step: int, lateral_threshold_m: float, longitudinal_threshold_m: float) -> np.ndarray | None:
    """`joint_hits` for one agent: (K, T, 2), (T, 2), (T,), (T,) -> (K,) bool or None."""
    return joint_hits(np.asarray(pred_xy_m)[:, None], np.asarray(gt_xy_m)[None], np.asarray(gt_heading_rad)[None],
                      np.asarray(gt_valid)[None], horizon_step, lateral_threshold_m, longitudinal_threshold_m)


# ----------------------------------------------------------------------------------------------
# Per-scene results and the accumulator


@dataclasses.dataclass(frozen=True, eq=False)
class HorizonResult:
    """One scene's numbers at one horizon.

    min_ade_m: NaN when no ground-truth step up to the horizon is valid.
    min_fde_m, hits (K,) bool: NaN / None when an agent's ground truth is invalid at the horizon step.
    overlap: whether the most likely sample overlaps; None when no agent step up to the horizon is valid.
    """

    horizon_s: float
    min_ade_m: float
    min_fde_m: float
    hits: np.ndarray | None
    overlap: bool | None

    @property
    def miss(self) -> bool | None:
        """True when no sample hits (None when undefined)."""
        return None if self.hits is None else not bool(self.hits.any())


@dataclasses.dataclass(frozen=True, eq=False)
class SceneResult:
    """What the accumulator keeps of a scene: its mAP bucket, its scores (K,) and one result per horizon."""

    bucket: TrajectoryType
    scores: np.ndarray
    horizons: tuple[HorizonResult, ...]


def scene_bucket(scene: MotionScene) -> TrajectoryType:
    """The mAP bucket of a scene: the trajectory type of agent 0 from the current step to its last valid step."""
    xy = np.concatenate([scene.current_xy_m[:1], scene.gt_xy_m[0]])  # (T + 1, 2)
    heading = np.concatenate([scene.current_heading_rad[:1], scene.gt_heading_rad[0]])  # (T + 1,)
    speed = np.concatenate([scene.current_speed_mps[:1], scene.gt_speed_mps[0]])  # (T + 1,)
    valid = np.concatenate([[True], scene.gt_valid[0]])  # (T + 1,)
    return map_bucket(classify_trajectory(xy, heading, speed, valid))


def evaluate_scene(scene: MotionScene, config: MotionMetricsConfig) -> SceneResult:
    """All per-scene numbers at every horizon of `config`.

    Raises:
        ScenarioError: if the scene has fewer future steps than the longest horizon needs.
    """
    steps = config.horizon_steps
    if max(steps) >= scene.num_steps:
        raise ScenarioError(f"pred_xy_m: horizon {config.horizons_s[int(np.argmax(steps))]} s needs "
                            f"{max(steps) + 1} future steps at dt_s={config.dt_s}, got T={scene.num_steps}")
    best = int(np.argmax(scene.scores))  # most likely sample (first on ties)
    best_heading = headings_from_positions_rad(scene.pred_xy_m[best], scene.current_xy_m, scene.current_heading_rad,
                                               config.min_heading_step_m)  # (M, T)
    overlap_steps = sample_overlap_steps(
        scene.pred_xy_m[best], best_heading, scene.length_m, scene.width_m, scene.gt_valid, scene.others_xy_m,
        scene.others_heading_rad, scene.others_length_m, scene.others_width_m, scene.others_valid).any(axis=0)  # (T,)
    results = []
    for index, (horizon_s, step) in enumerate(zip(config.horizons_s, steps)):
        lateral_m, longitudinal_m = scaled_miss_thresholds_m(config, index, scene.current_speed_mps)
        any_valid = bool(scene.gt_valid[:, : step + 1].any())
        overlap = bool(overlap_steps[: step + 1].any()) if any_valid else None
        results.append(HorizonResult(
            horizon_s=horizon_s,
            min_ade_m=min_ade_m(scene.pred_xy_m, scene.gt_xy_m, scene.gt_valid, step),
            min_fde_m=min_fde_m(scene.pred_xy_m, scene.gt_xy_m, scene.gt_valid, step),
            hits=joint_hits(scene.pred_xy_m, scene.gt_xy_m, scene.gt_heading_rad, scene.gt_valid, step,
                            lateral_m, longitudinal_m),
            overlap=overlap))
    return SceneResult(bucket=scene_bucket(scene), scores=scene.scores.copy(), horizons=tuple(results))


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


class MotionMetricsAccumulator:
    """Feeds scenes one at a time and summarises them; the config is frozen, the state is the result list.

    >>> acc = MotionMetricsAccumulator()
    >>> acc.add(scene)                       # doctest: +SKIP
    >>> acc.summary()[8.0]["mAP"]            # doctest: +SKIP

    `summary()` maps each horizon (seconds) to a dict with keys
        "minADE" (m), "minFDE" (m): means over scenes where defined;
        "MR": fraction of scenes (with valid ground truth at the horizon step) where no sample hits;
        "OR": fraction of scenes whose most likely sample overlaps something (scenes with a valid step);
        "mAP": mean over non-empty trajectory-type buckets of the VOC-interpolated AP;
        "num_scenes": scenes with valid ground truth at the horizon step (those behind minFDE, MR, mAP).
    Undefined values (no scene) are NaN. `flat_summary()` gives the same as "minADE@3s"-style keys.
    """

    def __init__(self, config: MotionMetricsConfig | None = None) -> None:
        self._config = config if config is not None else MotionMetricsConfig()
        self._results: list[SceneResult] = []

    @property
    def config(self) -> MotionMetricsConfig:
        return self._config

    @property
    def results(self) -> tuple[SceneResult, ...]:
        """Every scene's result so far, in the order added."""
        return tuple(self._results)

    def __len__(self) -> int:
        return len(self._results)

    def add(self, scene: MotionScene) -> SceneResult:
        """Evaluate one scene, keep its result and return it."""
        result = evaluate_scene(scene, self._config)
        self._results.append(result)
        return result

    def add_result(self, result: SceneResult) -> None:
        """Keep a result computed elsewhere (for example in a worker process)."""
        if tuple(h.horizon_s for h in result.horizons) != self._config.horizons_s:
            raise SpecError(f"result.horizons: expected horizons {self._config.horizons_s}, got "
                            f"{tuple(h.horizon_s for h in result.horizons)}")
        self._results.append(result)

    def reset(self) -> None:
        """Forget every scene."""
        self._results.clear()

    def average_precision_by_bucket(self, horizon_s: float) -> dict[TrajectoryType, float]:
        """The AP of each non-empty bucket at one horizon."""
        return self._map(self._horizon_index(horizon_s))[1]

    def summary(self) -> dict[float, dict[str, float]]:
        """{horizon_s: {"minADE", "minFDE", "MR", "OR", "mAP", "num_scenes"}}: see the class docstring."""
        out: dict[float, dict[str, float]] = {}
        for index, horizon_s in enumerate(self._config.horizons_s):
            rows = [r.horizons[index] for r in self._results]
            evaluable = [h for h in rows if h.hits is not None]
            out[horizon_s] = {
                "minADE": _mean([h.min_ade_m for h in rows if math.isfinite(h.min_ade_m)]),
                "minFDE": _mean([h.min_fde_m for h in evaluable]),
                "MR": _mean([float(bool(h.miss)) for h in evaluable]),
                "OR": _mean([float(h.overlap) for h in rows if h.overlap is not None]),
                "mAP": self._map(index)[0],
                "num_scenes": float(len(evaluable)),
            }
        return out

    def flat_summary(self) -> dict[str, float]:
        """`summary()` with keys like "minADE@3s", "mAP@8s", "num_scenes@5s" (for loggers)."""
        return {f"{name}@{horizon_s:g}s": value for horizon_s, metrics in self.summary().items()
                for name, value in metrics.items()}

    def _horizon_index(self, horizon_s: float) -> int:
        if horizon_s not in self._config.horizons_s:
            raise SpecError(f"horizon_s: {horizon_s} is not one of {self._config.horizons_s}")
        return self._config.horizons_s.index(horizon_s)

    def _map(self, index: int) -> tuple[float, dict[TrajectoryType, float]]:
        kept = [r for r in self._results if r.horizons[index].hits is not None]
        return mean_average_precision([r.bucket for r in kept], [r.scores for r in kept],
                                      [r.horizons[index].hits for r in kept])
