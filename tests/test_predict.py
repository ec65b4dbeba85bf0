"""predict/: prediction types, the sample selector by hand, constant velocity by hand, M2I joint inference."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from m2i_sim.errors import CheckpointError, ScenarioError, SpecError
from m2i_sim.features import FeatureConfig
from m2i_sim.features.vectors import NUM_CHANNELS
from m2i_sim.models import ModelConfig, ModelKind, build_model, save_checkpoint
from m2i_sim.predict import (PAPER_SELECTOR, AgentPrediction, ConstantVelocityPredictor, JointPrediction,
                             M2IPredictor, MarginalBaselinePredictor, MarginalQuery, select_joint, select_product)
from m2i_sim.predict.m2i import combine_conditional, combine_independent, combine_mixture, footprint_of
from m2i_sim.predict.selector import JointSelector, PairFootprint, colliding, keep_best, track_headings_rad
from m2i_sim.predict.types import logsumexp
from m2i_sim.scenario.synthetic.generator import generate_episode
from m2i_sim.scenario.types import Relation, RoadMap, RoadType, Scenario, Tracks

T_F = 80


def tiny_config(features: FeatureConfig) -> ModelConfig:
    return ModelConfig.cpu(vector_channels=NUM_CHANNELS, raster_channels=features.raster_channels, hidden=16,
                           subgraph_layers=1, raster_widths=(8,), relation_hidden=16)


def write_checkpoints(directory, kinds=("relation", "marginal", "conditional"), seed=0):
    for i, kind in enumerate(kinds):
        features = FeatureConfig.cpu(conditional=kind in ("conditional", "reactor"))
        config = tiny_config(features)
        torch.manual_seed(seed + i)
        save_checkpoint(directory / f"{kind}.pt", build_model(kind, config), kind, config,
                        {"feature_config": dataclasses.asdict(features)})
    return directory


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    return M2IPredictor.from_checkpoints(write_checkpoints(tmp_path_factory.mktemp("ckpt")))


@pytest.fixture(scope="module")
def scenes():
    return [generate_episode(seed) for seed in (0, 3, 4)]


# ---------------------------------------------------------------------------------------------- types

def test_prediction_types_validate():
    AgentPrediction(agent=1, trajectories=np.zeros((3, T_F, 2)), log_probs=np.log([0.5, 0.25, 0.25]))
    with pytest.raises(ScenarioError, match="normalised"):
        AgentPrediction(agent=1, trajectories=np.zeros((2, T_F, 2)), log_probs=np.log([0.5, 0.25]))
    with pytest.raises(ScenarioError, match="AgentPrediction.trajectories"):
        AgentPrediction(agent=1, trajectories=np.zeros((2, T_F)), log_probs=np.log([0.5, 0.5]))
    with pytest.raises(ScenarioError, match="non-finite"):
        AgentPrediction(agent=0, trajectories=np.full((1, T_F, 2), np.nan), log_probs=np.zeros(1))
    ok = JointPrediction(agents=np.array([2, 5]), trajectories=np.zeros((2, 2, T_F, 2)),
                         log_probs=np.array([0.0, -np.inf]), relation=Relation(5, 2))
    assert ok.best == 0 and ok.of_agent(5).shape == (2, T_F, 2)
    with pytest.raises(ScenarioError, match="does not concern"):
        JointPrediction(agents=np.array([2, 5]), trajectories=np.zeros((1, 2, T_F, 2)), log_probs=np.zeros(1),
                        relation=Relation(1, 2))
    with pytest.raises(ScenarioError, match="relation_log_probs"):
        JointPrediction(agents=np.array([2, 5]), trajectories=np.zeros((1, 2, T_F, 2)), log_probs=np.zeros(1),
                        relation=Relation.none(), relation_log_probs=np.zeros(3))


# ---------------------------------------------------------------------------------------------- selector

def test_select_joint_by_hand():
    influencer = np.log([0.5, 0.3, 0.2])
    with np.errstate(divide="ignore"):
        reactor = np.log([[0.6, 0.4, 0.0],    # joint 0.30 0.20 0.00
                          [0.1, 0.9, 0.0],    # joint 0.03 0.27 0.00
                          [0.5, 0.25, 0.25]])  # joint 0.10 0.05 0.05
    selection = select_joint(influencer, reactor, k=3)
    assert selection.first.tolist() == [0, 1, 0]
    assert selection.second.tolist() == [0, 1, 1]
    np.testing.assert_allclose(np.exp(selection.log_probs), np.array([0.30, 0.27, 0.20]) / 0.77)
    np.testing.assert_allclose(np.exp(selection.joint_log_probs), [0.30, 0.27, 0.20])
    everything = select_joint(influencer, reactor, k=100)  # k > N * M keeps all 9, still normalised
    assert everything.num_samples == 9 and abs(logsumexp(everything.log_probs)) < 1e-12
    np.testing.assert_allclose(np.exp(everything.log_probs[:4]), [0.30, 0.27, 0.20, 0.10])


def test_select_ties_break_in_row_major_order():
    selection = select_joint(np.zeros(2), np.zeros((2, 3)), k=4)
    assert list(zip(selection.first.tolist(), selection.second.tolist())) == [(0, 0), (0, 1), (0, 2), (1, 0)]
    np.testing.assert_allclose(selection.log_probs, np.log(0.25))


def test_select_product_by_hand():
    selection = select_product(np.log([0.7, 0.3]), np.log([0.6, 0.4]), k=3)  # 0.42, 0.28, 0.18, 0.12
    assert list(zip(selection.first.tolist(), selection.second.tolist())) == [(0, 0), (0, 1), (1, 0)]
    np.testing.assert_allclose(np.exp(selection.log_probs), np.array([0.42, 0.28, 0.18]) / 0.88)


def test_selector_rejects_bad_inputs():
    with pytest.raises(SpecError, match="reactor_log_probs"):
        select_joint(np.zeros(2), np.zeros((3, 2)))
    with pytest.raises(SpecError, match="finite"):
        select_joint(np.array([0.0, np.nan]), np.zeros((2, 2)))
    with pytest.raises(SpecError, match="k:"):
        select_joint(np.zeros(2), np.zeros((2, 2)), k=0)
    with pytest.raises(SpecError, match="probability 0"):
        select_product(np.array([-np.inf]), np.array([0.0]))


# ---------------------------------------------------------------------------------------------- constant velocity

def _straight_scene(valid1: np.ndarray) -> Scenario:
    """Agent 0 drives +x at 10 m/s; agent 1 drives +y at 10 m/s, observed only where valid1."""
    steps = np.arange(91, dtype=float)
    x = np.stack([steps * 1.0, np.full(91, 20.0)])
    y = np.stack([np.zeros(91), steps * 1.0])
    tracks = Tracks(x_m=x, y_m=y, heading_rad=np.stack([np.zeros(91), np.full(91, np.pi / 2)]),
                    vx_mps=np.stack([np.full(91, 10.0), np.full(91, 5.0)]),  # agent 1's recorded speed is off
                    vy_mps=np.stack([np.zeros(91), np.full(91, -5.0)]),
                    valid=np.stack([np.ones(91, bool), valid1]), length_m=np.array([4.5, 4.5]),
                    width_m=np.array([2.0, 2.0]), agent_type=np.array([1, 1]), track_id=np.array([7, 8]))
    road = RoadMap.from_polylines([np.array([[0.0, 0.0], [100.0, 0.0]])], [RoadType.LANE_CENTER])
    return Scenario("cv", "test", tracks, road, interacting=np.array([0, 1]), relation=Relation.none())


def test_constant_velocity_by_hand():
    valid1 = np.zeros(91, bool)
    valid1[[5, 7, 10]] = True  # last two valid history steps: 7 and 10 (a gap), y 7 -> 10: 10 m/s
    prediction = ConstantVelocityPredictor().predict_pair(_straight_scene(valid1))
    assert prediction.trajectories.shape == (1, 2, T_F, 2) and prediction.log_probs.tolist() == [0.0]
    ahead = np.arange(1, T_F + 1, dtype=float)
    np.testing.assert_allclose(prediction.of_agent(0), np.stack([10 + ahead, np.zeros(T_F)], -1)[None])
    np.testing.assert_allclose(prediction.of_agent(1), np.stack([np.full(T_F, 20.0), 10 + ahead], -1)[None])


def test_constant_velocity_falls_back_to_recorded_velocity_with_one_valid_step():
    valid1 = np.zeros(91, bool)
    valid1[10] = True
    prediction = ConstantVelocityPredictor().predict_pair(_straight_scene(valid1), pair=(1, 0))
    ahead = np.arange(1, T_F + 1, dtype=float) * 0.1
    np.testing.assert_allclose(prediction.trajectories[0, 0], np.stack([20 + 5 * ahead, 10 - 5 * ahead], -1))


# ---------------------------------------------------------------------------------------------- M2I

def _count_calls(monkeypatch, model):
    sizes = []
    original = model.predict

    def counting(batch):
        sizes.append(batch.size)
        return original(batch)

    monkeypatch.setattr(model, "predict", counting)
    return sizes


def test_predict_pair_shapes_and_normalisation(predictor, scenes):
    scene = scenes[0]
    prediction = predictor.predict_pair(scene)
    assert prediction.trajectories.shape == (6, 2, T_F, 2)
    assert prediction.agents.tolist() == scene.interacting.tolist()
    assert abs(logsumexp(prediction.log_probs)) < 1e-6 and (np.diff(prediction.log_probs) <= 1e-12).all()
    assert prediction.relation_log_probs.shape == (3,)
    expected = Relation.from_label(int(np.argmax(prediction.relation_log_probs)), *scene.interacting.tolist())
    assert prediction.relation == expected


def test_reactor_conditionals_are_one_batched_forward(predictor, scenes, monkeypatch):
    scene = scenes[0]
    a, b = scene.interacting.tolist()
    conditional = _count_calls(monkeypatch, predictor.conditional_model)
    marginal = _count_calls(monkeypatch, predictor.marginal_model)
    relation = _count_calls(monkeypatch, predictor.relation_model)
    prediction = predictor.predict_pair(scene, relation_override=Relation(b, a))
    assert conditional == [6] and marginal == [1] and relation == []  # N = 6 influencer samples, one forward
    assert prediction.relation == Relation(b, a) and prediction.relation_log_probs is None
    # every joint sample's influencer part is one of the influencer's marginal samples (scene frame)
    influencer = predictor.marginals([MarginalQuery(scene, b, a)])[0]
    for sample in prediction.of_agent(b):
        assert np.abs(influencer.trajectories - sample).max(axis=(1, 2)).min() < 1e-9

    conditional.clear(), marginal.clear()
    items = [(s, None) for s in scenes]
    overrides = [Relation(*s.interacting.tolist()) for s in scenes]
    many = predictor.predict_pairs(items, relation_override=overrides)
    assert conditional == [18] and marginal == [3] and len(many) == 3  # one forward for all three pairs
    np.testing.assert_allclose(many[0].trajectories, predictor.predict_pair(scenes[0], relation_override=overrides[0])
                               .trajectories, atol=1e-4)  # float32 noise across batch sizes


def test_none_relation_is_product_of_marginals(predictor, scenes, monkeypatch):
    scene = scenes[1]
    paper = M2IPredictor(predictor.relation_model, predictor.marginal_model, predictor.conditional_model,
                         predictor.relation_features, predictor.marginal_features, predictor.conditional_features,
                         selector=PAPER_SELECTOR)
    conditional = _count_calls(monkeypatch, paper.conditional_model)
    prediction = paper.predict_pair(scene, relation_override=Relation.none())
    baseline = MarginalBaselinePredictor.from_m2i(paper).predict_pair(scene)
    assert conditional == [] and prediction.relation.is_none and baseline.relation.is_none
    np.testing.assert_allclose(prediction.trajectories, baseline.trajectories, atol=1e-9)
    np.testing.assert_allclose(prediction.log_probs, baseline.log_probs, atol=1e-9)
    # the default selector keeps product samples too, the clear ones before those whose boxes overlap
    default = predictor.predict_pair(scene, relation_override=Relation.none())
    first, second = default.trajectories[:, 0], default.trajectories[:, 1]
    hits = colliding(first, second, footprint_of(scene, tuple(default.agents.tolist())))
    assert (np.diff(hits.astype(int)) >= 0).all()
    every = combine_independent(tuple(default.agents.tolist()), *paper.marginals(
        [MarginalQuery(scene, int(a), int(b)) for a, b in (default.agents, default.agents[::-1])]), k=36)
    for sample in default.trajectories:
        assert np.abs(every.trajectories - sample).max(axis=(1, 2, 3)).min() < 1e-4


def test_default_predict_pair_is_the_relation_mixture(predictor, scenes, monkeypatch):
    scene = scenes[0]
    conditional = _count_calls(monkeypatch, predictor.conditional_model)
    marginal = _count_calls(monkeypatch, predictor.marginal_model)
    prediction = predictor.predict_pair(scene)
    assert marginal == [2] and conditional == [12]  # both agents; both directions, one forward each
    assert prediction.trajectories.shape == (6, 2, T_F, 2) and abs(logsumexp(prediction.log_probs)) < 1e-6
    assert predictor.selector == JointSelector()


# ---------------------------------------------------------------------------------------------- the mixture

def _agent(agent: int, x0_m: float, speeds_mps, probs) -> AgentPrediction:
    """Samples driving along +x from x0 at the given speeds (one per sample), y = 0."""
    t_s = 0.1 * np.arange(1, T_F + 1)
    xy = np.stack([np.stack([x0_m + v * t_s, np.zeros(T_F)], axis=1) for v in speeds_mps])  # (N, T_F, 2)
    return AgentPrediction(agent, xy, np.log(np.asarray(probs, float)))


def test_mixture_with_a_certain_relation_is_the_papers_selector():
    a, b = _agent(3, 0.0, [10.0, 5.0], [0.7, 0.3]), _agent(8, 40.0, [8.0, 4.0, 2.0], [0.5, 0.3, 0.2])
    b_given_a = [_agent(8, 40.0, [9.0, 1.0, 3.0], [0.6, 0.3, 0.1]), _agent(8, 40.0, [7.0, 6.0, 2.0], [0.2, 0.2, 0.6])]
    a_given_b = [_agent(3, 0.0, [11.0, 1.0], [0.9, 0.1]) for _ in range(3)]
    with np.errstate(divide="ignore"):
        sure_first, sure_none = np.log([1.0, 0.0, 0.0]), np.log([0.0, 0.0, 1.0])
    mixed = combine_mixture((3, 8), sure_first, a, b, b_given_a, a_given_b, k=4)
    paper = combine_conditional((3, 8), Relation(3, 8), a, b_given_a, k=4)
    np.testing.assert_array_equal(mixed.trajectories, paper.trajectories)
    np.testing.assert_allclose(mixed.log_probs, paper.log_probs, atol=1e-12)
    assert mixed.relation == Relation(3, 8)
    mixed = combine_mixture((3, 8), sure_none, a, b, b_given_a, a_given_b, k=4)
    paper = combine_independent((3, 8), a, b, k=4)
    np.testing.assert_array_equal(mixed.trajectories, paper.trajectories)
    assert mixed.relation.is_none


def test_mixture_ranks_all_three_relations_by_hand():
    a, b = _agent(0, 0.0, [10.0, 5.0], [0.8, 0.2]), _agent(1, 40.0, [8.0, 4.0], [0.5, 0.5])
    b_given_a = [_agent(1, 40.0, [9.0, 1.0], [0.9, 0.1]), _agent(1, 40.0, [7.0, 6.0], [0.5, 0.5])]
    a_given_b = [_agent(0, 0.0, [11.0, 3.0], [0.6, 0.4]), _agent(0, 0.0, [2.0, 12.0], [0.7, 0.3])]
    relation = np.log([0.5, 0.2, 0.3])  # FIRST, SECOND, NONE
    # joint probabilities: FIRST 0.5 * (0.72, 0.08, 0.1, 0.1); SECOND 0.2 * (0.3, 0.2, 0.35, 0.15);
    # NONE 0.3 * (0.4, 0.4, 0.1, 0.1): the best three 0.36 (FIRST), 0.12, 0.12 (NONE, a's 10 m/s first)
    mixed = combine_mixture((0, 1), relation, a, b, b_given_a, a_given_b, k=3)
    np.testing.assert_allclose(np.exp(mixed.log_probs), np.array([0.36, 0.12, 0.12]) / 0.6, atol=1e-12)
    speeds = mixed.trajectories[:, :, 9, 0] - mixed.trajectories[:, :, 0, 0]  # metres over 0.9 s, both agents
    np.testing.assert_allclose(speeds / 0.9, [[10.0, 9.0], [10.0, 8.0], [10.0, 4.0]], atol=1e-9)
    assert mixed.relation == Relation(0, 1)


def test_colliding_samples_go_last():
    # agent 0 drives along +x at 10 or 2 m/s; agent 1 crosses its path at x = 40 m (at y = 0 after 4 s) or waits
    t_s = 0.1 * np.arange(1, T_F + 1)
    a = AgentPrediction(0, np.stack([np.stack([v * t_s, np.zeros(T_F)], axis=1) for v in (10.0, 2.0)]),
                        np.log([0.9, 0.1]))
    crossing = np.stack([np.full(T_F, 40.0), -20.0 + 5.0 * t_s], axis=1)  # (T_F, 2): at y = 0 after 4 s
    b = AgentPrediction(1, np.stack([crossing, np.stack([np.full(T_F, 40.0), np.full(T_F, -20.0)], axis=1)]),
                        np.log([0.6, 0.4]))
    footprint = PairFootprint(length_m=np.array([4.5, 4.5]), width_m=np.array([2.0, 2.0]),
                              heading_rad=np.array([0.0, np.pi / 2]))
    hits = colliding(np.repeat(a.trajectories, 2, axis=0), np.tile(b.trajectories, (2, 1, 1)), footprint)
    assert hits.tolist() == [True, False, False, False]  # 10 m/s reaches x = 40 m at 4 s, as b crosses
    plain = combine_independent((0, 1), a, b, k=4)
    safe = combine_independent((0, 1), a, b, k=4, footprint=footprint)
    np.testing.assert_allclose(np.exp(plain.log_probs), [0.54, 0.36, 0.06, 0.04], atol=1e-12)
    np.testing.assert_array_equal(safe.trajectories[:3], plain.trajectories[1:])  # the collision last
    np.testing.assert_array_equal(safe.trajectories[3], plain.trajectories[0])
    assert keep_best(np.array([0.0, -np.inf, -1.0]), 3, np.array([True, False, False])).tolist() == [2, 0, 1]


def test_selector_options_are_checked(predictor):
    with pytest.raises(SpecError, match="relation_use"):
        JointSelector(relation_use="mixture")
    with pytest.raises(SpecError, match="drop_colliding"):
        JointSelector(drop_colliding=1)
    with pytest.raises(SpecError, match="selector"):
        M2IPredictor(predictor.relation_model, predictor.marginal_model, predictor.conditional_model,
                     predictor.relation_features, predictor.marginal_features, predictor.conditional_features,
                     selector="paper")
    a, b = _agent(0, 0.0, [10.0], [1.0]), _agent(1, 40.0, [8.0], [1.0])
    with pytest.raises(SpecError, match="relation_log_probs"):
        combine_mixture((0, 1), np.array([0.0, np.nan, 0.0]), a, b, [b], [a], k=1)
    with pytest.raises(SpecError, match="second_given_first"):
        combine_mixture((0, 1), np.log([0.2, 0.3, 0.5]), a, b, [], [a], k=1)


def test_track_headings_hold_while_standing():
    xy = np.array([[[0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [1.0, 1.0]]])  # (1, 4, 2): stands, moves, stands
    np.testing.assert_allclose(track_headings_rad(xy, 2.0), [[2.0, 2.0, np.pi / 4, np.pi / 4]])


def test_bad_pair_and_override(predictor, scenes):
    with pytest.raises(ScenarioError, match="pair"):
        predictor.predict_pair(scenes[0], pair=(0, 0))
    with pytest.raises(SpecError, match="relation_override"):
        predictor.predict_pair(scenes[0], pair=(0, 1), relation_override=Relation(2, 3))


def test_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match=r"does not exist; pass --checkpoints DIR or run `m2i-sim train-all"):
        M2IPredictor.from_checkpoints(tmp_path / "absent")
    partial = write_checkpoints(tmp_path / "partial", kinds=("relation", "marginal"))
    with pytest.raises(CheckpointError, match="missing conditional.pt"):
        M2IPredictor.from_checkpoints(partial)
    # a conditional checkpoint saved with an unconditional feature config
    bad = write_checkpoints(tmp_path / "bad", kinds=("relation", "marginal"))
    features = FeatureConfig.cpu(conditional=True)
    config = tiny_config(features)
    wrong = dataclasses.asdict(features) | {"conditional": False, "raster_influencer_groups": 8}
    save_checkpoint(bad / "conditional.pt", build_model(ModelKind.CONDITIONAL, config), ModelKind.CONDITIONAL,
                    config, {"feature_config": wrong})
    with pytest.raises(CheckpointError, match="conditional.pt: config: model config raster_channels"):
        M2IPredictor.from_checkpoints(bad)
    save_checkpoint(bad / "conditional.pt", build_model(ModelKind.CONDITIONAL, config), ModelKind.CONDITIONAL,
                    config, {"feature_config": dataclasses.asdict(features) | {"radius_m": "far"}})
    with pytest.raises(CheckpointError, match="radius_m"):
        M2IPredictor.from_checkpoints(bad)
    save_checkpoint(bad / "conditional.pt", build_model(ModelKind.CONDITIONAL, config), ModelKind.CONDITIONAL,
                    config, {})
    with pytest.raises(CheckpointError, match="no 'feature_config'"):
        M2IPredictor.from_checkpoints(bad)
