"""One scene's numbers at every horizon of a config: `evaluate_scene` -> `SceneResult`."""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.motion.config import MotionMetricsConfig
from m2i_sim.metrics.motion.displacement import min_ade_m, min_fde_m
from m2i_sim.metrics.motion.float32 import f32
from m2i_sim.metrics.motion.miss import joint_hits, speed_scale
from m2i_sim.metrics.motion.overlap import GroundTruthBoxes, best_sample_index, overlap_steps
from m2i_sim.metrics.motion.scene import MotionScene
from m2i_sim.metrics.trajectory_type import TrajectoryType, classify_trajectory, joint_trajectory_type, map_bucket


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
        xy = f32(np.concatenate([scene.current_xy_m[agent: agent + 1], scene.gt_xy_m[agent]]))  # (T + 1, 2)
        heading = f32(np.concatenate([scene.current_heading_rad[agent: agent + 1], scene.gt_heading_rad[agent]]))
        speed = f32(np.concatenate([scene.current_speed_mps[agent: agent + 1], scene.gt_speed_mps[agent]]))
        valid = np.concatenate([scene.current_valid[agent: agent + 1], scene.gt_valid[agent]])  # (T + 1,)
        types.append(classify_trajectory(xy, heading, speed, valid))
    joint = joint_trajectory_type(types)
    return None if joint is None else map_bucket(joint)


def _overlap_targets(scene: MotionScene, rows: np.ndarray) -> GroundTruthBoxes:
    """Every object's ground-truth box at the predicted steps (rows (TP,)): the other objects, then the agents."""
    return GroundTruthBoxes(
        xy_m=f32(np.concatenate([scene.others_xy_m[:, rows], scene.gt_xy_m[:, rows]])),
        heading_rad=f32(np.concatenate([scene.others_heading_rad[:, rows], scene.gt_heading_rad[:, rows]])),
        length_m=f32(np.concatenate([_per_step(scene.others_length_m, scene.num_gt_steps)[:, rows],
                                      _per_step(scene.length_m, scene.num_gt_steps)[:, rows]])),
        width_m=f32(np.concatenate([_per_step(scene.others_width_m, scene.num_gt_steps)[:, rows],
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
        f32(scene.pred_xy_m[best]), f32(_per_step(scene.length_m, scene.num_gt_steps)[:, rows]),
        f32(_per_step(scene.width_m, scene.num_gt_steps)[:, rows]), tested, _overlap_targets(scene, rows))  # (TP,)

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
