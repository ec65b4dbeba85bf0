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
from m2i_sim.features.training import ground_truth_future
from m2i_sim.features.vectors import NUM_CHANNELS
from m2i_sim.models import ModelConfig, build_model, save_checkpoint
from m2i_sim.predict import checkpoints as checkpoints_module
from m2i_sim.predict.types import AgentPrediction, JointPrediction
from m2i_sim.scenario.dataset import generate_dataset
from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes
from m2i_sim.scenario.types import Relation, RelationLabel
from m2i_sim.studies.evaluation import evaluate, format_tables

NUM_SCENES = 12
METRIC_KEYS = {"minADE", "minFDE", "MR", "OR", "mAP", "num_scenes", "by_horizon"}


def write_checkpoints(directory, kinds=("relation", "marginal", "conditional", "joint")):
    for i, kind in enumerate(kinds):
        features = FeatureConfig.cpu(conditional=kind == "conditional")
        config = ModelConfig.cpu(vector_channels=NUM_CHANNELS, raster_channels=features.raster_channels, hidden=16,
                                 subgraph_layers=1, raster_widths=(8,), relation_hidden=16)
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
    assert result["relation"]["num_scenes"] == NUM_SCENES
    scenes = list(m2i_sim.load_dataset(dataset, "test"))
    labels = [scene.relation.label_for(*map(int, scene.interacting)) for scene in scenes]
    # each scene counted once, in the row of its true label
    assert np.array(result["relation"]["confusion"]).sum(axis=1).tolist() == [labels.count(c) for c in RelationLabel]
    assert set(result["reactor"]) == {"marginal", "conditional_gt", "conditional_p1"}
    assert set(result["joint"]) == {"cv", "marginal", "joint", "m2i", "m2i_gt_relation", "m2i_paper"}
    assert result["num_interactive_scenes"] == NUM_SCENES - labels.count(RelationLabel.NONE) >= 1
    for group in ("reactor", "joint"):
        for name, entry in result[group].items():
            assert set(entry) == METRIC_KEYS, (group, name)
            assert set(entry["by_horizon"]) == {"3s", "5s", "8s"}
            assert entry["minADE"] == entry["by_horizon"]["8s"]["minADE"]  # 8 s is the headline
            assert entry["minADE"] is not None
            expected = result["num_interactive_scenes"] if group == "reactor" else NUM_SCENES
            assert entry["num_scenes"] == expected, (group, name)
    paths = set(_leaf_paths(result))
    assert {"relation.accuracy", "reactor.marginal", "reactor.conditional_gt", "reactor.conditional_p1",
            "joint.cv", "joint.marginal", "joint.joint", "joint.m2i"} <= paths


# A stand-in for the M2I models whose every answer is the ground truth moved sideways by a known
# distance, so that each metric can be worked out on paper. A hit needs an error within the smallest
# miss threshold (3 s, lateral 1.0 m x the slowest speed scale 0.5 = 0.5 m); a miss needs one beyond the
# largest (8 s, longitudinal 6.0 m): every error is one or the other, at every horizon.
MARGINAL_OFFSETS_M, MARGINAL_PROBS = (12.0, 0.4), (0.7, 0.3)  # the likelier sample misses
TRUE_REACTOR_EXTRA_M = 0.05  # the true reactor's marginal samples are this much further off
CONDITIONAL_OFFSETS_M, CONDITIONAL_PROBS = (0.2, 15.0), (0.6, 0.4)  # plus the influencer future's error
JOINT_BASELINE_OFFSET_M = 0.3
# The metrics round positions to float32 as Waymo's op does (a few hundred metres: steps of 3e-5 m), so
# an error comes out within a few such steps of its offset; 1e-4 m is far below the 0.1 m between any
# two answers here.
METRIC_TOLERANCE_M = 1e-4


def _shifted(scene, agent: int, offsets_m, probs) -> AgentPrediction:
    """The agent's ground-truth future, once per offset, moved by the offset along +x."""
    future, _ = ground_truth_future(scene, agent)
    trajectories = np.stack([future + np.array([offset, 0.0]) for offset in offsets_m])  # (N, 80, 2)
    return AgentPrediction(agent, trajectories, np.log(np.array(probs)))


class _OffsetPredictor:
    """M2I's inference interface, answered by hand: the relation is always NONE (sure of it), marginal
    samples sit `MARGINAL_OFFSETS_M` from the truth (plus `TRUE_REACTOR_EXTRA_M` for the scene's true
    reactor), and conditional ones `CONDITIONAL_OFFSETS_M` plus how far the influencer future they are
    given is from the influencer's true one (0 given the truth, 12 m given its likeliest marginal sample)."""

    num_joint_samples = 1  # K = 1: the single likeliest joint sample
    checkpoint_dir = None

    def relation_log_probs(self, items, bases=None) -> np.ndarray:
        return np.tile(np.log([0.05, 0.05, 0.9]), (len(items), 1))  # (B, 3) in RelationLabel order: NONE

    def marginals(self, queries) -> list[AgentPrediction]:
        out = []
        for q in queries:
            extra_m = TRUE_REACTOR_EXTRA_M if q.agent == q.scene.relation.reactor else 0.0
            out.append(_shifted(q.scene, q.agent, [m + extra_m for m in MARGINAL_OFFSETS_M], MARGINAL_PROBS))
        return out

    def conditionals(self, queries) -> list[AgentPrediction]:
        out = []
        for q in queries:
            truth, valid = ground_truth_future(q.scene, q.influencer)
            error_m = float(np.linalg.norm(q.influencer_future_xy_m - truth, axis=-1)[valid].mean())
            out.append(_shifted(q.scene, q.reactor, [c + error_m for c in CONDITIONAL_OFFSETS_M], CONDITIONAL_PROBS))
        return out


class _OffsetJointBaseline:
    def predict_pairs(self, pairs) -> list[JointPrediction]:
        out = []
        for scene, pair in pairs:
            both = [_shifted(scene, a, (JOINT_BASELINE_OFFSET_M,), (1.0,)).trajectories[0] for a in pair]
            out.append(JointPrediction(np.array(pair), np.stack(both)[None], np.zeros(1), Relation.none()))
        return out


def test_evaluate_on_predictions_worked_out_by_hand(dataset):
    scenes = list(m2i_sim.load_dataset(dataset, "test"))
    for scene in scenes:  # what the numbers below assume: both agents' whole futures are known
        assert all(ground_truth_future(scene, int(a))[1].all() for a in scene.interacting)
    labels = [scene.relation.label_for(*map(int, scene.interacting)) for scene in scenes]
    per_label = [labels.count(label) for label in RelationLabel]
    interactive = NUM_SCENES - per_label[RelationLabel.NONE]
    assert interactive >= 1 and per_label[RelationLabel.NONE] >= 1
    result = evaluate(dataset, "test", _OffsetPredictor(), joint_baseline=_OffsetJointBaseline(), progress=False,
                      chunk_scenes=5)
    relation = result["relation"]
    assert relation["accuracy"] == pytest.approx(per_label[RelationLabel.NONE] / NUM_SCENES)
    assert relation["confusion"] == [[0, 0, n] for n in per_label]  # rows: true label; always predicted NONE

    def expect(entry, num_scenes, ade_m, miss, fde_m=None):
        assert entry["num_scenes"] == num_scenes
        for horizon in ("3s", "5s", "8s"):
            row = entry["by_horizon"][horizon]
            assert row["minADE"] == pytest.approx(ade_m, abs=METRIC_TOLERANCE_M), horizon
            if fde_m is not None:
                assert row["minFDE"] == pytest.approx(fde_m, abs=METRIC_TOLERANCE_M), horizon
            assert row["MR"] == miss and row["num_scenes"] == num_scenes, horizon

    reactor, joint = result["reactor"], result["joint"]
    expect(reactor["marginal"], interactive, 0.45, 0.0, 0.45)  # the closer of 12.05 m and 0.45 m
    expect(reactor["conditional_gt"], interactive, 0.2, 0.0, 0.2)  # given the true future: 0.2 m and 15 m
    expect(reactor["conditional_p1"], interactive, 12.2, 1.0, 12.2)  # given the 12 m sample: 12.2 m, 27 m
    # K = 1 joint sample: the likeliest of the product, both agents' 12 m samples (0.7 x 0.7), the true
    # reactor's at 12.05 m: (12 + 12.05) / 2 in interactive scenes, 12 in the others.
    product_m = (12.0 * (NUM_SCENES - interactive) + 12.025 * interactive) / NUM_SCENES
    expect(joint["marginal"], NUM_SCENES, product_m, 1.0, product_m)
    expect(joint["m2i"], NUM_SCENES, product_m, 1.0, product_m)  # NONE predicted everywhere: the product too
    # the mixture: a FIRST or SECOND sample scores at most log 0.05 + log 0.7 + log 0.6, below NONE's
    # log 0.9 + log 0.49 (the pair's shifted true futures never collide), so it keeps the product's too
    expect(joint["m2i_paper"], NUM_SCENES, product_m, 1.0, product_m)
    # The true relation: NONE scenes as above; in interactive ones the likeliest joint sample is the
    # influencer's 12 m sample (0.7) with the reactor's 0.2 + 12 m one (0.6): (12 + 12.2) / 2 per step.
    expect(joint["m2i_gt_relation"], NUM_SCENES, (12.0 * (NUM_SCENES - interactive) + 12.1 * interactive) / NUM_SCENES,
           1.0)
    expect(joint["joint"], NUM_SCENES, JOINT_BASELINE_OFFSET_M, 0.0, JOINT_BASELINE_OFFSET_M)
    assert result["num_interactive_scenes"] == interactive and result["missing"] == []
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
