"""Training: samples, the loop (loss goes down, checkpoints, resume, determinism), DDP, CLI, train-all."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from m2i_sim.cli import _train_config, build_parser, main
from m2i_sim.errors import SpecError
from m2i_sim.features.builder import collate
from m2i_sim.models import load_checkpoint
from m2i_sim.scenario.dataset import generate_dataset, iter_dataset
from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes
from m2i_sim.scenario.types import RelationLabel
from m2i_sim.training import (TrainConfig, build_samples, collate_fn_for, feature_config_for,
                              feature_config_from_dict, feature_config_to_dict, fit, model_config_for,
                              new_model, train_kind)
from m2i_sim.training.train_all import (SHIPPED_GOAL_CONFLICT_WEIGHT, SHIPPED_RELATION_FUTURE_WEIGHT,
                                        ship_checkpoints, train_all)

EPISODES, SEED = 20, 0


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("training") / "data"
    maker = SyntheticEpisodes()
    generate_dataset(out, EPISODES, SEED, maker, config=maker.config(), generator_version=GENERATOR_VERSION,
                     progress=False)
    return out


@pytest.fixture(scope="module")
def marginal(dataset):
    features = feature_config_for("marginal")
    scenes = list(iter_dataset(dataset, "train"))
    return features, build_samples(scenes[:6], "marginal", features, progress=False)


def tiny(**overrides) -> TrainConfig:
    values = dict(epochs=1, batch_size=4, num_workers=1, lr_decay_every_epochs=1)
    values.update(overrides)
    return TrainConfig.cpu(**values)


def run(kind, features, samples, config, out, **kwargs):
    model = new_model(kind, model_config_for(features), config.seed)
    meta = {"feature_config": feature_config_to_dict(features)}
    result = fit(model, kind, samples, samples[:2], collate_fn_for(kind, features), config, out, progress=False,
                 extra_meta=meta, **kwargs)
    return model, result


def test_presets():
    assert TrainConfig.paper().epochs == 30 and TrainConfig.paper().lr_decay_every_epochs == 5
    cpu = TrainConfig.cpu()
    assert (cpu.batch_size, cpu.lr, cpu.lr_decay_factor) == (64, 1e-3, 0.3)
    with pytest.raises(SpecError, match="TrainConfig.epochs"):
        TrainConfig.cpu(epochs=0)
    with pytest.raises(SpecError, match="preset"):
        TrainConfig.preset("gpu")


def test_feature_config_round_trip_names_bad_fields():
    features = feature_config_for("conditional", "paper")
    assert feature_config_from_dict(feature_config_to_dict(features)) == features
    data = feature_config_to_dict(features)
    with pytest.raises(SpecError, match="FeatureConfig.bogus"):
        feature_config_from_dict({**data, "bogus": 1})
    with pytest.raises(SpecError, match="FeatureConfig.max_goals"):
        feature_config_from_dict({k: v for k, v in data.items() if k != "max_goals"})
    with pytest.raises(SpecError, match="FeatureConfig.conditional"):
        feature_config_from_dict({**data, "conditional": 1})
    with pytest.raises(SpecError, match="FeatureConfig.radius_m"):
        feature_config_from_dict({**data, "radius_m": -1.0})


def test_feature_configs_saved_before_the_goal_thinning_read_as_they_were_built():
    """A feature dict without `goal_min_reach_m` (every checkpoint saved before it) reads back with the thinning
    off, the features it was trained on; a new config writes the field, and the shipped checkpoints record it."""
    from m2i_sim.predict.checkpoints import DEFAULT_CHECKPOINT_DIR, load_model_and_features
    from m2i_sim.features.config import FeatureConfig
    from m2i_sim.models import ModelKind

    data = feature_config_to_dict(FeatureConfig())
    assert data["goal_min_reach_m"] == 150.0
    old = {k: v for k, v in data.items() if k != "goal_min_reach_m"}
    assert feature_config_from_dict(old).goal_min_reach_m == 0.0
    assert "goal_min_reach_m" not in feature_config_to_dict(feature_config_from_dict(old))
    with pytest.raises(SpecError, match="FeatureConfig.goal_min_reach_m"):
        feature_config_from_dict({**data, "goal_min_reach_m": -1.0})
    for kind in (ModelKind.MARGINAL, ModelKind.CONDITIONAL, ModelKind.REACTOR):
        conditional = kind is not ModelKind.MARGINAL
        _, features, _ = load_model_and_features(DEFAULT_CHECKPOINT_DIR / f"{kind.value}.pt", kind,
                                                 conditional=conditional)
        assert features.goal_min_reach_m == 150.0, kind


def test_samples_do_not_depend_on_the_number_of_workers(dataset):
    features = feature_config_for("conditional")
    scenes = list(iter_dataset(dataset, "train"))[:20]
    one = build_samples(scenes, "conditional", features, workers=1, progress=False)
    two = build_samples(scenes, "conditional", features, workers=2, progress=False)
    assert one and [(s.scenario_id, s.agent) for s in one] == [(s.scenario_id, s.agent) for s in two]
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a.raster, b.raster)
        np.testing.assert_array_equal(a.vectors, b.vectors)
    assert len(build_samples(scenes, "conditional", features, max_samples=3, progress=False)) == 3
    with pytest.raises(SpecError, match="conditional"):
        build_samples(scenes, "marginal", features, progress=False)


def test_relation_samples_in_both_orders(dataset):
    features = feature_config_for("relation")
    scenes = [s for s in iter_dataset(dataset, "train") if s.relation is not None][:6]
    one = build_samples(scenes, "relation", features, progress=False)
    both = build_samples(scenes, "relation", features, workers=2, progress=False, relation_both_orders=True)
    assert len(both) == 2 * len(one) == 2 * len(scenes)
    swapped = {RelationLabel.FIRST_INFLUENCES: RelationLabel.SECOND_INFLUENCES,
               RelationLabel.SECOND_INFLUENCES: RelationLabel.FIRST_INFLUENCES, RelationLabel.NONE: RelationLabel.NONE}
    for single, forward, backward in zip(one, both[0::2], both[1::2]):
        np.testing.assert_array_equal(single.vectors, forward.vectors)
        assert (backward.agent, backward.other) == (forward.other, forward.agent)
        assert backward.relation_label == swapped[RelationLabel(forward.relation_label)]
    with pytest.raises(SpecError, match="relation_both_orders: only for the relation kind"):
        build_samples(scenes, "marginal", features, progress=False, relation_both_orders=True)
    args = build_parser().parse_args(["train", "relation", "--data", "d", "--out", "o", "--relation-both-orders"])
    assert _train_config(args).relation_both_orders and not TrainConfig.preset("cpu").relation_both_orders


@pytest.mark.parametrize("kind", ["relation", "marginal"])
def test_training_reduces_the_training_loss(tmp_path, dataset, kind):
    features = feature_config_for(kind)
    samples = build_samples(list(iter_dataset(dataset, "train"))[:4], kind, features, progress=False)[:4]
    config = tiny(epochs=20, batch_size=2, lr=3e-3, lr_decay_every_epochs=20)
    _, result = run(kind, features, samples, config, tmp_path)
    losses = [h["train"]["loss"] for h in result.history]
    assert np.mean(losses[-3:]) < 0.85 * losses[0], losses


def test_checkpoint_is_loadable_with_its_feature_config(tmp_path, marginal):
    features, samples = marginal
    model, result = run("marginal", features, samples, tiny(epochs=1), tmp_path)
    loaded, meta = load_checkpoint(result.checkpoint, expected_kind="marginal")
    extra = meta["extra"]
    assert feature_config_from_dict(extra["feature_config"]) == features
    assert extra["epoch"] == 1 and set(extra["val"]) >= {"loss", "min_ade_m", "min_fde_m"}
    assert TrainConfig.from_dict(extra["train_config"]) == tiny(epochs=1)
    batch = collate(samples[:3], features)
    torch.testing.assert_close(loaded.predict(batch)[0], model.eval().predict(batch)[0])


def test_checkpoint_keeps_the_best_validation_epoch(tmp_path, marginal):
    features, samples = marginal
    _, result = run("marginal", features, samples, tiny(epochs=3), tmp_path)
    extra = load_checkpoint(result.checkpoint, expected_kind="marginal")[1]["extra"]
    history = json.loads((tmp_path / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2, 3] and history[1]["lr"] == pytest.approx(3e-4)
    fde = [h["val"]["min_fde_m"] for h in history]
    best = len(fde) - int(np.argmin(fde[::-1]))  # the last of equally good epochs
    assert extra["epoch"] == best and extra["val"]["min_fde_m"] == min(fde)


def test_resume_equals_an_uninterrupted_run(tmp_path, marginal):
    features, samples = marginal
    straight, _ = run("marginal", features, samples, tiny(epochs=3), tmp_path / "a")
    run("marginal", features, samples, tiny(epochs=2), tmp_path / "b")
    resumed, result = run("marginal", features, samples, tiny(epochs=3), tmp_path / "b", resume=True)
    assert result.resumed_from_epoch == 2 and len(result.history) == 3
    for (name, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    with pytest.raises(SpecError, match="--resume"):
        run("marginal", features, samples, tiny(epochs=3), tmp_path / "b")
    with pytest.raises(SpecError, match="TrainConfig.lr"):
        run("marginal", features, samples, tiny(epochs=4, lr=1e-2), tmp_path / "b", resume=True)


def test_same_seed_same_parameters(tmp_path, marginal):
    features, samples = marginal
    a, _ = run("marginal", features, samples, tiny(), tmp_path / "a")
    b, _ = run("marginal", features, samples, tiny(), tmp_path / "b")
    c, _ = run("marginal", features, samples, tiny(seed=1), tmp_path / "c")
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values()))


def test_train_kind_on_a_dataset_directory(tmp_path, dataset):
    result = train_kind("conditional", dataset, tmp_path, train_config=tiny(max_samples=4), progress=False)
    model, meta = load_checkpoint(result.checkpoint, expected_kind="conditional")
    assert meta["extra"]["num_train_samples"] == 4
    assert feature_config_from_dict(meta["extra"]["feature_config"]).conditional


def test_ddp_two_cpu_processes_on_gloo(tmp_path, dataset):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "m2i_sim.cli", "train", "relation", "--data", str(dataset), "--out", str(out),
               "--epochs", "1", "--max-samples", "8", "--workers", "1", "--quiet"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    model, meta = load_checkpoint(out / "relation.pt", expected_kind="relation")
    assert meta["extra"]["epoch"] == 1 and "accuracy" in meta["extra"]["val"]
    assert done.stdout.count("checkpoint written") == 1  # only rank 0 reports and writes


def test_cli_missing_dataset_is_a_clean_error(tmp_path, capsys):
    assert main(["train", "relation", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "m2i-sim: error: data:" in capsys.readouterr().err
    assert main(["train", "marginal", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "not a dataset directory" in capsys.readouterr().err


def test_train_all_end_to_end_and_ship(tmp_path, dataset, capsys):
    out = tmp_path / "all"
    shutil.copytree(dataset, out / "data")  # the same plan: generation only re-verifies it
    ship = tmp_path / "package_checkpoints"
    report = train_all(out, episodes=EPISODES, seed=SEED, workers=1, epochs=1, max_samples=2, ship=True,
                       ship_target=ship, progress=False)
    kinds = ["relation", "marginal", "conditional", "joint", "reactor"]
    assert set(report["val"]) == set(kinds) and report["seconds"]["total"] > 0
    assert (out / "data-counterfactual-1" / "manifest.json").is_file()  # the reactor's variants
    reactor_meta = load_checkpoint(out / "checkpoints" / "reactor.pt", expected_kind="reactor")[1]
    assert reactor_meta["extra"]["counterfactual_data"][0]["episodes"] == EPISODES
    assert reactor_meta["extra"]["init_from"]["path"] == str((out / "checkpoints" / "conditional.pt").resolve())
    # the shipped reactor's head options, from the conditional model that lacks them
    assert reactor_meta["config"].goal_plan_features and reactor_meta["config"].speed_anchored_completion
    assert reactor_meta["extra"]["train_config"]["goal_conflict_weight"] == SHIPPED_GOAL_CONFLICT_WEIGHT > 0
    assert "head.plan_goal.weight" in reactor_meta["extra"]["init_from"]["fresh_parameters"]
    assert json.loads((out / "train_all.json").read_text())["samples"]["joint"]["train"] == 2
    # the shipped relation model's options: both orders, and the auxiliary future head
    relation_meta = load_checkpoint(out / "checkpoints" / "relation.pt", expected_kind="relation")[1]
    assert relation_meta["extra"]["train_config"]["relation_both_orders"]
    assert relation_meta["config"].relation_future_weight == SHIPPED_RELATION_FUTURE_WEIGHT > 0
    for kind in kinds:
        load_checkpoint(out / "checkpoints" / f"{kind}.pt", expected_kind=kind)
        assert (ship / f"{kind}.pt").is_file()
    with pytest.raises(SpecError, match="over the"):
        ship_checkpoints({"relation": out / "checkpoints" / "relation.pt"}, tmp_path / "x", limit_bytes=10)
