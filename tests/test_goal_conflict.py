"""The plan-aware reactor's goal-conflict term (`TrainConfig.goal_conflict_weight`): it adds exactly its weight x
the expected violation, only the goal scorer learns from it, a step on it moves probability off the goals that
run into the plan, it is zero without a plan, bad weights are errors, and `train reactor --goal-conflict-weight`
records it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from m2i_sim.cli import main
from m2i_sim.errors import SpecError
from m2i_sim.features import FeatureConfig, collate
from m2i_sim.features.training import reactor_samples
from m2i_sim.models import ModelKind, build_model, load_checkpoint
from m2i_sim.models.reactor import GOAL_CONFLICT_CANDIDATES
from m2i_sim.scenario.synthetic.counterfactual import CounterfactualEpisodes
from m2i_sim.scenario.synthetic.generator import generate_episode
from m2i_sim.training.config import TrainConfig

from test_plan_goal_features import four_scene_dataset  # noqa: E402
from test_predict import tiny_config  # noqa: E402

FEATURES = FeatureConfig.cpu(conditional=True)


@pytest.fixture(scope="module")
def batch():
    samples = [s for seed in (0, 1, 3) for s in reactor_samples(generate_episode(seed), FEATURES)]
    samples += reactor_samples(CounterfactualEpisodes(variant=1)(0), FEATURES)
    return collate(samples, FEATURES)


def _reactor(weight: float, seed: int = 0):
    torch.manual_seed(seed)
    return build_model("reactor", tiny_config(FEATURES), goal_conflict_weight=weight).train()


def _terms(model, batch):
    """The conflict term's inputs as the loss computes them: goal log-probs (B, G), violations (B, K), ..."""
    t = model._tensors(batch)
    context, polylines, mask = model.encoder(t)
    given = model._given(context, t["relation_label"])
    _, _, log_probs = model.head.loss_and_goal_log_probs(given, polylines, mask, t)
    violation, real, index = model._violations(given, log_probs, t, GOAL_CONFLICT_CANDIDATES)
    return t, log_probs, violation, real, index


def test_the_loss_adds_its_weight_times_the_expected_violation(batch):
    without, with_it = _reactor(0.0), _reactor(2.5)
    loss_0, metrics_0 = without.loss(batch)
    loss_w, metrics_w = with_it.loss(batch)
    assert "goal_conflict" not in metrics_0 and metrics_w["goal_conflict"] >= 0
    # the same weights: every other term is the same, the first num_modes completions among the 16 included
    assert metrics_w["plan_clearance"] == pytest.approx(metrics_0["plan_clearance"], rel=1e-5, abs=1e-6)
    assert float((loss_w - loss_0).detach()) == pytest.approx(2.5 * metrics_w["goal_conflict"], rel=1e-4, abs=1e-5)


def test_only_the_goal_scorer_learns_from_it_and_a_step_lowers_it(batch):
    model = _reactor(1.0)
    # a plan standing on the target's path makes the goals ahead conflict: put the plan 10 m ahead, at rest
    plan_m = np.zeros_like(batch.influencer_future_m)  # (B, T_f, 2) in each target's frame
    plan_m[..., 0] = 10.0
    batch_with_plan = dataclasses.replace(batch, influencer_future_m=plan_m,
                                          has_influencer=np.ones_like(batch.has_influencer))
    t, log_probs, violation, real, index = _terms(model, batch_with_plan)
    conflict = model._goal_conflict(log_probs, violation, real, index)
    assert float(conflict) > 0
    model.zero_grad()
    conflict.backward()
    completion = [p.grad for p in model.head.completion.parameters()]
    assert all(g is None or float(g.abs().sum()) == 0 for g in completion)  # violations are detached
    scorer = [p.grad for p in model.head.parameters() if p.grad is not None]
    assert scorer and sum(float(g.abs().sum()) for g in scorer) > 0
    with torch.no_grad():
        for p in model.parameters():
            if p.grad is not None:
                p -= 0.05 * p.grad
    _, log_probs_after, violation_after, real_after, index_after = _terms(model, batch_with_plan)
    after = model._goal_conflict(log_probs_after, violation_after, real_after, index_after)
    assert float(after) < float(conflict)


def test_zero_without_a_plan(batch):
    model = _reactor(1.0)
    no_plan = dataclasses.replace(batch, has_influencer=np.zeros_like(batch.has_influencer))
    _, metrics = model.loss(no_plan)
    assert metrics["goal_conflict"] == 0.0


@pytest.mark.parametrize("weight", [-0.5, True, float("nan"), "1"])
def test_bad_weights_are_errors(weight):
    with pytest.raises(SpecError, match="goal_conflict_weight"):
        TrainConfig.cpu(goal_conflict_weight=weight)
    with pytest.raises(SpecError, match="goal_conflict_weight"):
        build_model("reactor", tiny_config(FEATURES), goal_conflict_weight=weight)


def test_other_kinds_refuse_it_and_old_configs_read_as_zero():
    with pytest.raises(SpecError, match="only for the reactor kind, not conditional"):
        build_model("conditional", tiny_config(FEATURES), goal_conflict_weight=0.5)
    saved = TrainConfig.cpu().to_dict()
    del saved["goal_conflict_weight"]  # a run saved before the field existed
    assert TrainConfig.from_dict(saved).goal_conflict_weight == 0.0


def test_cli_train_reactor_with_it(tmp_path, capsys):
    four_scene_dataset(tmp_path / "data")
    args = ["train", "reactor", "--data", str(tmp_path / "data"), "--epochs", "1", "--workers", "1", "--quiet",
            "--max-samples", "4", "--goal-conflict-weight", "0.5"]
    assert main(args + ["--out", str(tmp_path / "run")]) == 0
    _, meta = load_checkpoint(tmp_path / "run" / "reactor.pt", expected_kind=ModelKind.REACTOR)
    assert meta["extra"]["train_config"]["goal_conflict_weight"] == 0.5
    assert main(["train", "conditional"] + args[2:] + ["--out", str(tmp_path / "c")]) != 0
    assert "goal_conflict_weight: only for the reactor kind, not conditional" in capsys.readouterr().err
    assert not (tmp_path / "c" / "conditional.pt").exists()
