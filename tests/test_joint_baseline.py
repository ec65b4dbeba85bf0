"""Baseline Joint: pair features, shapes, normalised log-probs, overfitting, checkpoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from m2i_sim.errors import SpecError
from m2i_sim.features import FeatureConfig
from m2i_sim.features.pair import PairBatch, collate_pairs, joint_samples, relative_pose
from m2i_sim.models import ModelKind, load_checkpoint, save_checkpoint
from m2i_sim.models.joint_baseline import DEFAULT_TOP_K, JointBaselinePredictor
from m2i_sim.scenario.synthetic.generator import generate_episode
from m2i_sim.training import model_config_for, new_model

FEATURES = FeatureConfig.cpu()
CONFIG = model_config_for(FEATURES, "cpu")


@pytest.fixture(scope="module")
def pairs():
    return [sample for seed in range(3) for sample in joint_samples(generate_episode(seed), FEATURES)]


def test_joint_samples_follow_interacting_order(pairs):
    scene = generate_episode(0)
    (pair,) = joint_samples(scene, FEATURES)
    assert (pair.first.agent, pair.second.agent) == tuple(int(i) for i in scene.interacting)
    with pytest.raises(SpecError, match="conditional"):
        joint_samples(scene, FEATURES.with_conditioning())


def test_relative_pose_maps_second_frame_into_first(pairs):
    pair = pairs[0]
    pose = relative_pose(pair.first, pair.second)
    point_in_second = np.array([[7.0, -2.0]])
    scene_point = pair.second.frame.points_to_scene(point_in_second)
    expected = pair.first.frame.points_to_local(scene_point)[0]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    mapped = np.array([[c, -s], [s, c]]) @ point_in_second[0] + pose[:2]
    np.testing.assert_allclose(mapped, expected, atol=1e-3)


def test_predict_shapes_and_normalised_log_probs(pairs):
    model = new_model("joint", CONFIG, seed=0).eval()
    assert model.top_k == DEFAULT_TOP_K
    batch = collate_pairs(pairs, FEATURES)
    trajectories, log_probs = model.predict(batch)
    B, K = len(pairs), CONFIG.num_modes
    assert trajectories.shape == (B, K, 2, CONFIG.future_steps, 2)
    assert log_probs.shape == (B, K)
    assert torch.isfinite(trajectories).all()
    torch.testing.assert_close(log_probs.logsumexp(dim=1), torch.zeros(B), atol=1e-5, rtol=0)
    assert (log_probs[:, :-1] >= log_probs[:, 1:]).all()  # best pair first


def test_agent_without_goal_candidates_gets_a_fallback(pairs):
    batch = collate_pairs(pairs, FEATURES)
    empty = dataclasses.replace(batch.second, goal_mask=np.zeros_like(batch.second.goal_mask),
                                goal_target=np.full_like(batch.second.goal_target, -1))
    model = new_model("joint", CONFIG, seed=0).eval()
    trajectories, log_probs = model.predict(PairBatch(batch.first, empty, batch.second_pose_in_first))
    assert torch.isfinite(trajectories).all()
    torch.testing.assert_close(log_probs.logsumexp(dim=1), torch.zeros(len(pairs)), atol=1e-5, rtol=0)
    loss, _ = model.loss(PairBatch(batch.first, empty, batch.second_pose_in_first))
    assert torch.isfinite(loss)


def test_true_goal_pair_is_forced_into_the_top_k(pairs):
    model = new_model("joint", CONFIG, seed=0)
    model.top_k = 2  # tiny: the untrained scorer almost surely misses the true goals
    loss, metrics = model.loss(collate_pairs(pairs, FEATURES))
    assert torch.isfinite(loss) and 0 < metrics["pair_nll"] < np.inf  # the true pair is a candidate


def test_loss_decreases_when_overfitting_a_tiny_batch(pairs):
    model = new_model("joint", CONFIG, seed=1)
    batch = collate_pairs(pairs[:2], FEATURES)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss, metrics = model.loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(metrics["loss"])
    assert np.mean(losses[-3:]) < 0.75 * losses[0], losses


def test_checkpoint_round_trip(tmp_path, pairs):
    model = new_model("joint", CONFIG, seed=2).eval()
    path = save_checkpoint(tmp_path / "joint.pt", model, ModelKind.JOINT, CONFIG, {"joint_top_k": model.top_k})
    loaded, meta = load_checkpoint(path, expected_kind="joint", expected_config=CONFIG)
    assert isinstance(loaded, JointBaselinePredictor) and meta["kind"] is ModelKind.JOINT
    batch = collate_pairs(pairs, FEATURES)
    for a, b in zip(model.predict(batch), loaded.predict(batch)):
        torch.testing.assert_close(a, b)


def test_bad_input_names_the_problem(pairs):
    model = new_model("joint", CONFIG, seed=0)
    with pytest.raises(SpecError, match="PairBatch"):
        model.loss(collate_pairs(pairs, FEATURES).first)
    with pytest.raises(SpecError, match="top_k"):
        JointBaselinePredictor(CONFIG, top_k=0)
