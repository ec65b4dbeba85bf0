"""Issue 14: the relation model's auxiliary target, and reading each pair from both sides at inference.

`FeatureConfig.relation_other_future` makes a relation sample carry the other agent's ground-truth future in
the sample's frame (a training target, never an input); `ModelConfig.relation_future_weight` adds a head that
regresses both agents' positions at 1 .. 8 s from the relation head's hidden layer. The relation logits must
not depend on the target field; the feature cache keeps it; inference loads such a checkpoint without it.
`M2IPredictor.relation_log_probs(both_orders=True)` is the renormalised geometric mean of the two agents' views.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from m2i_sim.cli import _train_config, build_parser
from m2i_sim.errors import SpecError
from m2i_sim.features import FeatureConfig, collate, prepare_sample, window_from_scenario
from m2i_sim.features.training import marginal_samples, relation_samples
from m2i_sim.models.config import ModelConfig
from m2i_sim.models.predictors import FUTURE_TARGET_STEPS
from m2i_sim.policies import learned
from m2i_sim.predict import M2IPredictor
from m2i_sim.scenario.dataset import generate_dataset
from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes, generate_episode
from m2i_sim.scenario.types import RelationLabel
from m2i_sim.training.config import TrainConfig, feature_config_from_dict, feature_config_to_dict
from m2i_sim.training.feature_cache import cached_split_samples
from m2i_sim.training.samples import load_split_samples
from m2i_sim.training.train import model_config_for, new_model

OFF = FeatureConfig.cpu()
ON = dataclasses.replace(OFF, relation_other_future=True)


@pytest.fixture(scope="module")
def scenes():
    return [s for s in (generate_episode(seed) for seed in range(4)) if s.relation is not None]


def _future_xy(scene, agent):
    now = int(scene.current_index)
    steps = np.arange(now + 1, now + 81)
    return np.stack([scene.tracks.x_m[agent, steps], scene.tracks.y_m[agent, steps]], -1)  # (80, 2)


def test_relation_samples_carry_the_other_agents_future_in_their_own_frame(scenes):
    for scene in scenes:
        first, second = (int(i) for i in scene.interacting)
        forward, backward = relation_samples(scene, ON, both_orders=True)
        for sample, (a, b) in ((forward, (first, second)), (backward, (second, first))):
            assert (sample.agent, sample.other) == (a, b)
            assert sample.other_future_m.dtype == np.float32 and sample.other_future_m.shape == (80, 2)
            valid = sample.other_future_valid
            np.testing.assert_array_equal(valid, scene.tracks.valid[b, scene.current_index + 1:][:80])
            expected = sample.frame.points_to_local(_future_xy(scene, b))
            np.testing.assert_allclose(sample.other_future_m[valid], expected[valid], atol=1e-4)
            assert not sample.other_future_m[~valid].any()
        # the two orders swap the roles: each one's target is the other's own future, seen from the other side
        seen = forward.frame.points_to_local(backward.frame.points_to_scene(backward.future_m))  # (80, 2)
        both = forward.other_future_valid & backward.future_valid
        assert both.any()
        np.testing.assert_allclose(seen[both], forward.other_future_m[both], atol=1e-3)
        batch = collate([forward, backward], ON)
        np.testing.assert_array_equal(batch.other_future_m[0], forward.other_future_m)
        np.testing.assert_array_equal(batch.other_future_valid[1], backward.other_future_valid)


def test_off_by_default_and_never_built_for_inference(scenes):
    assert OFF.relation_other_future is False
    scene = scenes[0]
    samples = relation_samples(scene, OFF, both_orders=True) + marginal_samples(scene, OFF)
    assert all(s.other_future_m is None and s.other_future_valid is None for s in samples)
    batch = collate(samples, OFF)
    assert batch.other_future_m.shape == (len(samples), 80, 2) and not batch.other_future_m.any()
    assert not batch.other_future_valid.any()
    # a live window has no future: nothing valid to regress
    first, second = (int(i) for i in scene.interacting)
    live = prepare_sample(window_from_scenario(scene), first, ON, other=second).sample(ON)
    assert not live.other_future_valid.any()
    assert prepare_sample(scene, first, ON).sample(ON).other_future_m is None  # no other agent, no target
    with pytest.raises(SpecError, match="relation_other_future"):
        FeatureConfig(relation_other_future=1)
    with pytest.raises(SpecError, match="relation_future_weight"):
        dataclasses.replace(model_config_for(OFF), relation_future_weight=-1.0)
    # the option round-trips through a checkpoint's feature dict; a default run writes the dict it wrote before
    assert "relation_other_future" not in feature_config_to_dict(OFF)
    assert feature_config_from_dict(feature_config_to_dict(ON)) == ON


def test_the_auxiliary_head_trains_and_the_logits_ignore_the_target(scenes):
    config = model_config_for(ON, relation_future_weight=0.5)
    model = new_model("relation", config, seed=0)
    assert model.future_head.out_features == 2 * len(FUTURE_TARGET_STEPS) * 2
    plain = new_model("relation", model_config_for(OFF), seed=0)
    assert not hasattr(plain, "future_head")
    # the extra head is built last: every other weight starts as the model without it
    for name, tensor in plain.state_dict().items():
        torch.testing.assert_close(model.state_dict()[name], tensor, rtol=0, atol=0)
    batch = collate([s for scene in scenes for s in relation_samples(scene, ON, both_orders=True)], ON)
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    futures = []
    for _ in range(25):
        loss, stats = model.loss(batch)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        futures.append(stats["future_loss"])
        assert stats["loss"] == pytest.approx(float(loss.detach()))
    assert futures[-1] < 0.6 * futures[0]
    noisy = dataclasses.replace(batch, other_future_m=batch.other_future_m + 30.0)
    torch.testing.assert_close(model.predict(noisy), model.predict(batch), rtol=0, atol=0)
    assert model.loss(noisy)[1]["future_loss"] != pytest.approx(model.loss(batch)[1]["future_loss"])


def test_the_feature_cache_keeps_the_target_when_on(tmp_path: Path):
    maker = SyntheticEpisodes()
    data_dir = tmp_path / "data"
    generate_dataset(data_dir, 6, 3, maker, config=maker.config(), generator_version=GENERATOR_VERSION,
                     progress=False)
    for config in (ON, OFF):
        built = load_split_samples(data_dir, "train", "relation", config, progress=False, relation_both_orders=True)
        cached = cached_split_samples(data_dir, "train", "relation", config,
                                      tmp_path / f"cache-{config.relation_other_future}", progress=False,
                                      relation_both_orders=True)
        assert len(built) == len(cached) > 0
        for a, b in zip(built, cached, strict=True):
            if config.relation_other_future:
                assert a.other_future_m.tobytes() == b.other_future_m.tobytes()
                assert a.other_future_valid.tobytes() == b.other_future_valid.tobytes()
            else:
                assert b.other_future_m is None and b.other_future_valid is None
        rows = 80 if config.relation_other_future else 0
        assert cached.arrays["other_future_m"].shape == (len(cached), rows, 2)


def test_cli_option_and_train_config():
    args = build_parser().parse_args(["train", "relation", "--data", "d", "--out", "o",
                                      "--relation-future-weight", "0.5"])
    assert _train_config(args).relation_future_weight == 0.5
    assert _train_config(build_parser().parse_args(["train", "relation", "--data", "d", "--out", "o"])
                         ).relation_future_weight == 0.0
    saved = TrainConfig.cpu().to_dict()
    del saved["relation_future_weight"]  # a run saved before the field existed
    assert TrainConfig.from_dict(saved) == TrainConfig.cpu()
    with pytest.raises(SpecError, match="relation_future_weight"):
        TrainConfig.cpu(relation_future_weight=True)


def test_a_trained_checkpoint_loads_for_inference_without_the_target(tmp_path: Path):
    from m2i_sim.models import ModelKind, save_checkpoint
    from m2i_sim.predict.checkpoints import load_model_and_features

    model = new_model("relation", model_config_for(ON, relation_future_weight=0.5), seed=0)
    path = tmp_path / "relation.pt"
    save_checkpoint(path, model, ModelKind.RELATION, model.config, extra={"feature_config": feature_config_to_dict(ON)})
    loaded, features, _ = load_model_and_features(path, ModelKind.RELATION)
    assert features == OFF and loaded.config.relation_future_weight == 0.5


def test_both_orders_is_the_renormalised_geometric_mean_of_the_two_views(scenes):
    m2i = M2IPredictor.from_checkpoints()
    items = [(s, tuple(int(i) for i in s.interacting)) for s in scenes]
    forward = m2i.relation_log_probs(items, both_orders=False)  # (B, 3)
    backward = m2i.relation_log_probs([(s, (b, a)) for s, (a, b) in items], both_orders=False)
    swap = [RelationLabel.SECOND_INFLUENCES, RelationLabel.FIRST_INFLUENCES, RelationLabel.NONE]
    mean = 0.5 * (forward + backward[:, swap])
    expected = mean - np.log(np.exp(mean).sum(axis=1, keepdims=True))
    both = m2i.relation_log_probs(items)
    np.testing.assert_allclose(both, expected, atol=1e-9)
    np.testing.assert_allclose(np.exp(both).sum(axis=1), 1.0, atol=1e-9)
    # the pair read from the other side gives the same relation, its labels swapped
    np.testing.assert_allclose(m2i.relation_log_probs([(s, (b, a)) for s, (a, b) in items])[:, swap], both,
                               atol=1e-9)
    assert learned.GATE_BOTH_ORDERS is False  # the closed-loop gate keeps its one forward per replan


def test_a_model_config_without_the_field_loads_as_before():
    saved = model_config_for(OFF).to_dict()
    del saved["relation_future_weight"]
    assert ModelConfig.from_dict(saved) == model_config_for(OFF)
