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
Layout, waymax style: the metric maths are pure functions on arrays, one module per metric:
`displacement` (`joint_ade_m`, `min_fde_m`, ...), `miss` (`speed_scale`, `joint_hits`), `overlap`
(`best_sample_index`, `overlap_headings_rad`, `overlap_steps`), `mean_ap` (`average_precision`,
`mean_average_precision`); `config` holds `MotionMetricsConfig`; `scene.MotionScene` bundles and
validates one scene's arrays; `evaluate.evaluate_scene` turns it into a `SceneResult`; and
`accumulator.MotionMetricsAccumulator` keeps those and summarises them (mAP needs the whole set).
Import everything from this package.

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

from m2i_sim.metrics.motion.accumulator import MotionMetricsAccumulator
from m2i_sim.metrics.motion.config import WOMD_MISS_THRESHOLDS_M, MotionMetricsConfig, horizon_step_index
from m2i_sim.metrics.motion.displacement import (
    displacement_errors_m,
    error_vectors_m,
    joint_ade_m,
    joint_fde_m,
    min_ade_m,
    min_fde_m,
)
from m2i_sim.metrics.motion.evaluate import (
    HorizonResult,
    SceneResult,
    evaluate_scene,
    ground_truth_rows,
    scene_bucket,
)
from m2i_sim.metrics.motion.mean_ap import average_precision, greedy_true_positives, mean_average_precision
from m2i_sim.metrics.motion.miss import joint_hits, lateral_longitudinal_errors_m, speed_scale
from m2i_sim.metrics.motion.overlap import (
    GroundTruthBoxes,
    best_sample_index,
    overlap_headings_rad,
    overlap_steps,
    signed_boxes_overlap,
)
from m2i_sim.metrics.motion.scene import MotionScene, marginal_scene
from m2i_sim.scenario.geometry import Boxes, boxes_overlap

__all__ = [
    "WOMD_MISS_THRESHOLDS_M",
    "Boxes",
    "GroundTruthBoxes",
    "HorizonResult",
    "MotionMetricsAccumulator",
    "MotionMetricsConfig",
    "MotionScene",
    "SceneResult",
    "average_precision",
    "best_sample_index",
    "boxes_overlap",
    "displacement_errors_m",
    "error_vectors_m",
    "evaluate_scene",
    "greedy_true_positives",
    "ground_truth_rows",
    "horizon_step_index",
    "joint_ade_m",
    "joint_fde_m",
    "joint_hits",
    "lateral_longitudinal_errors_m",
    "marginal_scene",
    "mean_average_precision",
    "min_ade_m",
    "min_fde_m",
    "overlap_headings_rad",
    "overlap_steps",
    "scene_bucket",
    "signed_boxes_overlap",
    "speed_scale",
]
