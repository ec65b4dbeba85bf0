"""studies/evaluation.py and `m2i-sim evaluate`: every key on a tiny generated dataset, clean errors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

import m2i_sim
from m2i_sim.cli import main
from m2i_sim.errors import CheckpointError
from m2i_sim.features import FeatureConfig
from m2i_sim.features.vectors import NUM_CHANNELS
from m2i_sim.metrics.motion import MotionMetricsAccumulator
from m2i_sim.models import ModelConfig, build_model, save_checkpoint
from m2i_sim.predict import M2IPredictor
from m2i_sim.predict import checkpoints as checkpoints_module
from m2i_sim.scenario.dataset import generate_dataset
from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes
from m2i_sim.studies.evaluation import evaluate, format_tables, motion_scene

torch.set_num_threads(1)
NUM_SCENES = 12
METRIC_KEYS = {"minADE", "minFDE", "MR", "OR", "mAP", "num_scenes", "by_horizon"}


def write_checkpoints(directory, kinds=("relation", "marginal", "conditional", "joint")):
    for i, kind in enumerate(kinds):
        features = FeatureConfig.cpu(conditional=kind == "conditional")
        config = ModelConfig.cpu(NUM_CHANNELS, features.raster_channels, hidden=16, subgraph_layers=1,
                                 raster_widths=(8,), relation_hidden=16)
        torch.manual_seed(i)
        save_checkpoint(directory / f"{kind}.pt", build_model(kind, config), kind, config,
                        {"feature_config": dataclasses.asdict(features)})
    return directory


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "ds"
    maker = SyntheticEpisodes()
    generate_dataset(out, NUM_SCENES, 500, maker, shard_size=NUM_SCENES, config=maker.config(),
                     generator_version=GENERATOR_VERSION, splits=(("train", 0.0), ("test", 1.0)), progress=False)
    return out


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    return write_checkpoints(tmp_path_factory.mktemp("ckpt"))


def _leaf_paths(tree, prefix=""):
    if isinstance(tree, dict) and not ({"minADE", "by_horizon"} <= set(tree)):
        for key, value in tree.items():
            yield from _leaf_paths(value, f"{prefix}{key}.")
    else:
        yield prefix[:-1]


def test_cli_evaluate_writes_every_key(dataset, checkpoints, tmp_path, capsys):
    out = tmp_path / "metrics" / "eval.json"
    assert main(["evaluate", "--data", str(dataset), "--checkpoints", str(checkpoints), "--json", str(out),
                 "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "relation accuracy" in printed and "conditional_p1" in printed and "m2i_gt_relation" in printed
    result = json.loads(out.read_text())  # strict JSON: no NaN
    assert not list(out.parent.glob(".*tmp*"))
    assert result["num_scenes"] == NUM_SCENES and result["split"] == "test"
    assert result["checkpoint_dir"] == str(checkpoints) and result["missing"] == []
    assert 0.0 <= result["relation"]["accuracy"] <= 1.0 and result["relation"]["num_scenes"] == NUM_SCENES
    assert np.array(result["relation"]["confusion"]).sum() == NUM_SCENES
    assert set(result["reactor"]) == {"marginal", "conditional_gt", "conditional_p1"}
    assert set(result["joint"]) == {"cv", "marginal", "joint", "m2i", "m2i_gt_relation"}
    assert result["num_interactive_scenes"] >= 1
    for group in ("reactor", "joint"):
        for name, entry in result[group].items():
            assert set(entry) == METRIC_KEYS, (group, name)
            assert set(entry["by_horizon"]) == {"3s", "5s", "8s"}
            assert entry["minADE"] == entry["by_horizon"]["8s"]["minADE"]  # 8 s is the headline
            assert entry["minADE"] is not None and entry["minADE"] >= 0
            expected = result["num_interactive_scenes"] if group == "reactor" else NUM_SCENES
            assert entry["num_scenes"] == expected, (group, name)
    paths = set(_leaf_paths(result))
    assert {"relation.accuracy", "reactor.marginal", "reactor.conditional_gt", "reactor.conditional_p1",
            "joint.cv", "joint.marginal", "joint.joint", "joint.m2i"} <= paths


def test_evaluate_matches_the_public_predictor(dataset, checkpoints):
    predictor = M2IPredictor.from_checkpoints(checkpoints)
    result = evaluate(dataset, "test", predictor, limit=5, progress=False, chunk_scenes=2)
    assert result["num_scenes"] == 5 and result["joint"]["joint"]["num_scenes"] == 5
    scenes = list(m2i_sim.load_dataset(dataset, "test"))[:5]
    accumulator = MotionMetricsAccumulator()
    for scene, prediction in zip(scenes, predictor.predict_pairs([(s, None) for s in scenes])):
        accumulator.add(motion_scene(scene, prediction.agents, prediction.trajectories, prediction.log_probs))
    summary = accumulator.summary()[8.0]
    for metric in ("minADE", "minFDE", "MR", "OR"):
        assert result["joint"]["m2i"][metric] == pytest.approx(summary[metric], rel=1e-4, abs=1e-4), metric
    assert "relation accuracy" in format_tables(result)


def test_evaluate_without_joint_checkpoint_reports_it_missing(dataset, tmp_path):
    directory = write_checkpoints(tmp_path / "ckpt", kinds=("relation", "marginal", "conditional"))
    result = evaluate(dataset, "test", checkpoints=directory, limit=2, progress=False)
    assert result["joint"]["joint"] is None and "joint.pt" in result["missing"][0]
    assert "(not available)" in format_tables(result)


def test_cli_errors_cleanly_without_checkpoints(dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(checkpoints_module, "DEFAULT_CHECKPOINT_DIR", tmp_path / "shipped")
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--data", str(dataset), "--json", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "shipped checkpoint directory does not exist" in err and "train-all --ship" in err
    (tmp_path / "empty").mkdir()
    assert main(["evaluate", "--data", str(dataset), "--checkpoints", str(tmp_path / "empty"), "--json", str(out),
                 "--quiet"]) == 2
    assert "missing relation.pt, marginal.pt, conditional.pt" in capsys.readouterr().err
    assert main(["evaluate", "--data", str(dataset), "--json", str(out), "--split", "nope", "--quiet"]) == 2
    assert "nope" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(CheckpointError):
        evaluate(dataset, "test", checkpoints=tmp_path / "empty", progress=False)
