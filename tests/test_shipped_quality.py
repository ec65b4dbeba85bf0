"""The shipped models' open-loop quality on fresh scenes: a regression test with floors a random model cannot reach.

40 scenes generated here (seeds 2,000,000-2,000,039: never trained on, since training used seeds 0-63,999,
and not the README's held-out sets 1,000,000-1,003,999; no other test uses them), 28 of them with an
influencer. Measured on them (relation read from both sides, `M2IPredictor.relation_log_probs`' default):

| model                                  | relation accuracy | reactor minFDE@8s (conditional, true future) |
|----------------------------------------|-------------------|----------------------------------------------|
| shipped checkpoints                    | 0.875             | 2.59 m (training seed 1; 2.59 m seed 0)      |
| the models shipped before              | 0.700 (relation)  | 4.27 m (conditional, 16,000 scenes)          |
| random init, same configs (torch 0-5)  | 0.200-0.400       | 57.7-79.2 m                                  |
| best constant answer, const. velocity  | 0.400             | 23.8 m                                       |

The floors lie between, with margin both ways (5 of 40 scenes for the accuracy, above the relation model shipped
before as well; about 2x for minFDE, above the conditional model shipped before as well).
The metrics are the evaluation's (`studies.evaluation.motion_scene` into `MotionMetricsAccumulator`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from m2i_sim.features.training import ground_truth_future
from m2i_sim.metrics.motion import MotionMetricsAccumulator, MotionMetricsConfig
from m2i_sim.models import RelationPredictor, TrajectoryPredictor
from m2i_sim.predict import M2IPredictor
from m2i_sim.predict.m2i import ConditionalQuery
from m2i_sim.scenario.synthetic.generator import generate_episode
from m2i_sim.scenario.types import RelationLabel, Scenario
from m2i_sim.studies.evaluation import HEADLINE_HORIZON_S, motion_scene

SEEDS = range(2_000_000, 2_000_040)
MIN_RELATION_ACCURACY = 0.75
MAX_REACTOR_MIN_FDE_M = 5.0


@dataclasses.dataclass(frozen=True)
class OpenLoopQuality:
    relation_accuracy: float  # share of scenes whose relation label the relation model predicts
    reactor_min_fde_m: float  # mean over interactive scenes of the best of N reactor samples' 8 s error
    num_interactive: int


def open_loop_quality(predictor: M2IPredictor, scenes: list[Scenario]) -> OpenLoopQuality:
    """Relation accuracy of the interacting pairs, and the conditional model's reactor minFDE at 8 s given
    the true influencer future (the README's `relation.accuracy` and `reactor.conditional_gt.minFDE`)."""
    pairs = [(int(s.interacting[0]), int(s.interacting[1])) for s in scenes]
    predicted = predictor.relation_log_probs(list(zip(scenes, pairs))).argmax(axis=1)  # (B,)
    truth = np.array([int(s.relation.label_for(*pair)) for s, pair in zip(scenes, pairs)])
    interactive = [s for s in scenes if not s.relation.is_none]
    queries = [ConditionalQuery(s, s.relation.reactor, s.relation.influencer,
                                *ground_truth_future(s, s.relation.influencer)) for s in interactive]
    metrics = MotionMetricsAccumulator(MotionMetricsConfig())
    for scene, prediction in zip(interactive, predictor.conditionals(queries)):
        metrics.add(motion_scene(scene, [prediction.agent], prediction.trajectories[:, None], prediction.log_probs))
    return OpenLoopQuality(float(np.mean(predicted == truth)), metrics.summary()[HEADLINE_HORIZON_S]["minFDE"],
                           len(interactive))


def randomly_initialised(shipped: M2IPredictor, seed: int) -> M2IPredictor:
    """The shipped models' configs and features with fresh random weights."""
    torch.manual_seed(seed)
    return M2IPredictor(RelationPredictor(shipped.relation_model.config),
                        TrajectoryPredictor(shipped.marginal_model.config),
                        TrajectoryPredictor(shipped.conditional_model.config),
                        shipped.relation_features, shipped.marginal_features, shipped.conditional_features)


@pytest.fixture(scope="module")
def scenes() -> list[Scenario]:
    return [generate_episode(seed) for seed in SEEDS]


@pytest.fixture(scope="module")
def shipped() -> M2IPredictor:
    return M2IPredictor.from_checkpoints()


def test_the_scenes_are_a_fair_mix(scenes):
    labels = np.bincount([int(s.relation_label) for s in scenes], minlength=len(RelationLabel))
    assert labels.min() >= 8  # every label well represented (16, 12, 12 when measured)
    assert labels.max() / len(scenes) < MIN_RELATION_ACCURACY  # no constant answer reaches the floor


def test_shipped_models_are_above_the_floors(scenes, shipped):
    quality = open_loop_quality(shipped, scenes)
    assert quality.num_interactive >= 20
    assert quality.relation_accuracy >= MIN_RELATION_ACCURACY, quality
    assert quality.reactor_min_fde_m <= MAX_REACTOR_MIN_FDE_M, quality


@pytest.mark.parametrize("seed", [0, 1])
def test_random_weights_of_the_same_configs_are_below_the_floors(scenes, shipped, seed):
    """The floors mean something: fresh weights miss both (so do loading or feature bugs that scramble inputs)."""
    quality = open_loop_quality(randomly_initialised(shipped, seed), scenes)
    assert quality.relation_accuracy < MIN_RELATION_ACCURACY, quality
    assert quality.reactor_min_fde_m > MAX_REACTOR_MIN_FDE_M, quality
