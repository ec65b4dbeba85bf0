"""The plan-aware reactor: its samples, the model (loss, one-pass `respond`, plan dependence,
checkpoints), `M2IPredictor.responses`, the m2i policy's one forward per replan, and `train reactor`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from m2i_sim.cli import main
from m2i_sim.errors import CheckpointError, SpecError
from m2i_sim.features import FeatureConfig, build_sample, collate
from m2i_sim.features.builder import POLYLINE_INFLUENCER_FUTURE
from m2i_sim.features.training import reactor_samples
from m2i_sim.models import ModelKind, ReactorPredictor, build_model, load_checkpoint, save_checkpoint
from m2i_sim.models.checkpoint import initialise_from
from m2i_sim.models.predictors import trim_padding
from m2i_sim.training.samples import feature_config_for
from m2i_sim.training.train import model_config_for
from m2i_sim.policies.learned import LearnedPolicyConfig, M2IReactorPolicy, Reactor
from m2i_sim.predict import AgentPrediction, M2IPredictor
from m2i_sim.predict.m2i import ConditionalQuery, ReactorResponse
from m2i_sim.predict.types import logsumexp
from m2i_sim.scenario.dataset import generate_dataset
from m2i_sim.scenario.synthetic.counterfactual import CounterfactualEpisodes
from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes, generate_episode
from m2i_sim.scenario.types import CURRENT_INDEX, RelationLabel
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import RolloutConfig

from test_predict import tiny_config, write_checkpoints as write_tiny_checkpoints  # noqa: E402

T_F = 80
SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
FEATURES = FeatureConfig.cpu(conditional=True)


def tiny_reactor(seed: int = 0) -> ReactorPredictor:
    torch.manual_seed(seed)
    return build_model("reactor", tiny_config(FEATURES))


def write_checkpoints(directory: Path, reactor: bool, seed: int = 0) -> Path:
    kinds = ("relation", "marginal", "conditional") + (("reactor",) if reactor else ())
    return write_tiny_checkpoints(directory, kinds, seed)


@pytest.fixture(scope="module")
def scenes():
    """Seed 0 has a relation, seed 1 is a NONE pair."""
    out = {seed: generate_episode(seed) for seed in (0, 1, 3)}
    assert not out[0].relation.is_none and out[1].relation.is_none
    return out


@pytest.fixture(scope="module")
def variant():
    return CounterfactualEpisodes(variant=1)(0)


@pytest.fixture(scope="module")
def with_reactor(tmp_path_factory):
    return M2IPredictor.from_checkpoints(write_checkpoints(tmp_path_factory.mktemp("with"), reactor=True))


@pytest.fixture(scope="module")
def without_reactor(tmp_path_factory):
    return M2IPredictor.from_checkpoints(write_checkpoints(tmp_path_factory.mktemp("without"), reactor=False))


def _future(scene, agent):
    return np.stack([scene.tracks.x_m[agent, CURRENT_INDEX + 1:], scene.tracks.y_m[agent, CURRENT_INDEX + 1:]],
                    -1).astype(np.float64)  # (80, 2) scene frame


def _standing(scene, agent):
    now = np.array([scene.tracks.x_m[agent, CURRENT_INDEX], scene.tracks.y_m[agent, CURRENT_INDEX]], np.float64)
    return np.repeat(now[None], T_F, axis=0)  # (80, 2): a plan that does not move


# ---------------------------------------------------------------------------------------------- samples

@pytest.mark.parametrize("seed", [0, 1])
def test_a_base_scene_gives_both_agents_with_the_ordered_label(scenes, seed):
    scene = scenes[seed]
    samples = reactor_samples(scene, FEATURES)
    a, b = scene.interacting.tolist()
    assert [(s.agent, s.other) for s in samples] == [(a, b), (b, a)]
    for s in samples:
        assert s.has_influencer
        assert s.relation_label == int(scene.relation.label_for(s.agent, s.other))
        # the conditioning is the other agent's true future, in the target's frame
        np.testing.assert_allclose(s.frame.points_to_scene(s.influencer_future_m.astype(np.float64)),
                                   _future(scene, s.other), atol=1e-3)
        # polyline order the relation head relies on: target, other, the other's plan
        assert s.polyline_agent[:3].tolist() == [s.agent, s.other, POLYLINE_INFLUENCER_FUTURE]
    if seed == 0:  # a directed pair: one sample says "I go first", the other "I yield"
        assert sorted(s.relation_label for s in samples) == [int(RelationLabel.FIRST_INFLUENCES),
                                                             int(RelationLabel.SECOND_INFLUENCES)]
    else:
        assert all(s.relation_label == int(RelationLabel.NONE) for s in samples)


def test_a_variant_gives_its_responder_only(variant):
    responder, condition = variant.interacting.tolist()
    samples = reactor_samples(variant, FEATURES)
    assert len(samples) == 1
    (s,) = samples
    assert (s.agent, s.other) == (responder, condition) and s.has_influencer
    assert s.relation_label == int(variant.relation.label_for(responder, condition))


def test_unknown_relation_and_marginal_config(scenes):
    assert reactor_samples(dataclasses.replace(scenes[0], relation=None), FEATURES) == []
    with pytest.raises(SpecError, match="conditional"):
        reactor_samples(scenes[0], FeatureConfig.cpu(conditional=False))


# ---------------------------------------------------------------------------------------------- the model

@pytest.fixture(scope="module")
def batch(scenes, variant):
    samples = [s for seed in (0, 1, 3) for s in reactor_samples(scenes[seed], FEATURES)]
    samples += reactor_samples(variant, FEATURES)
    return collate(samples, FEATURES)


def test_loss_is_finite_and_trains_both_heads_and_the_encoder(batch):
    model = tiny_reactor().train()
    loss, metrics = model.loss(batch)
    assert torch.isfinite(loss) and np.isfinite(metrics["relation_ce"]) and 0 <= metrics["relation_accuracy"] <= 1
    loss.backward()
    for name, module in (("relation_head", model.relation_head), ("encoder", model.encoder), ("head", model.head)):
        grads = [p.grad for p in module.parameters() if p.requires_grad]
        assert grads and all(g is not None for g in grads[:1]), name
        assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0, name


def test_the_relation_loss_reaches_the_encoder(batch, monkeypatch):
    """With the trajectory loss zeroed, the encoder still gets gradients: from the relation head."""
    model = tiny_reactor().train()
    original = model.head.loss

    def no_trajectory_loss(*args):
        value, metrics = original(*args)
        return value * 0.0, metrics

    monkeypatch.setattr(model.head, "loss", no_trajectory_loss)
    loss, _ = model.loss(batch)
    loss.backward()
    assert sum(float(p.grad.abs().sum()) for p in model.encoder.parameters() if p.grad is not None) > 0
    assert sum(float(p.grad.abs().sum()) for p in model.relation_head.parameters() if p.grad is not None) > 0


def test_the_modes_are_those_of_the_predicted_relation(batch):
    """Inference conditions the trajectory head on the relation head's answer; training on the label."""
    model = tiny_reactor().eval()
    with torch.no_grad():
        model.relation_embedding.weight.normal_(0.0, 1.0)
    for label in (RelationLabel.FIRST_INFLUENCES, RelationLabel.SECOND_INFLUENCES):
        with torch.no_grad():  # make the relation head answer `label` for every sample
            model.relation_head[-1].bias.zero_()
            model.relation_head[-1].bias[int(label)] = 1e4
        trajectories, _, relation = model.respond(batch)
        assert (relation.argmax(1) == int(label)).all()
        t = model._tensors(batch)
        context, polylines, mask = model.encoder(t)
        given = context + model.relation_embedding.weight[int(label)]
        expected, _ = model.head.predict(given, polylines, mask, t)
        np.testing.assert_allclose(trajectories.numpy(), expected.detach().numpy(), atol=1e-4)
    # teacher forcing: the trajectory loss reads the labels, not the relation head's answer
    _, first = model.loss(batch)
    relabelled = dataclasses.replace(batch, relation_label=np.where(batch.relation_label == 0, 1, 0))
    _, second = model.loss(relabelled)
    assert first["goal_nll"] != second["goal_nll"]


def test_respond_shapes_normalisation_and_predict(batch):
    model = tiny_reactor().eval()
    trajectories, log_probs, relation = model.respond(batch)
    B, N = batch.size, log_probs.shape[1]
    assert trajectories.shape == (B, N, T_F, 2) and log_probs.shape == (B, N) and relation.shape == (B, 3)
    assert torch.isfinite(trajectories).all()
    np.testing.assert_allclose(torch.logsumexp(log_probs, 1).numpy(), 0.0, atol=1e-5)
    np.testing.assert_allclose(torch.logsumexp(relation, 1).numpy(), 0.0, atol=1e-5)
    predicted, predicted_lp = model.predict(batch)
    assert torch.equal(predicted, trajectories) and torch.equal(predicted_lp, log_probs)
    logits = model.relation_logits(batch)
    np.testing.assert_allclose(logits.detach().log_softmax(1).numpy(), relation.numpy(), atol=1e-5)


def test_the_relation_depends_on_the_plan(scenes):
    scene = scenes[0]
    target, other = scene.interacting.tolist()
    model = tiny_reactor().eval()
    samples = [build_sample(scene, target, FEATURES, influencer_future_xy_m=plan, other=other)
               for plan in (_future(scene, other), _standing(scene, other))]
    _, _, relation = model.respond(collate(samples, FEATURES))
    assert (relation[0] - relation[1]).abs().max() > 1e-4, relation
    # each row alone gives the same answer as in the batch
    _, _, alone = model.respond(collate(samples[1:], FEATURES))
    np.testing.assert_allclose(alone[0].numpy(), relation[1].numpy(), atol=1e-5)


def test_checkpoint_round_trip(tmp_path, batch):
    model = tiny_reactor(seed=4).eval()
    path = save_checkpoint(tmp_path / "reactor.pt", model, "reactor", model.config,
                           {"feature_config": dataclasses.asdict(FEATURES)})
    loaded, meta = load_checkpoint(path, expected_kind=ModelKind.REACTOR)
    assert isinstance(loaded, ReactorPredictor) and meta["kind"] is ModelKind.REACTOR
    for got, want in zip(loaded.respond(batch), model.respond(batch)):
        assert torch.equal(got, want)
    with pytest.raises(CheckpointError):
        load_checkpoint(path, expected_kind="conditional")


# ---------------------------------------------------------------------------------------------- the predictor

def test_responses_map_respond_into_the_scene_frame(with_reactor, scenes):
    assert with_reactor.has_reactor
    queries = []
    for seed in (0, 3):
        scene = scenes[seed]
        a, b = scene.interacting.tolist()
        queries += [ConditionalQuery(scene, a, b, _future(scene, b)), ConditionalQuery(scene, b, a, _standing(scene, a))]
    responses = with_reactor.responses(queries)
    assert len(responses) == len(queries)
    samples = [build_sample(q.scene, q.reactor, with_reactor.reactor_features, influencer_future_xy_m=q.influencer_future_xy_m,
                            other=q.influencer) for q in queries]
    trajectories, log_probs, relation = with_reactor.reactor_model.respond(collate(samples, with_reactor.reactor_features))
    for q, sample, response, traj, lp, rel in zip(queries, samples, responses, trajectories, log_probs, relation):
        assert isinstance(response, ReactorResponse) and isinstance(response.prediction, AgentPrediction)
        assert response.prediction.agent == q.reactor
        expected = sample.frame.points_to_scene(traj.numpy().astype(np.float64))
        np.testing.assert_allclose(response.prediction.trajectories, expected, atol=1e-3)
        np.testing.assert_allclose(response.prediction.log_probs, lp.numpy(), atol=1e-5)
        np.testing.assert_allclose(response.relation_log_probs, rel.numpy(), atol=1e-5)
        assert response.relation_log_probs.shape == (3,) and abs(logsumexp(response.relation_log_probs)) < 1e-5
    assert with_reactor.responses([]) == []


def test_without_reactor_pt_the_plan_aware_policy_refuses(without_reactor, scenes):
    scene = scenes[0]
    a, b = scene.interacting.tolist()
    assert not without_reactor.has_reactor
    with pytest.raises(CheckpointError, match="reactor"):
        without_reactor.responses([ConditionalQuery(scene, a, b, _future(scene, b))])
    with pytest.raises(CheckpointError, match="reactor.pt"):
        M2IReactorPolicy(without_reactor, LearnedPolicyConfig(reactor=Reactor.PLAN_AWARE))
    with pytest.raises(CheckpointError, match="--reactor paper"):
        M2IReactorPolicy(without_reactor)  # the default is the plan-aware reactor; the error says what else to use
    M2IReactorPolicy(without_reactor, LearnedPolicyConfig(reactor=Reactor.PAPER))  # the paper's needs no reactor.pt


def test_the_predictor_checks_the_reactor_arguments(without_reactor):
    p = without_reactor
    args = (p.relation_model, p.marginal_model, p.conditional_model, p.relation_features, p.marginal_features,
            p.conditional_features)
    with pytest.raises(SpecError, match="both or neither"):
        M2IPredictor(*args, reactor_model=tiny_reactor())
    with pytest.raises(SpecError, match="ReactorPredictor"):
        M2IPredictor(*args, reactor_model=p.conditional_model, reactor_features=p.conditional_features)
    assert M2IPredictor(*args, reactor_model=tiny_reactor(), reactor_features=FEATURES).has_reactor


# ---------------------------------------------------------------------------------------------- closed loop

def _counting(monkeypatch, model, method):
    sizes = []
    original = getattr(model, method)

    def counted(batch):
        sizes.append(batch.size)
        return original(batch)

    monkeypatch.setattr(model, method, counted)
    return sizes


@pytest.mark.parametrize("reactor", [Reactor.PLAN_AWARE, Reactor.PAPER])
def test_one_forward_per_replan(with_reactor, monkeypatch, reactor):
    scene = load_spec(SCENARIOS / "unprotected_left.toml")
    respond = _counting(monkeypatch, with_reactor.reactor_model, "respond")
    relation = _counting(monkeypatch, with_reactor.relation_model, "predict")
    conditional = _counting(monkeypatch, with_reactor.conditional_model, "predict")
    marginal = _counting(monkeypatch, with_reactor.marginal_model, "predict")
    policies = make_policies(scene, PolicyKind.M2I, predictor=with_reactor, learned=LearnedPolicyConfig(reactor=reactor))
    result = rollout(scene, policies, RolloutConfig(horizon_steps=20))
    replans = [r for r in result.replans if r.agent == scene.reactor]
    assert [r.step for r in replans] == list(range(CURRENT_INDEX, CURRENT_INDEX + 20, 5))
    if reactor is Reactor.PLAN_AWARE:
        assert respond == [1] * len(replans)  # one forward of one sample per replan round
        assert relation == [] and conditional == [] and marginal == []
        for r in replans:
            assert r.influencer == scene.influencer and r.debug["conditioned_on"] == scene.influencer
            assert r.debug["relation_log_probs"].shape == (3,) and "relation" in r.debug
    else:
        assert respond == []
        assert relation == [1] * len(replans)  # the paper's gate, once per replan
        assert len(conditional) + len(marginal) == len(replans)


# ---------------------------------------------------------------------------------------------- train reactor

@pytest.fixture(scope="module")
def reactor_data(tmp_path_factory):
    """A base and a counterfactual dataset of 6 scenes each, half of them in val (the default splits
    give 6 scenes no val scene)."""
    root = tmp_path_factory.mktemp("reactor_data")
    splits = (("train", 0.5), ("val", 0.5))
    for name, maker in (("base", SyntheticEpisodes()), ("cf", CounterfactualEpisodes(variant=1))):
        generate_dataset(root / name, 6, 21, maker, config=maker.config(), generator_version=GENERATOR_VERSION,
                         splits=splits, progress=False)
    return root


def test_cli_train_reactor_with_counterfactual_data(reactor_data, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "reactor", "--data", str(reactor_data / "base"), "--counterfactual-data",
                 str(reactor_data / "cf"), "--out", str(run), "--epochs", "1", "--workers", "1", "--quiet",
                 "--max-samples", "8"]) == 0
    model, meta = load_checkpoint(run / "reactor.pt", expected_kind=ModelKind.REACTOR)
    assert isinstance(model, ReactorPredictor)
    history = json.loads((run / "history.json").read_text())
    assert len(history) == 1 and {"relation_accuracy", "min_fde_m"} <= set(history[-1]["val"]), history
    assert "relation_ce" in history[-1]["train"]
    extra = meta["extra"]
    assert "relation_accuracy" in extra["val"] and "min_fde_m" in extra["val"], extra["val"]
    assert 0.0 <= extra["val"]["relation_accuracy"] <= 1.0 and np.isfinite(extra["val"]["min_fde_m"])
    listed = extra["counterfactual_data"]
    assert len(listed) == 1 and listed[0]["data_dir"] == str((reactor_data / "cf").resolve())
    assert listed[0]["seed"] == 21 and listed[0]["episodes"] == 6
    # 3 base train scenes give 6 samples, 3 variants 3 more: --max-samples keeps the first 8 of them all
    assert extra["num_train_samples"] == 8, extra["num_train_samples"]
    # the trained reactor loads beside tiny paper models and answers
    write_checkpoints(tmp_path / "ckpt", reactor=False)
    (tmp_path / "ckpt" / "reactor.pt").write_bytes((run / "reactor.pt").read_bytes())
    assert M2IPredictor.from_checkpoints(tmp_path / "ckpt").has_reactor


# ---------------------------------------------------------------------------------------------- fine-tuning

def test_initialise_from_copies_the_shared_weights_and_keeps_the_new_head_fresh(tmp_path):
    conditional = build_model("conditional", tiny_config(FEATURES))
    save_checkpoint(tmp_path / "conditional.pt", conditional, "conditional", conditional.config, {})
    reactor = tiny_reactor(seed=5)
    fresh_head = {k: v.clone() for k, v in reactor.relation_head.state_dict().items()}
    summary = initialise_from(reactor, tmp_path / "conditional.pt")
    assert summary["kind"] == "conditional"
    assert summary["fresh_parameters"] == sorted([f"relation_head.{k}" for k in fresh_head]
                                                 + ["relation_embedding.weight"])
    assert not reactor.relation_embedding.weight.any()  # starts as the conditional model: no relation offset
    for name, tensor in conditional.state_dict().items():
        assert torch.equal(reactor.state_dict()[name], tensor), name
    for name, tensor in reactor.relation_head.state_dict().items():
        assert torch.equal(tensor, fresh_head[name]), name


def test_initialise_from_refuses_what_does_not_fit(tmp_path):
    reactor = tiny_reactor()
    save_checkpoint(tmp_path / "reactor.pt", reactor, "reactor", reactor.config, {})
    conditional = build_model("conditional", tiny_config(FEATURES))
    with pytest.raises(CheckpointError, match="no parameter 'relation_"):  # a head the model lacks
        initialise_from(conditional, tmp_path / "reactor.pt")
    wider = build_model("reactor", dataclasses.replace(tiny_config(FEATURES), hidden=32))
    with pytest.raises(CheckpointError, match="config differs in \\['hidden'\\]"):
        initialise_from(wider, tmp_path / "reactor.pt")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        initialise_from(reactor, tmp_path / "missing.pt")


def test_cli_train_reactor_init_from_a_conditional_checkpoint(reactor_data, tmp_path):
    features = feature_config_for("conditional", "cpu")
    config = model_config_for(features, "cpu")
    torch.manual_seed(3)
    conditional = build_model("conditional", config)
    save_checkpoint(tmp_path / "conditional.pt", conditional, "conditional", config,
                    {"feature_config": dataclasses.asdict(features)})
    run = tmp_path / "run"
    # a learning rate so small that one epoch leaves the copied weights where they were (batch-norm
    # statistics, buffers, move anyway)
    assert main(["train", "reactor", "--data", str(reactor_data / "base"), "--out", str(run), "--epochs", "1",
                 "--workers", "1", "--quiet", "--max-samples", "4", "--lr", "1e-12",
                 "--init-from", str(tmp_path / "conditional.pt")]) == 0
    model, meta = load_checkpoint(run / "reactor.pt", expected_kind=ModelKind.REACTOR)
    assert meta["extra"]["init_from"]["kind"] == "conditional"
    assert meta["extra"]["init_from"]["path"] == str((tmp_path / "conditional.pt").resolve())
    assert all(name.startswith("relation_") for name in meta["extra"]["init_from"]["fresh_parameters"])
    trained = dict(model.named_parameters())
    for name, tensor in conditional.named_parameters():
        assert torch.allclose(trained[name], tensor, atol=1e-6), name
    assert meta["extra"]["train_config"]["lr"] == 1e-12


def test_an_other_agent_without_history_is_read_as_zeros(scenes):
    """The relation head reads polyline 1 as the other agent: one without a history line keeps that slot,
    masked, and the encoder embeds it as zeros (the batch-1 inference path trims nothing before it)."""
    scene = scenes[0]
    a, b = scene.interacting.tolist()
    valid = scene.tracks.valid.copy()
    valid[b, : scene.current_index + 1] = False
    appeared = dataclasses.replace(scene, tracks=dataclasses.replace(scene.tracks, valid=valid))
    sample = build_sample(appeared, a, FEATURES, other=b, influencer_future_xy_m=_future(scene, b))
    model = tiny_reactor().eval()
    t = trim_padding(model._tensors(collate([sample], FEATURES)))
    with torch.inference_mode():
        _, polylines, _ = model.encoder(t)
        assert not polylines[0, 1].any() and polylines[0, 2].any()
        trajectories, _, relation = model.respond(collate([sample], FEATURES))
    assert torch.isfinite(trajectories).all() and torch.isfinite(relation).all()
