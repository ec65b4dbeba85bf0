"""Baselines of the paper's Table 1, with the same `predict_pairs` interface as `M2IPredictor`.

- `ConstantVelocityPredictor`: each agent keeps the velocity of its last two valid history steps.
  One joint sample (K = 1, log-prob 0): replicating it K times would change nothing but add duplicate
  false positives to mAP. With a single valid history step it falls back to the recorded velocity
  (`vx_mps`, `vy_mps`) at that step.
- `MarginalBaselinePredictor` ("Baseline Marginal"): the marginal model for both agents, then the
  top K of the N x N product of marginals by log p(a) + log p(b) (the selector with independent rows).
- `JointBaselinePairPredictor` ("Baseline Joint", `m2i_sim.models.joint_baseline`): one model scores
  goal pairs of both agents directly; its K samples are mapped from each agent's frame to the scene.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from m2i_sim.errors import ScenarioError, SpecError
from m2i_sim.features import FeatureConfig, build_sample
from m2i_sim.features.pair import PairSample, collate_pairs
from m2i_sim.models import ModelKind, TrajectoryPredictor
from m2i_sim.models.joint_baseline import JointBaselinePredictor
from m2i_sim.predict.checkpoints import check_model_features, load_model_and_features
from m2i_sim.predict.m2i import (M2IPredictor, MarginalQuery, combine_independent, resolve_pair,
                                 run_marginal_queries)
from m2i_sim.predict.types import JointPrediction
from m2i_sim.scenario.types import NUM_FUTURE_STEPS, Relation, Scenario


def constant_velocity_xy_m(scene: Scenario, agent: int, num_steps: int = NUM_FUTURE_STEPS) -> np.ndarray:
    """(num_steps, 2) scene-frame positions at current+1 .. current+num_steps under constant velocity.

    The velocity is (p[t2] - p[t1]) / ((t2 - t1) dt) for the last two valid steps t1 < t2 <= current;
    the extrapolation starts from p[t2] (so a gap before "now" is bridged too).
    """
    t = scene.tracks
    now = int(scene.current_index)
    valid = np.flatnonzero(t.valid[agent, : now + 1])
    if valid.size == 0:
        raise ScenarioError(f"agent: agent {agent} has no valid history step up to {now}")
    last = int(valid[-1])
    position = np.array([t.x_m[agent, last], t.y_m[agent, last]], np.float64)
    if valid.size >= 2:
        prev = int(valid[-2])
        previous = np.array([t.x_m[agent, prev], t.y_m[agent, prev]], np.float64)
        velocity = (position - previous) / ((last - prev) * scene.dt_s)
    else:
        velocity = np.array([t.vx_mps[agent, last], t.vy_mps[agent, last]], np.float64)
    elapsed_s = (np.arange(now + 1, now + 1 + num_steps) - last) * scene.dt_s  # (T_f,)
    return position + elapsed_s[:, None] * velocity  # (T_f, 2)


class ConstantVelocityPredictor:
    """Constant velocity for both agents of the pair: one joint sample with log-prob 0."""

    name = "cv"

    def predict_pair(self, scene: Scenario, pair: Sequence[int] | None = None) -> JointPrediction:
        first, second = resolve_pair(scene, pair)
        trajectories = np.stack([constant_velocity_xy_m(scene, first), constant_velocity_xy_m(scene, second)])
        return JointPrediction(agents=np.array([first, second]), trajectories=trajectories[None],  # (1, 2, T_f, 2)
                               log_probs=np.zeros(1), relation=Relation.none())

    def predict_pairs(self, items: Sequence[tuple[Scenario, Sequence[int] | None]]) -> list[JointPrediction]:
        return [self.predict_pair(scene, pair) for scene, pair in items]


class MarginalBaselinePredictor:
    """Baseline Marginal: both agents from the marginal model, top K of the product of their samples."""

    name = "marginal"

    def __init__(self, marginal_model: TrajectoryPredictor, marginal_features: FeatureConfig, *,
                 num_joint_samples: int = 6, max_batch: int = 512) -> None:
        if not isinstance(marginal_model, TrajectoryPredictor):
            raise SpecError(f"marginal_model: expected a TrajectoryPredictor, got {type(marginal_model).__name__}")
        check_model_features(marginal_model.config, marginal_features, "marginal_features", conditional=False)
        self.marginal_model = marginal_model.eval()
        self.marginal_features = marginal_features
        self.num_joint_samples = num_joint_samples
        self.max_batch = max_batch

    @classmethod
    def from_m2i(cls, predictor: M2IPredictor) -> MarginalBaselinePredictor:
        """The baseline sharing the M2I predictor's marginal model."""
        return cls(predictor.marginal_model, predictor.marginal_features,
                   num_joint_samples=predictor.num_joint_samples, max_batch=predictor.max_batch)

    def predict_pair(self, scene: Scenario, pair: Sequence[int] | None = None) -> JointPrediction:
        return self.predict_pairs([(scene, pair)])[0]

    def predict_pairs(self, items: Sequence[tuple[Scenario, Sequence[int] | None]]) -> list[JointPrediction]:
        pairs = [resolve_pair(scene, pair) for scene, pair in items]
        queries = [q for (scene, _), (a, b) in zip(items, pairs)
                   for q in (MarginalQuery(scene, a, b), MarginalQuery(scene, b, a))]
        marginals = run_marginal_queries(self.marginal_model, self.marginal_features, queries, self.max_batch)
        return [combine_independent(pair, marginals[2 * i], marginals[2 * i + 1], self.num_joint_samples)
                for i, pair in enumerate(pairs)]


class JointBaselinePairPredictor:
    """Baseline Joint: the goal-pair model for both agents at once (one forward per `max_batch` pairs)."""

    name = "joint"

    def __init__(self, model: JointBaselinePredictor, features: FeatureConfig, *, max_batch: int = 256) -> None:
        if not isinstance(model, JointBaselinePredictor):
            raise SpecError(f"model: expected a JointBaselinePredictor, got {type(model).__name__}")
        check_model_features(model.config, features, "features", conditional=False)
        self.model = model.eval()
        self.features = features
        self.max_batch = max_batch

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, map_location: str = "cpu") -> JointBaselinePairPredictor:
        model, features, _ = load_model_and_features(Path(path), ModelKind.JOINT, map_location)
        return cls(model, features)

    def predict_pair(self, scene: Scenario, pair: Sequence[int] | None = None) -> JointPrediction:
        return self.predict_pairs([(scene, pair)])[0]

    @torch.no_grad()
    def predict_pairs(self, items: Sequence[tuple[Scenario, Sequence[int] | None]]) -> list[JointPrediction]:
        pairs = [resolve_pair(scene, pair) for scene, pair in items]
        samples = [PairSample(build_sample(scene, a, self.features, other=b),
                              build_sample(scene, b, self.features, other=a))
                   for (scene, _), (a, b) in zip(items, pairs)]
        out = []
        for start in range(0, len(samples), self.max_batch):
            chunk = samples[start:start + self.max_batch]
            batch = collate_pairs(chunk, self.features)
            trajectories, log_probs = self.model.predict(batch)  # (B, K, 2, T_f, 2) per-agent frames, (B, K)
            trajectories = trajectories.detach().cpu().numpy().astype(np.float64)
            log_probs = log_probs.detach().cpu().numpy().astype(np.float64)
            for sample, traj, lp, pair in zip(chunk, trajectories, log_probs, pairs[start:start + self.max_batch]):
                scene_traj = np.stack([sample.first.frame.points_to_scene(traj[:, 0]),
                                       sample.second.frame.points_to_scene(traj[:, 1])], axis=1)  # (K, 2, T_f, 2)
                out.append(JointPrediction(agents=np.asarray(pair, np.int64), trajectories=scene_traj, log_probs=lp,
                                           relation=Relation.none()))
        return out
