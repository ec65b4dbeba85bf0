"""Issue 14's option: the relation model also reads the pair's hand-made geometry (`pair_geometry`).

Samples carry `pair_features(scene, agent, other)` of their ordered pair only when the feature config
asks for them (dataset and live windows alike); the batch field is zeros otherwise; the model with the
option trains; the shipped relation checkpoint (saved before the option existed) loads as it was and
ignores the field; the feature cache stores the vector when the option is on and nothing when off.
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
from m2i_sim.features.batch import NUM_PAIR_FEATURES
from m2i_sim.features.pair_geometry import FEATURE_NAMES, pair_features
from m2i_sim.features.training import conditional_samples, marginal_samples, relation_samples
from m2i_sim.models import ModelKind, RelationPredictor, load_checkpoint
from m2i_sim.models.predictors import standardise_pair_features, to_tensors
from m2i_sim.predict import DEFAULT_CHECKPOINT_DIR
from m2i_sim.scenario.dataset import generate_dataset
from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes, generate_episode
from m2i_sim.training.config import TrainConfig, feature_config_from_dict, feature_config_to_dict
from m2i_sim.training.feature_cache import cached_split_samples
from m2i_sim.training.samples import load_split_samples
from m2i_sim.training.train import model_config_for, new_model


OFF = FeatureConfig.cpu()
ON = dataclasses.replace(OFF, relation_pair_features=True)


@pytest.fixture(scope="module")
def scenes():
    return [s for s in (generate_episode(seed) for seed in range(3)) if s.relation is not None]


def test_relation_samples_carry_the_features_of_their_ordered_pair(scenes):
    assert NUM_PAIR_FEATURES == len(FEATURE_NAMES) == 29
    for scene in scenes:
        first, second = (int(i) for i in scene.interacting)
        forward, backward = relation_samples(scene, ON, both_orders=True)
        for sample, (a, b) in ((forward, (first, second)), (backward, (second, first))):
            assert (sample.agent, sample.other) == (a, b)
            assert sample.pair_features.dtype == np.float32 and sample.pair_features.shape == (NUM_PAIR_FEATURES,)
            np.testing.assert_array_equal(sample.pair_features, pair_features(scene, a, b).astype(np.float32))
        # the order matters: the first agent's speed is feature 0 of its own sample, feature 3 of the other's
        assert forward.pair_features[0] == backward.pair_features[3]
        batch = collate([forward, backward], ON)
        assert batch.pair_features.shape == (2, NUM_PAIR_FEATURES)
        np.testing.assert_array_equal(batch.pair_features, np.stack([forward.pair_features, backward.pair_features]))
    assert any(np.abs(s.pair_features).sum() > 0 for scene in scenes for s in relation_samples(scene, ON))


def test_off_by_default_no_features_and_a_zero_field(scenes):
    assert OFF.relation_pair_features is False
    scene = scenes[0]
    samples = relation_samples(scene, OFF, both_orders=True) + marginal_samples(scene, OFF)
    assert all(s.pair_features is None for s in samples)
    batch = collate(samples, OFF)
    assert batch.pair_features.shape == (len(samples), NUM_PAIR_FEATURES) and not batch.pair_features.any()
    # a sample that has them, collated for a config without them, gives zeros too ("zeros when off")
    assert not collate(relation_samples(scene, ON), OFF).pair_features.any()
    # other samples of the option's config: without an other agent there is no pair
    lone = prepare_sample(scene, int(scene.interacting[0]), ON).sample(ON)
    assert lone.pair_features is None
    with pytest.raises(SpecError, match="relation_pair_features"):
        FeatureConfig(relation_pair_features=1)


def test_live_window_gives_the_dataset_vector_and_the_base_is_shared(scenes):
    cond = FeatureConfig.cpu(conditional=True)
    for scene in scenes[:3]:
        first, second = (int(i) for i in scene.interacting)
        dataset = relation_samples(scene, ON)[0]
        base = prepare_sample(window_from_scenario(scene), first, ON, other=second)  # the closed loop's call
        live = base.sample(ON)
        np.testing.assert_allclose(live.pair_features, dataset.pair_features, rtol=1e-6, atol=1e-6)
        # the relation and the conditional model share one base; only the relation sample has the features
        assert base.fits(ON) and base.fits(cond) and base.fits(OFF)
        assert base.sample(cond).pair_features is None
        np.testing.assert_array_equal(base.sample(cond).vectors, live.vectors)
    conditional = [s for scene in scenes for s in conditional_samples(scene, dataclasses.replace(ON, conditional=True))]
    assert conditional and all(s.pair_features is not None for s in conditional)  # the config asks, it has a pair


def test_standardisation_is_a_fixed_signed_log():
    x = torch.tensor([[-200.0, -1.0, 0.0, 1.0, 20.0]])
    np.testing.assert_allclose(standardise_pair_features(x).numpy(),
                               [[-np.log(201.0), -np.log(2.0), 0.0, np.log(2.0), np.log(21.0)]], rtol=1e-6)


def test_the_model_with_the_option_trains_and_reads_the_features(scenes):
    model_config = model_config_for(ON)
    assert model_config.relation_pair_features
    model = new_model("relation", model_config, seed=0)
    samples = [s for scene in scenes for s in relation_samples(scene, ON, both_orders=True)]
    batch = collate(samples, ON)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(10):
        loss, _ = model.loss(batch)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]
    # the output depends on the pair features
    shifted = dataclasses.replace(batch, pair_features=batch.pair_features + 5.0)
    assert not torch.allclose(model.predict(batch), model.predict(shifted))


def test_the_shipped_relation_checkpoint_loads_unchanged_and_ignores_the_field(scenes):
    model, meta = load_checkpoint(DEFAULT_CHECKPOINT_DIR / "relation.pt", expected_kind=ModelKind.RELATION)
    assert isinstance(model, RelationPredictor) and not meta["config"].relation_pair_features
    assert not hasattr(model, "pair_embedding") and model.head[0].in_features == 2 * meta["config"].hidden
    features = feature_config_from_dict(meta["extra"]["feature_config"])  # saved before the field existed
    assert "relation_pair_features" not in meta["extra"]["feature_config"] and not features.relation_pair_features
    samples = [s for scene in scenes for s in relation_samples(scene, features, both_orders=True)]
    batch = collate(samples, features)
    # the forward the model had before the option: the head on (context, polyline 1)
    with torch.inference_mode():
        t = to_tensors(batch)
        context, polylines, _ = model.encoder(t)
        before = model.head(torch.cat([context, polylines[:, 1]], dim=-1)).log_softmax(dim=1)
        now = model(t).log_softmax(dim=1)
    torch.testing.assert_close(now, before, rtol=0, atol=0)
    noisy = dataclasses.replace(batch, pair_features=np.random.default_rng(0).normal(
        size=batch.pair_features.shape).astype(np.float32))
    torch.testing.assert_close(model.predict(noisy), model.predict(batch), rtol=0, atol=0)
    # a default run still writes the feature dict it wrote before the option
    assert feature_config_to_dict(features) == meta["extra"]["feature_config"]
    assert feature_config_to_dict(ON)["relation_pair_features"] is True
    assert feature_config_from_dict(feature_config_to_dict(ON)) == ON


def test_cli_option_and_train_config():
    args = build_parser().parse_args(["train", "relation", "--data", "d", "--out", "o", "--relation-pair-features"])
    assert _train_config(args).relation_pair_features
    plain = build_parser().parse_args(["train", "relation", "--data", "d", "--out", "o"])
    assert not _train_config(plain).relation_pair_features
    saved = TrainConfig.cpu().to_dict()
    del saved["relation_pair_features"]  # a run saved before the field existed
    assert TrainConfig.from_dict(saved) == TrainConfig.cpu()


def test_the_feature_cache_stores_the_vector_when_on(tmp_path: Path):
    maker = SyntheticEpisodes()
    data_dir = tmp_path / "data"
    generate_dataset(data_dir, 6, 3, maker, config=maker.config(), generator_version=GENERATOR_VERSION,
                     progress=False)
    for config in (ON, OFF):
        built = load_split_samples(data_dir, "train", "relation", config, progress=False, relation_both_orders=True)
        cached = cached_split_samples(data_dir, "train", "relation", config, tmp_path / f"cache-{config.relation_pair_features}",
                                      progress=False, relation_both_orders=True)
        assert len(built) == len(cached) > 0
        for a, b in zip(built, cached, strict=True):
            if config.relation_pair_features:
                assert a.pair_features.tobytes() == b.pair_features.tobytes()
            else:
                assert a.pair_features is None and b.pair_features is None
        assert cached.arrays["pair_features"].shape == (len(cached), NUM_PAIR_FEATURES if config.relation_pair_features
                                                        else 0)


def test_a_model_and_features_that_disagree_on_the_option_are_refused():
    from m2i_sim.features.vectors import NUM_CHANNELS
    from m2i_sim.models.config import ModelConfig
    from m2i_sim.predict.checkpoints import check_model_features

    features = FeatureConfig(relation_pair_features=True)
    model = ModelConfig(vector_channels=NUM_CHANNELS, raster_channels=features.raster_channels,
                        raster_size_px=features.raster_size_px)
    with pytest.raises(SpecError, match="relation_pair_features=False but its features give True"):
        check_model_features(model, features, "config", conditional=False)
    check_model_features(dataclasses.replace(model, relation_pair_features=True), features, "config", conditional=False)
