"""Goals that read the other agent's plan (`ModelConfig.goal_plan_features`): the features on hand-made
plans, the zero start (a model with them, initialised from one without, predicts as it), the folded scorer
equal to the unfolded one with them, and `train reactor --goal-plan-features`; and trajectories completed from
the current speed (`ModelConfig.speed_anchored_completion`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from m2i_sim.cli import main
from m2i_sim.errors import CheckpointError, SpecError
from m2i_sim.features import FeatureConfig, collate
from m2i_sim.features.training import reactor_samples
from m2i_sim.models import ModelKind, build_model, load_checkpoint, save_checkpoint
from m2i_sim.models.checkpoint import initialise_from
from m2i_sim.models.dense_tnt import NUM_PLAN_GOAL_FEATURES, GoalPlan, plan_goal_features, speed_anchored_progress
from m2i_sim.models.predictors import to_tensors, trim_padding
from m2i_sim.scenario.dataset import generate_dataset
from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes, generate_episode

from test_predict import tiny_config  # noqa: E402

FEATURES = FeatureConfig.cpu(conditional=True)
T_F = 80


def _plan(points: np.ndarray, known: np.ndarray) -> GoalPlan:
    return GoalPlan(torch.tensor(points, dtype=torch.float32)[None], torch.tensor(known)[None])


def test_features_of_a_plan_straight_ahead():
    """A lead 10 m ahead at 5 m/s: at 8 s it is at x = 50 m."""
    time_s = np.arange(1, T_F + 1) * 0.1
    plan = _plan(np.stack([10.0 + 5.0 * time_s, np.zeros(T_F)], -1), np.ones(T_F, bool))
    goals = torch.tensor([[[60.0, 0.0], [30.0, 2.0], [0.0, -20.0]]])  # past the lead, on its path, beside
    features = plan_goal_features(goals, plan, scale_m=50.0)[0].numpy()  # (3, F)
    assert features.shape == (3, NUM_PLAN_GOAL_FEATURES)
    np.testing.assert_allclose(features[:, :2], [[10 / 50, 0.0], [-20 / 50, 2 / 50], [-50 / 50, -20 / 50]],
                               atol=1e-6)
    # nearest of the plan's points every 0.5 s (x = 12.5, 15, ..., 50 m), and that point's time
    np.testing.assert_allclose(features[:, 2], [10 / 50, 2 / 50, np.hypot(12.5, 20) / 50], atol=1e-6)
    np.testing.assert_allclose(features[:, 3], [1.0, 4.0 / 8.0, 0.5 / 8.0], atol=1e-6)
    np.testing.assert_array_equal(features[:, 4], 1.0)


def test_unknown_steps_are_skipped_and_no_plan_gives_zeros():
    points = np.stack([np.arange(1, T_F + 1, dtype=float), np.zeros(T_F)], -1)  # x = 1 .. 80 m
    known = np.arange(T_F) < 40  # known up to step 40 (x = 40 m); later steps hold junk
    points[~known] = 1e3
    goals = torch.tensor([[[45.0, 0.0]]])
    features = plan_goal_features(goals, _plan(points, known), scale_m=50.0)[0, 0].numpy()
    np.testing.assert_allclose(features, [5 / 50, 0.0, 5 / 50, 40 / 80, 1.0], atol=1e-6)
    nothing = plan_goal_features(goals, _plan(points, np.zeros(T_F, bool)), scale_m=50.0)
    assert torch.equal(nothing, torch.zeros_like(nothing))


@pytest.fixture(scope="module")
def batch():
    samples = [s for seed in (0, 1, 3) for s in reactor_samples(generate_episode(seed), FEATURES)]
    return collate(samples, FEATURES)


def _reactor(goal_plan_features: bool, seed: int = 0):
    torch.manual_seed(seed)
    config = dataclasses.replace(tiny_config(FEATURES), goal_plan_features=goal_plan_features)
    return build_model("reactor", config).eval()


def test_a_model_with_them_starts_as_the_model_without(batch, tmp_path):
    """initialise_from a checkpoint without the input: the new map is zero, so the predictions are equal;
    once the map is not zero, the plan moves the goal scores."""
    without = _reactor(False)
    save_checkpoint(tmp_path / "reactor.pt", without, "reactor", without.config, {})
    with_them = _reactor(True, seed=1)
    summary = initialise_from(with_them, tmp_path / "reactor.pt")
    assert summary["fresh_parameters"] == ["head.plan_goal.weight"]
    before = without.respond(batch)
    after = with_them.respond(batch)
    for a, b in zip(before, after):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with torch.no_grad():
        with_them.head.plan_goal.weight.normal_(0.0, 1.0)
    assert not torch.equal(with_them.respond(batch)[1], before[1])
    # the other way round is refused: a checkpoint with the input cannot start a model without it
    save_checkpoint(tmp_path / "with.pt", with_them, "reactor", with_them.config, {})
    with pytest.raises(CheckpointError, match="goal_plan_features"):
        initialise_from(_reactor(False), tmp_path / "with.pt")


def test_folded_scorer_equals_the_unfolded_one_with_them(batch):
    model = _reactor(True)
    with torch.no_grad():
        model.head.plan_goal.weight.normal_(0.0, 1.0)
    t = trim_padding(to_tensors(batch))
    with torch.inference_mode():
        context, polylines, mask = model.encoder(t)
        plan = model.head.plan_input(t)
        folded = model.head.goal_log_probs_inference(context, polylines, mask, t["goals_m"], t["goal_mask"], plan)
        unfolded = model.head.goal_log_probs(context, polylines, mask, t["goals_m"], t["goal_mask"], plan)
    valid = t["goal_mask"]
    np.testing.assert_allclose(folded[valid].numpy(), unfolded[valid].numpy(), atol=1e-4)
    assert torch.isinf(folded[~valid]).all()
    with pytest.raises(SpecError, match="plan"):
        model.head.goal_log_probs(context, polylines, mask, t["goals_m"], t["goal_mask"])


def four_scene_dataset(directory):
    """A 4-scene dataset (seed 21), half train, half val: enough for one `train reactor` epoch."""
    maker = SyntheticEpisodes()
    generate_dataset(directory, 4, 21, maker, config=maker.config(), generator_version=GENERATOR_VERSION,
                     splits=(("train", 0.5), ("val", 0.5)), progress=False)


def test_cli_train_reactor_with_them(tmp_path, capsys):
    four_scene_dataset(tmp_path / "data")
    args = ["train", "reactor", "--data", str(tmp_path / "data"), "--epochs", "1", "--workers", "1", "--quiet",
            "--max-samples", "4", "--goal-plan-features"]
    assert main(args + ["--out", str(tmp_path / "run")]) == 0
    model, meta = load_checkpoint(tmp_path / "run" / "reactor.pt", expected_kind=ModelKind.REACTOR)
    assert model.config.goal_plan_features and meta["extra"]["train_config"]["goal_plan_features"]
    assert float(model.head.plan_goal.weight.detach().abs().sum()) > 0  # one epoch moved it off zero
    assert main(["train", "conditional"] + args[2:] + ["--out", str(tmp_path / "c")]) != 0
    assert "goal_plan_features: only for the reactor kind, not conditional" in capsys.readouterr().err
    assert not (tmp_path / "c" / "conditional.pt").exists()


# ------------------------------------------------------------------------------------ speed-anchored completion

def test_speed_anchored_progress_profiles():
    """10 m/s now: a goal 80 m ahead is constant speed, 120 m ahead constant acceleration, 20 m ahead a stop at
    4 s (it would reverse otherwise); a standing car accelerates; a goal at the origin is uniform."""
    goals = torch.tensor([[[80.0, 0.0], [0.0, 120.0], [20.0, 0.0]], [[50.0, 0.0], [0.0, 0.0], [1.0, 1.0]]])
    speed = torch.tensor([10.0, 0.0])
    share = speed_anchored_progress(goals, speed, T_F, 0.1).numpy()  # (2, 3, 80)
    t = np.arange(1, T_F + 1) * 0.1
    np.testing.assert_allclose(share[0, 0], t / 8.0, atol=1e-6)
    np.testing.assert_allclose(share[0, 1] * 120.0, 10.0 * t + 0.5 * 1.25 * t**2, atol=1e-4)
    stop = np.where(t < 4.0, 10.0 * t - 0.5 * 2.5 * t**2, 20.0)
    np.testing.assert_allclose(share[0, 2] * 20.0, stop, atol=1e-4)
    assert (np.diff(share[0, 2]) >= -1e-7).all()  # never backwards
    np.testing.assert_allclose(share[1, 0] * 50.0, 0.5 * (100.0 / 64.0) * t**2, atol=1e-4)
    np.testing.assert_allclose(share[1, 1], t / 8.0, atol=1e-6)
    np.testing.assert_allclose(share[:, :, -1], 1.0, atol=1e-5)  # every profile ends at its goal


def test_the_speed_anchored_head_starts_each_mode_at_the_current_speed(batch):
    """With the residual zeroed the completed trajectories are the prior: the first step moves about
    speed x dt, where uniform progress jumps to goal / T_f."""
    model = _reactor(True)
    model = build_model("reactor", dataclasses.replace(model.config, speed_anchored_completion=True)).eval()
    with torch.no_grad():
        model.head.completion[-1].weight.zero_()
        model.head.completion[-1].bias.zero_()
    trajectories, _, _ = model.respond(batch)
    first_step = torch.linalg.vector_norm(trajectories[:, :, 0], dim=-1)  # (B, N)
    speed = torch.tensor(batch.speed_mps)[:, None]
    goal = torch.linalg.vector_norm(trajectories[:, :, -1], dim=-1)  # (B, N)
    # s(0.1 s) = v0 dt + a dt^2 / 2, with |a| <= 2 max(L, v0 T) / T^2: within a few cm of v0 dt
    bound = 0.5 * 0.01 * 2.0 * torch.maximum(goal, speed * 8.0) / 64.0 + 1e-3
    braking = goal < 0.5 * speed * 8.0  # stops within the horizon: decelerates from v0 harder
    assert (((first_step - speed * 0.1).abs() <= bound) | braking).all()
    t = model._tensors(batch)
    context, _, _ = model.encoder(t)
    with pytest.raises(SpecError, match="speed_mps"):
        model.head.complete(context, trajectories[:, :, -1], model.head.plan_input(t))
