"""WOMD motion metrics (minADE, minFDE, miss rate, overlap rate, mAP) as pure numpy, equal to the official op.

What "equal" means: for the same problems, these numbers are those of Waymo's own motion-metrics
op (waymo-open-dataset 1.6.7, `py_metrics_ops.motion_metrics` with the challenge configuration),
at 10 Hz predictions (`MotionMetricsConfig.womd_10hz()`, steps 29/49/79) and at the challenge's 2 Hz
predictions (`MotionMetricsConfig.womd_2hz()`, steps 5/9/15). `benchmarks/waymo_crosscheck.py`
holds them against the op itself. The definitions below are restated from the op's documented
behaviour and source (`motion_metrics.cc`, `motion_metrics_utils.cc`), not copied.

Shapes: K = samples (joint samples in the joint case), M = agents predicted jointly (2 for the
interactive pair, 1 for the marginal case), TP = predicted steps (step s is (s + 1) * dt_s after
the current step), T = ground-truth future steps, O = other objects. Positions are metres,
headings radians (counter-clockwise from +x), speeds m/s. The ground truth comes at the track
rate (`track_dt_s`, WOMD's 10 Hz: T = TP * dt_s / track_dt_s, so predicted step s is ground-truth
row (s + 1) * ratio - 1) or, if T == TP, at the prediction rate. At 2 Hz only the first form is the
op exactly: the trajectory type reads the last valid 10 Hz state, which a 2 Hz track may not hold.

The marginal case is the joint case with M = 1 (`marginal_scene`): one implementation per metric.
Layout, waymax style: the metric maths are pure functions on arrays (`joint_ade_m`, `joint_hits`,
`overlap_headings_rad`, `best_sample_index`, `average_precision`, ...); `MotionScene` bundles and
validates one scene's arrays; `evaluate_scene` turns it into a `SceneResult`; and
`MotionMetricsAccumulator` keeps those and summarises them (mAP needs the whole set).

The op's definitions, one per point where a reasonable implementation could differ:
- Samples: only the first `max_predictions` (6) samples are read, in the order given (not by score).
- Inputs are rounded to float32, the op's tensor type. Coordinate differences are float32 like
  the op's, score ranking and normalisation too; the rest is float64 (the op's doubles).
- minADE: a sample's ADE is the mean over agents of each agent's own mean error over its valid
  steps up to the horizon; a scene where one agent has no valid step there has no minADE (NaN,
  left out of the mean). minFDE: the mean over agents of their errors at the horizon step,
  undefined when one agent is invalid there. Both are minimised over samples.
- Miss: a sample hits when every agent's error at the horizon step, rotated into that agent's
  ground-truth heading there and divided by its speed scale (from its speed at the current
  step), is within (<=) the lateral and the longitudinal threshold. A scene is a miss when no
  sample hits; undefined (left out) when an agent's ground truth is invalid at the horizon.
- Overlap: one sample, the first maximum of the confidences divided by their sum over all K
  samples (as float32; all equal when the sum is 0). NOTE: with a negative sum -- log-probabilities
  -- this picks the LEAST likely sample, as the op does: feed probabilities. Each agent's box, at
  every predicted step up to the horizon, is centred on the predicted position, with the ground-truth
  length and width of that step, and a heading from the predicted positions: the forward difference
  at step 0, the backward one at the last predicted step, and between them the circular mean of the
  directions into and out of the point (no hold for short steps). It is tested against the
  ground-truth box of every object that is valid at the current step AND at that step, the other
  agents of the scene included (their ground truth, not their prediction). An overlap is a
  positive intersection area (touching is not overlapping). Every scene counts in the denominator,
  also one with no valid agent step up to the horizon (scoring 0 there unless a box overlaps).
- Padded ground truth (the op's reading, which this module follows): the agent's box is tested
  even at steps where its own ground truth is invalid, with that step's size. Pass sizes per step
  (length_m (M, T)) to reproduce data padded the tf.Example way (-1 at invalid steps): a box whose
  length * width is not positive never overlaps, and one with both sides negative (-1 x -1) is the
  |length| x |width| box, as the op's polygon of those corners is. Per-agent sizes (M,) mean the
  real box at every step. `overlap_valid_steps_only=True` (the project's option, off by default)
  tests an agent's box only at steps where its ground truth is valid.
- mAP: bucket of a scene: the highest-priority trajectory type of its agents
  (`trajectory_type.joint_trajectory_type`; classified from the current state to the last valid
  future state); none when no agent has a type (the scene is then not in mAP). Within a scene the
  samples are ranked by score (stable on ties); the first hit is the true positive, later hits are
  false positives. Per bucket, the samples of its scenes are pooled and ranked by score, FALSE
  POSITIVES FIRST ON EQUAL SCORES; recall counts one positive per scene that has a miss result;
  AP is the area under the precision envelope (VOC, every sample); mAP is the mean over non-empty
  buckets. Scores are compared across scenes, so feed one kind of score everywhere.
Reporting (not a definition): an undefined mean is NaN here where the op reports 0. The op also
reports each object type apart (a joint pair under its agents' highest-priority type: cyclist,
pedestrian, vehicle); this module has no object types, so keep one type per accumulator.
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
    joint_trajectory_type,
    map_bucket,
)
from m2i_sim.scenario.geometry import boxes_overlap

# The WOMD benchmark's miss thresholds (lateral, longitudinal) in metres before speed scaling.
WOMD_MISS_THRESHOLDS_M: Mapping[float, tuple[float, float]] = {3.0: (1.0, 2.0), 5.0: (1.8, 3.6), 8.0: (3.0, 6.0)}


def _f32(values: object) -> np.ndarray:
    """Values as the op's float32 tensors hold them, in float64 for the arithmetic."""
    return np.asarray(values, dtype=np.float32).astype(np.float64)


# ----------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class MotionMetricsConfig:
    """What to measure; the defaults are the WOMD challenge's at 10 Hz predictions (`womd_10hz`).

    `lateral_miss_threshold_m[i]` and `longitudinal_miss_threshold_m[i]` belong to `horizons_s[i]`.
    """

    dt_s: float = 0.1  # time between predicted steps: 0.1 s (10 Hz) or the challenge's 0.5 s (2 Hz)
    track_dt_s: float = 0.1  # time between ground-truth steps (WOMD tracks: 10 Hz)
    horizons_s: tuple[float, ...] = (3.0, 5.0, 8.0)
    lateral_miss_threshold_m: tuple[float, ...] = (1.0, 1.8, 3.0)
    longitudinal_miss_threshold_m: tuple[float, ...] = (2.0, 3.6, 6.0)
    # Speed scale on the thresholds: `min_speed_scale` below the lower speed, 1 above the upper one.
    speed_scale_lower_mps: float = 1.4
    speed_scale_upper_mps: float = 11.0
    min_speed_scale: float = 0.5
    # The op reads the first `max_predictions` samples of a scene, in the order given.
    max_predictions: int = 6
    # The project's option (the op: False): test an agent's overlap box only where its ground truth is valid.
    overlap_valid_steps_only: bool = False

    def __post_init__(self) -> None:
        for name in ("dt_s", "track_dt_s"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise SpecError(f"{name}: expected a positive number of seconds, got {value}")
        _ = self.track_steps_per_prediction_step  # raises SpecError unless a whole number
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
        if not (isinstance(self.max_predictions, int) and self.max_predictions >= 1):
            raise SpecError(f"max_predictions: expected a positive int, got {self.max_predictions!r}")

    @classmethod
    def womd_10hz(cls) -> MotionMetricsConfig:
        """The challenge's thresholds with 10 Hz predictions (80 steps; horizons at steps 29, 49, 79)."""
        return cls()

    @classmethod
    def womd_2hz(cls) -> MotionMetricsConfig:
        """The challenge configuration itself: 2 Hz predictions (16 steps; horizons at steps 5, 9, 15)."""
        return cls(dt_s=0.5)

    @property
    def horizon_steps(self) -> tuple[int, ...]:
        """The predicted-step index of each horizon (29, 49, 79 at 10 Hz; 5, 9, 15 at 2 Hz)."""
        return tuple(horizon_step_index(h, self.dt_s) for h in self.horizons_s)

    @property
    def track_steps_per_prediction_step(self) -> int:
        """dt_s / track_dt_s (1 at 10 Hz, 5 at 2 Hz)."""
        ratio = self.dt_s / self.track_dt_s
        whole = round(ratio)
        if whole < 1 or abs(ratio - whole) > 1e-6 * ratio:
            raise SpecError(f"dt_s: {self.dt_s} s is not a whole number of track_dt_s={self.track_dt_s} s steps")
        return int(whole)


def horizon_step_index(horizon_s: float, dt_s: float) -> int:
    """The predicted-step index evaluated for a horizon: round(horizon_s / dt_s) - 1 (step 0 is at dt_s).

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


# ----------------------------------------------------------------------------------------------
# Miss rate


def speed_scale(speed_mps: np.ndarray | float, lower_mps: float = 1.4, upper_mps: float = 11.0,
                min_scale: float = 0.5) -> np.ndarray:
    """Miss-threshold scale: `min_scale` below `lower_mps`, 1 above `upper_mps`, linear between. (...) -> (...).

    Speeds and bounds are read as the op's floats.
    """
    lower, upper = float(np.float32(lower_mps)), float(np.float32(upper_mps))
    low = float(np.float32(min_scale))
    return np.interp(_f32(speed_mps), [lower, upper], [low, 1.0])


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
        error, _f32(gt_heading_rad)[None, :, horizon_step])  # (K, M) each
    scale = np.asarray(scale, float)
    within = ((np.abs(lateral / scale) <= float(np.float32(lateral_threshold_m)))
              & (np.abs(longitudinal / scale) <= float(np.float32(longitudinal_threshold_m))))  # (K, M)
    return within.all(axis=1)  # (K,)


# ----------------------------------------------------------------------------------------------
# Overlap


def best_sample_index(scores: np.ndarray, max_predictions: int) -> int:
    """The sample the overlap rate tests: the first maximum of the normalised confidences.

    The op divides each (float32) score by their float32 sum over all samples (all equal when the
    sum is 0) and takes the first maximum among the first `max_predictions`. With positive scores
    that is the most likely sample; with a negative sum (log-probabilities) it is the least likely.
    """
    confidences = np.asarray(scores, np.float32)  # (K,)
    total = np.float32(0.0)
    for value in confidences:  # a sequential float32 sum, as the op adds them
        total = np.float32(total + value)
    if total == 0:
        return 0
    return int(np.argmax((confidences / total)[:max_predictions]))


def overlap_headings_rad(xy_m: np.ndarray) -> np.ndarray:
    """The op's box headings along a predicted track: (M, T, 2) -> (M, T).

    Step 0: the direction to step 1; the last step: the direction from the one before; between:
    the circular mean of the directions into and out of the point, atan2(sin a + sin b, cos a + cos b).
    A zero-length step points along +x. A track of one step has heading 0.
    """
    xy = np.asarray(xy_m, float)
    num_agents, num_steps = xy.shape[:2]
    if num_steps < 2:
        return np.zeros((num_agents, num_steps))
    step = np.diff(xy, axis=1)  # (M, T - 1, 2): step t goes from point t to point t + 1
    direction = np.arctan2(step[..., 1], step[..., 0])  # (M, T - 1)
    into, out = direction[:, :-1], direction[:, 1:]  # (M, T - 2) each, for the points 1..T-2
    middle = np.arctan2(np.sin(out) + np.sin(into), np.cos(out) + np.cos(into))
    return np.concatenate([direction[:, :1], middle, direction[:, -1:]], axis=1)  # (M, T)


def signed_boxes_overlap(center_a_m: np.ndarray, heading_a_rad: np.ndarray, length_a_m: np.ndarray,
                         width_a_m: np.ndarray, center_b_m: np.ndarray, heading_b_rad: np.ndarray,
                         length_b_m: np.ndarray, width_b_m: np.ndarray) -> np.ndarray:
    """`boxes_overlap` reading sizes as the op's box polygons do (broadcasting as `boxes_overlap`).

    A box whose length * width is not positive (one side negative, or zero) has no area and never
    overlaps; one with both sides negative is the |length| x |width| box (tf.Example pads sizes with -1).
    """
    length_a, width_a = np.asarray(length_a_m, float), np.asarray(width_a_m, float)
    length_b, width_b = np.asarray(length_b_m, float), np.asarray(width_b_m, float)
    has_area = (length_a * width_a > 0) & (length_b * width_b > 0)
    return boxes_overlap(center_a_m, heading_a_rad, np.abs(length_a), np.abs(width_a), center_b_m, heading_b_rad,
                         np.abs(length_b), np.abs(width_b)) & has_area


@dataclasses.dataclass(frozen=True, eq=False)
class GroundTruthBoxes:
    """Boxes an overlap is tested against, at the predicted steps: Q objects, TP steps.

    xy_m (Q, TP, 2), heading_rad (Q, TP), length_m (Q, TP), width_m (Q, TP); present (Q, TP) bool:
    valid at the current step and at that step; agent_row (Q,) int: the scene agent a box belongs
    to (-1 for other objects), so an agent is never tested against itself.
    """

    xy_m: np.ndarray
    heading_rad: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    present: np.ndarray
    agent_row: np.ndarray


def overlap_steps(pred_xy_m: np.ndarray, length_m: np.ndarray, width_m: np.ndarray, tested: np.ndarray,
                  targets: GroundTruthBoxes) -> np.ndarray:
    """At which predicted steps some agent's box of one sample overlaps a target box: (TP,) bool.

    Args: pred_xy_m (M, TP, 2): the sample; length_m, width_m (M, TP): the agents' sizes at each
    step; tested (M, TP) bool: the steps at which each agent's box is tested; targets: see
    `GroundTruthBoxes`. Headings come from `overlap_headings_rad`.
    """
    xy = np.asarray(pred_xy_m, float)  # (M, TP, 2)
    heading = overlap_headings_rad(xy)  # (M, TP)
    present = np.where(targets.present[..., None], targets.xy_m, 0.0)  # (Q, TP, 2), no NaN padding
    hit = signed_boxes_overlap(
        xy[:, None], heading[:, None], length_m[:, None], width_m[:, None],
        present[None], np.where(targets.present, targets.heading_rad, 0.0)[None],
        targets.length_m[None], targets.width_m[None])  # (M, Q, TP)
    not_self = targets.agent_row[None, :] != np.arange(xy.shape[0])[:, None]  # (M, Q)
    hit &= targets.present[None] & not_self[..., None] & np.asarray(tested, bool)[:, None]
    return hit.any(axis=(0, 1))  # (TP,)


# ----------------------------------------------------------------------------------------------
# Average precision


def greedy_true_positives(scores: np.ndarray, hits: np.ndarray) -> np.ndarray:
    """One scene's true positives: only its highest-scored hit (stable on ties). (K,), (K,) -> (K,) bool.

    Scores are compared as float32. (Which of two tied hits is the true positive does not change
    AP: the pooled ranking puts false positives first on equal scores.)
    """
    scores, hits = np.asarray(scores, np.float32), np.asarray(hits, bool)
    true_positive = np.zeros(hits.shape, bool)
    order = np.argsort(-scores, kind="stable")
    first = np.flatnonzero(hits[order])
    if first.size:
        true_positive[order[first[0]]] = True
    return true_positive


def average_precision(scores: np.ndarray, true_positive: np.ndarray, num_positives: int) -> float:
    """VOC-interpolated AP: the area under the precision envelope of the score-ranked list.

    Args: scores (N,), true_positive (N,) bool (at most `num_positives` True), num_positives: the
    number of ground-truth positives (scenes). Ranked by float32 score, false positives first on
    equal scores. Returns NaN when `num_positives` is 0.
    """
    if num_positives <= 0:
        return float("nan")
    scores, true_positive = np.asarray(scores, np.float32), np.asarray(true_positive, bool)
    if true_positive.sum() > num_positives:
        raise ScenarioError(f"true_positive: {int(true_positive.sum())} true positives for {num_positives} positives")
    ranked = true_positive[np.lexsort((true_positive, -scores))]  # (N,): by score, then False before True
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


def _sizes(name: str, value: object, rows: str, dims: dict[str, int], valid: np.ndarray) -> np.ndarray:
    """A box size per object (rows,) or per object and step (rows, T): finite, positive where valid."""
    ndim = np.ndim(value)
    arr = _array(name, value, (rows,) if ndim == 1 else (rows, "T"), dims, "f")
    _finite(name, arr)
    bad = arr <= 0 if arr.ndim == 1 else (arr <= 0) & valid
    if bad.any():
        raise ScenarioError(f"{name}: box sizes must be positive (at valid steps, if given per step), got "
                            f"{arr[tuple(np.argwhere(bad)[0])]} at index {tuple(np.argwhere(bad)[0].tolist())}")
    return arr


def _finite(name: str, arr: np.ndarray, where: np.ndarray | None = None) -> None:
    """Require finite values (only where `where` is True, broadcast over trailing axes)."""
    bad = ~np.isfinite(arr)
    if where is not None:
        bad &= where.reshape(where.shape + (1,) * (arr.ndim - where.ndim))
    if bad.any():
        raise ScenarioError(f"{name}: non-finite value at index {tuple(np.argwhere(bad)[0].tolist())}")


_OTHERS = ("others_xy_m", "others_heading_rad", "others_length_m", "others_width_m", "others_valid",
           "others_current_valid")


@dataclasses.dataclass(frozen=True, eq=False)
class MotionScene:
    """One scene's predictions and ground truth, validated on construction.

    Fields (K samples, M agents, TP predicted steps, T ground-truth steps, O other objects;
    array-likes are converted):
        pred_xy_m (K, M, TP, 2): predicted positions; joint sample k is pred_xy_m[k].
        scores (K,): sample confidences, higher is more likely. Feed probabilities (or any positive
            score): the overlap rate normalises them by their sum (see the module docstring).
        gt_xy_m (M, T, 2), gt_heading_rad (M, T), gt_speed_mps (M, T): ground-truth future, at the
            track rate (T = TP * dt_s / track_dt_s) or at the prediction rate (T = TP); any value
            (NaN included) is allowed where gt_valid is False.
        gt_valid (M, T) bool.
        current_xy_m (M, 2), current_heading_rad (M,), current_speed_mps (M,): the state at the
            current step (the speed scales the miss thresholds; the state starts the trajectory type).
        length_m, width_m: (M,) the agents' box sizes, or (M, T) per ground-truth step (any finite
            value at invalid steps: padding there is read as the op reads it, see the module docstring).
        current_valid (M,) bool, optional (default all True): an agent invalid at the current step
            has no trajectory type and is no overlap target.
        others_*: the ground-truth boxes of every other object: others_xy_m (O, T, 2),
            others_heading_rad (O, T), others_length_m and others_width_m (O,) or (O, T),
            others_valid (O, T), and others_current_valid (O,) bool: only objects valid at the
            current step are overlap targets. Give all six or none.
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
    others_current_valid: np.ndarray | None = None
    current_valid: np.ndarray | None = None

    def __post_init__(self) -> None:
        given = [getattr(self, name) is not None for name in _OTHERS]
        if any(given) and not all(given):
            missing = [name for name, g in zip(_OTHERS, given) if not g]
            raise ScenarioError(f"{', '.join(missing)}: give all others_* arrays or none")
        dims: dict[str, int] = {}
        spec: tuple[tuple[str, tuple[int | str, ...], str], ...] = (
            ("pred_xy_m", ("K", "M", "TP", 2), "f"), ("scores", ("K",), "f"), ("gt_xy_m", ("M", "T", 2), "f"),
            ("gt_heading_rad", ("M", "T"), "f"), ("gt_speed_mps", ("M", "T"), "f"), ("gt_valid", ("M", "T"), "b"),
            ("current_xy_m", ("M", 2), "f"), ("current_heading_rad", ("M",), "f"),
            ("current_speed_mps", ("M",), "f"))
        for name, shape, kind in spec:
            object.__setattr__(self, name, _array(name, getattr(self, name), shape, dims, kind))
        for name in ("K", "M", "TP", "T"):
            if dims[name] < 1:
                raise ScenarioError(f"pred_xy_m/gt_xy_m: expected at least one entry on axis {name}, "
                                    f"got shapes {self.pred_xy_m.shape}, {self.gt_xy_m.shape}")
        current_valid = np.ones(dims["M"], bool) if self.current_valid is None else self.current_valid
        object.__setattr__(self, "current_valid", _array("current_valid", current_valid, ("M",), dims, "b"))
        for name in ("length_m", "width_m"):
            object.__setattr__(self, name, _sizes(name, getattr(self, name), "M", dims, self.gt_valid))
        if not all(given):
            t = dims["T"]
            for name, empty in (("others_xy_m", np.zeros((0, t, 2))), ("others_heading_rad", np.zeros((0, t))),
                                ("others_length_m", np.zeros(0)), ("others_width_m", np.zeros(0)),
                                ("others_valid", np.zeros((0, t), bool)), ("others_current_valid", np.zeros(0, bool))):
                object.__setattr__(self, name, empty)
        else:
            for name, shape, kind in (("others_xy_m", ("O", "T", 2), "f"), ("others_heading_rad", ("O", "T"), "f"),
                                      ("others_valid", ("O", "T"), "b"), ("others_current_valid", ("O",), "b")):
                object.__setattr__(self, name, _array(name, getattr(self, name), shape, dims, kind))
            for name in ("others_length_m", "others_width_m"):
                object.__setattr__(self, name, _sizes(name, getattr(self, name), "O", dims, self.others_valid))
        for name in ("pred_xy_m", "scores", "current_xy_m", "current_heading_rad", "current_speed_mps"):
            _finite(name, getattr(self, name))
        for name in ("gt_xy_m", "gt_heading_rad", "gt_speed_mps"):
            _finite(name, getattr(self, name), self.gt_valid)
        for name in ("others_xy_m", "others_heading_rad"):
            _finite(name, getattr(self, name), self.others_valid)

    @property
    def num_samples(self) -> int:
        return self.pred_xy_m.shape[0]

    @property
    def num_agents(self) -> int:
        return self.pred_xy_m.shape[1]

    @property
    def num_steps(self) -> int:
        """Predicted steps (TP)."""
        return self.pred_xy_m.shape[2]

    @property
    def num_gt_steps(self) -> int:
        """Ground-truth future steps (T)."""
        return self.gt_xy_m.shape[1]


def marginal_scene(pred_xy_m: np.ndarray, scores: np.ndarray, gt_xy_m: np.ndarray, gt_heading_rad: np.ndarray,
                   gt_speed_mps: np.ndarray, gt_valid: np.ndarray, current_xy_m: np.ndarray,
                   current_heading_rad: float, current_speed_mps: float, length_m: float | np.ndarray,
                   width_m: float | np.ndarray, others_xy_m: np.ndarray | None = None,
                   others_heading_rad: np.ndarray | None = None, others_length_m: np.ndarray | None = None,
                   others_width_m: np.ndarray | None = None, others_valid: np.ndarray | None = None,
                   others_current_valid: np.ndarray | None = None, current_valid: bool = True) -> MotionScene:
    """A single-agent scene as a joint scene with M = 1.

    Shapes: pred_xy_m (K, TP, 2); scores (K,); gt_xy_m (T, 2); gt_heading_rad, gt_speed_mps,
    gt_valid (T,); current_xy_m (2,); scalars for the current heading and speed; length_m and
    width_m scalars or (T,) per step; others_* as in `MotionScene`; current_valid a bool.
    """
    pred = np.asarray(pred_xy_m)
    if pred.ndim != 3:
        raise ScenarioError(f"pred_xy_m: expected shape (K, TP, 2) for a marginal scene, got {pred.shape}")
    return MotionScene(
        pred_xy_m=pred[:, None], scores=scores, gt_xy_m=np.asarray(gt_xy_m)[None],
        gt_heading_rad=np.asarray(gt_heading_rad)[None], gt_speed_mps=np.asarray(gt_speed_mps)[None],
        gt_valid=np.asarray(gt_valid)[None], current_xy_m=np.asarray(current_xy_m)[None],
        current_heading_rad=np.atleast_1d(current_heading_rad), current_speed_mps=np.atleast_1d(current_speed_mps),
        length_m=np.asarray(length_m)[None], width_m=np.asarray(width_m)[None], others_xy_m=others_xy_m,
        others_heading_rad=others_heading_rad, others_length_m=others_length_m, others_width_m=others_width_m,
        others_valid=others_valid, others_current_valid=others_current_valid,
        current_valid=np.atleast_1d(np.asarray(current_valid, bool)))


# ----------------------------------------------------------------------------------------------
# Per-scene results and the accumulator


@dataclasses.dataclass(frozen=True, eq=False)
class HorizonResult:
    """One scene's numbers at one horizon.

    min_ade_m: NaN when some agent has no valid ground-truth step up to the horizon.
    min_fde_m, hits (K,) bool: NaN / None when an agent's ground truth is invalid at the horizon step.
    overlap: whether the tested sample (`best_sample_index`) overlaps something up to the horizon.
    """

    horizon_s: float
    min_ade_m: float
    min_fde_m: float
    hits: np.ndarray | None
    overlap: bool

    @property
    def miss(self) -> bool | None:
        """True when no sample hits (None when undefined)."""
        return None if self.hits is None else not bool(self.hits.any())


@dataclasses.dataclass(frozen=True, eq=False)
class SceneResult:
    """What the accumulator keeps of a scene: its mAP bucket (None: not in mAP), the scores (K,) it
    ranked and one result per horizon."""

    bucket: TrajectoryType | None
    scores: np.ndarray
    horizons: tuple[HorizonResult, ...]


def ground_truth_rows(scene: MotionScene, config: MotionMetricsConfig) -> np.ndarray:
    """The ground-truth row of each predicted step: (TP,) int.

    (s + 1) * ratio - 1 with ground truth at the track rate, s with ground truth at the prediction rate.

    Raises:
        ScenarioError: if the ground truth has neither length.
    """
    ratio = config.track_steps_per_prediction_step
    steps = np.arange(scene.num_steps)
    if scene.num_gt_steps == scene.num_steps * ratio:
        return (steps + 1) * ratio - 1
    if scene.num_gt_steps == scene.num_steps:
        return steps
    raise ScenarioError(f"gt_xy_m: expected {scene.num_steps * ratio} ground-truth steps (track rate, "
                        f"{config.track_dt_s} s) or {scene.num_steps} (prediction rate, {config.dt_s} s) for "
                        f"{scene.num_steps} predicted steps, got {scene.num_gt_steps}")


def _per_step(sizes: np.ndarray, num_steps: int) -> np.ndarray:
    """Sizes (N,) or (N, T) as (N, T)."""
    return np.broadcast_to(sizes[:, None], (sizes.shape[0], num_steps)) if sizes.ndim == 1 else sizes


def scene_bucket(scene: MotionScene) -> TrajectoryType | None:
    """The mAP bucket of a scene: the highest-priority trajectory type of its agents (None if none has one)."""
    types = []
    for agent in range(scene.num_agents):
        xy = _f32(np.concatenate([scene.current_xy_m[agent: agent + 1], scene.gt_xy_m[agent]]))  # (T + 1, 2)
        heading = _f32(np.concatenate([scene.current_heading_rad[agent: agent + 1], scene.gt_heading_rad[agent]]))
        speed = _f32(np.concatenate([scene.current_speed_mps[agent: agent + 1], scene.gt_speed_mps[agent]]))
        valid = np.concatenate([scene.current_valid[agent: agent + 1], scene.gt_valid[agent]])  # (T + 1,)
        types.append(classify_trajectory(xy, heading, speed, valid))
    joint = joint_trajectory_type(types)
    return None if joint is None else map_bucket(joint)


def _overlap_targets(scene: MotionScene, rows: np.ndarray) -> GroundTruthBoxes:
    """Every object's ground-truth box at the predicted steps (rows (TP,)): the other objects, then the agents."""
    return GroundTruthBoxes(
        xy_m=_f32(np.concatenate([scene.others_xy_m[:, rows], scene.gt_xy_m[:, rows]])),
        heading_rad=_f32(np.concatenate([scene.others_heading_rad[:, rows], scene.gt_heading_rad[:, rows]])),
        length_m=_f32(np.concatenate([_per_step(scene.others_length_m, scene.num_gt_steps)[:, rows],
                                      _per_step(scene.length_m, scene.num_gt_steps)[:, rows]])),
        width_m=_f32(np.concatenate([_per_step(scene.others_width_m, scene.num_gt_steps)[:, rows],
                                     _per_step(scene.width_m, scene.num_gt_steps)[:, rows]])),
        present=np.concatenate([scene.others_valid[:, rows] & scene.others_current_valid[:, None],
                                scene.gt_valid[:, rows] & scene.current_valid[:, None]]),
        agent_row=np.concatenate([np.full(scene.others_valid.shape[0], -1), np.arange(scene.num_agents)]))


def evaluate_scene(scene: MotionScene, config: MotionMetricsConfig) -> SceneResult:
    """All per-scene numbers at every horizon of `config` (definitions: the module docstring).

    Raises:
        ScenarioError: if the scene has fewer predicted steps than the longest horizon needs, or
            ground truth of neither rate.
    """
    steps = config.horizon_steps
    if max(steps) >= scene.num_steps:
        raise ScenarioError(f"pred_xy_m: horizon {config.horizons_s[int(np.argmax(steps))]} s needs "
                            f"{max(steps) + 1} predicted steps at dt_s={config.dt_s}, got TP={scene.num_steps}")
    rows = ground_truth_rows(scene, config)  # (TP,)
    k = min(scene.num_samples, config.max_predictions)
    pred = scene.pred_xy_m[:k]  # (k, M, TP, 2)
    gt_xy, gt_valid = scene.gt_xy_m[:, rows], scene.gt_valid[:, rows]  # (M, TP, 2), (M, TP)
    gt_heading = scene.gt_heading_rad[:, rows]  # (M, TP)
    scale = speed_scale(scene.current_speed_mps, config.speed_scale_lower_mps, config.speed_scale_upper_mps,
                        config.min_speed_scale)  # (M,)

    best = best_sample_index(scene.scores, config.max_predictions)
    tested = gt_valid if config.overlap_valid_steps_only else np.ones_like(gt_valid)
    overlapping = overlap_steps(
        _f32(scene.pred_xy_m[best]), _f32(_per_step(scene.length_m, scene.num_gt_steps)[:, rows]),
        _f32(_per_step(scene.width_m, scene.num_gt_steps)[:, rows]), tested, _overlap_targets(scene, rows))  # (TP,)

    results = []
    for index, (horizon_s, step) in enumerate(zip(config.horizons_s, steps)):
        results.append(HorizonResult(
            horizon_s=horizon_s,
            min_ade_m=min_ade_m(pred, gt_xy, gt_valid, step),
            min_fde_m=min_fde_m(pred, gt_xy, gt_valid, step),
            hits=joint_hits(pred, gt_xy, gt_heading, gt_valid, step, config.lateral_miss_threshold_m[index],
                            config.longitudinal_miss_threshold_m[index], scale),
            overlap=bool(overlapping[: step + 1].any())))
    return SceneResult(bucket=scene_bucket(scene), scores=scene.scores[:k].copy(), horizons=tuple(results))


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


class MotionMetricsAccumulator:
    """Feeds scenes one at a time and summarises them; the config is frozen, the state is the result list.

    >>> acc = MotionMetricsAccumulator(MotionMetricsConfig.womd_10hz())
    >>> acc.add(scene)                       # doctest: +SKIP
    >>> acc.summary()[8.0]["mAP"]            # doctest: +SKIP

    `summary()` maps each horizon (seconds) to a dict with keys
        "minADE" (m), "minFDE" (m): means over scenes where defined;
        "MR": fraction of scenes (with valid ground truth at the horizon step) where no sample hits;
        "OR": fraction of all scenes whose tested sample overlaps something;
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
                "OR": _mean([float(h.overlap) for h in rows]),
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
        kept = [r for r in self._results if r.horizons[index].hits is not None and r.bucket is not None]
        return mean_average_precision([r.bucket for r in kept], [r.scores for r in kept],
                                      [r.horizons[index].hits for r in kept])
