"""The checkpoints shipped in the package load, agree with each other and predict better than constant velocity."""

from __future__ import annotations

import numpy as np
import pytest

from m2i_sim.metrics.motion import MotionMetricsAccumulator, MotionMetricsConfig
from m2i_sim.models import ModelKind, load_checkpoint
from m2i_sim.predict import M2IPredictor
from m2i_sim.predict.baselines import ConstantVelocityPredictor, JointBaselinePairPredictor
from m2i_sim.predict.checkpoints import DEFAULT_CHECKPOINT_DIR, JOINT_FILE
from m2i_sim.scenario.synthetic.generator import generate_episode
from m2i_sim.scenario.types import Scenario
from m2i_sim.studies.evaluation import HEADLINE_HORIZON_S, motion_scene

# Joint minFDE@8s of both agents on 8 fresh scenes (seeds 2,100,000-2,100,007, never trained on), measured:
# constant velocity 41.5 m; M2I 18.8 m (0.45x; with the conditional model of training seed 0 24.0 m, 0.58x, and
# 23.7 m, 0.57x, with the paper's selector), Baseline Joint 36.7 m (0.88x); with randomly initialised weights
# of the same configs M2I 130 m (3.1x, the paper's
# selector) and Baseline Joint 61.7 m (1.5x; 2.4-3.7x on 16 scenes).
M2I_MAX_SHARE_OF_CV = 0.8
JOINT_BASELINE_MAX_SHARE_OF_CV = 1.0


@pytest.fixture(scope="module")
def fresh_scenes() -> list[Scenario]:
    return [generate_episode(seed) for seed in range(2_100_000, 2_100_008)]


def joint_min_fde_m(predictor, scenes: list[Scenario]) -> float:
    """Mean over scenes of the best joint sample's 8 s error (both agents of the interacting pair)."""
    metrics = MotionMetricsAccumulator(MotionMetricsConfig())
    for scene, joint in zip(scenes, predictor.predict_pairs([(scene, None) for scene in scenes])):
        metrics.add(motion_scene(scene, joint.agents, joint.trajectories, joint.log_probs))
    return metrics.summary()[HEADLINE_HORIZON_S]["minFDE"]


def test_shipped_checkpoints_are_small_and_load_as_their_kind():
    files = {kind: DEFAULT_CHECKPOINT_DIR / f"{kind.value}.pt" for kind in ModelKind}
    assert sum(path.stat().st_size for path in files.values()) <= 25 * 2**20
    for kind, path in files.items():
        _, meta = load_checkpoint(path, expected_kind=kind)
        assert "feature_config" in meta["extra"]


def test_shipped_m2i_predicts_a_normalised_joint_distribution():
    predictor = M2IPredictor.from_checkpoints()
    scene = generate_episode(4242)
    joint = predictor.predict_pair(scene)
    assert joint.trajectories.shape == (6, 2, 80, 2)
    np.testing.assert_allclose(np.exp(joint.log_probs).sum(), 1.0, atol=1e-5)
    # Predictions start near the agents' current positions (the scene frame, not an agent frame).
    now = scene.tracks.xy_m[joint.agents, scene.current_index]  # (2, 2)
    first_step = joint.trajectories[:, :, 0]  # (6, 2, 2)
    assert np.linalg.norm(first_step - now[None], axis=-1).max() < 5.0


def test_shipped_models_beat_constant_velocity_on_fresh_scenes(fresh_scenes):
    cv = joint_min_fde_m(ConstantVelocityPredictor(), fresh_scenes)
    m2i = joint_min_fde_m(M2IPredictor.from_checkpoints(), fresh_scenes)
    joint = joint_min_fde_m(JointBaselinePairPredictor.from_checkpoint(DEFAULT_CHECKPOINT_DIR / JOINT_FILE),
                            fresh_scenes)
    assert m2i <= M2I_MAX_SHARE_OF_CV * cv, (m2i, cv)
    assert joint <= JOINT_BASELINE_MAX_SHARE_OF_CV * cv, (joint, cv)
