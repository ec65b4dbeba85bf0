"""Models: shapes, masking, goal scoring and NMS, overfitting a tiny batch, checkpoints and their errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from m2i_sim.errors import CheckpointError, SpecError
from m2i_sim.features.batch import FeatureBatch
from m2i_sim.models import (FORMAT_VERSION, ModelConfig, ModelKind, RelationPredictor, TrajectoryPredictor,
                            load_checkpoint, nms_radius_m, save_checkpoint, select_goals_nms, to_tensors)


B, P, V, C, G, R, S = 3, 6, 5, 8, 20, 3, 16


def small_config(raster_channels: int = R, **overrides) -> ModelConfig:
    sizes = dict(hidden=32, raster_size_px=S, raster_widths=(8, 16))
    sizes.update(overrides)
    return ModelConfig.cpu(vector_channels=C, raster_channels=raster_channels, **sizes)


def random_batch(seed: int = 0, raster_channels: int = R, batch: int = B) -> FeatureBatch:
    """A valid padded batch: ragged polylines, padded polylines and goals, unknown labels."""
    rng = np.random.default_rng(seed)
    T = 80
    vector_mask = np.zeros((batch, P, V), bool)
    polyline_mask = np.zeros((batch, P), bool)
    goal_mask = np.zeros((batch, G), bool)
    for b in range(batch):
        n_poly = rng.integers(2, P)  # at least the target and one more, always some padding
        polyline_mask[b, :n_poly] = True
        for p in range(n_poly):
            vector_mask[b, p, :rng.integers(1, V + 1)] = True
        goal_mask[b, :rng.integers(G // 2, G)] = True
    vectors = rng.normal(size=(batch, P, V, C)).astype(np.float32) * vector_mask[..., None]
    goals = rng.uniform(-5, 40, size=(batch, G, 2)).astype(np.float32) * goal_mask[..., None]
    goal_target = np.array([rng.integers(0, goal_mask[b].sum()) for b in range(batch)], np.int64)
    goal_target[-1] = -1  # one sample without a known goal
    end = goals[np.arange(batch), np.maximum(goal_target, 0)]
    future = (np.linspace(0, 1, T)[None, :, None] * end[:, None, :]).astype(np.float32)
    future_valid = np.ones((batch, T), bool)
    future_valid[0, 60:] = False
    relation = rng.integers(0, 3, size=batch).astype(np.int64)
    relation[-1] = -1
    return FeatureBatch(
        vectors=vectors, vector_mask=vector_mask, polyline_mask=polyline_mask,
        raster=rng.uniform(0, 1, size=(batch, raster_channels, S, S)).astype(np.float32),
        goals_m=goals, goal_mask=goal_mask, speed_mps=rng.uniform(0, 15, batch).astype(np.float32),
        future_m=future, future_valid=future_valid, goal_target=goal_target, relation_label=relation,
        influencer_future_m=np.zeros((batch, T, 2), np.float32), has_influencer=np.zeros(batch, bool))


def models(config: ModelConfig, seed: int = 0):
    torch.manual_seed(seed)
    return RelationPredictor(config).eval(), TrajectoryPredictor(config).eval()


def test_forward_shapes():
    config = small_config()
    relation, trajectory = models(config)
    batch = random_batch()
    assert relation(batch).shape == (B, 3)
    assert relation.predict(batch).shape == (B, 3)
    assert trajectory.goal_log_probs(batch).shape == (B, G)
    trajectories, log_probs = trajectory.predict(batch)
    assert trajectories.shape == (B, config.num_modes, config.future_steps, 2)
    assert log_probs.shape == (B, config.num_modes)
    assert torch.isfinite(trajectories).all()
    for model in (relation, trajectory):
        loss, metrics = model.loss(batch)
        assert loss.ndim == 0 and torch.isfinite(loss) and metrics["loss"] == pytest.approx(float(loss.detach()))
    t = to_tensors(batch)
    assert t["vectors"].dtype == torch.float32 and t["goal_mask"].dtype == torch.bool
    assert t["goal_target"].dtype == torch.int64


def test_padding_never_changes_the_output():
    relation, trajectory = models(small_config())
    batch = random_batch(1)
    rng = np.random.default_rng(5)
    junk = rng.normal(scale=1e3, size=batch.vectors.shape)
    junk[0, -1] = np.nan  # padding may hold anything, NaN included ("masked, not zero")
    noisy = dataclasses.replace(
        batch,
        vectors=np.where(batch.vector_mask[..., None], batch.vectors, junk).astype(np.float32),
        goals_m=np.where(batch.goal_mask[..., None], batch.goals_m,
                         rng.normal(scale=1e3, size=batch.goals_m.shape)).astype(np.float32))
    assert not np.array_equal(noisy.vectors, batch.vectors)
    torch.testing.assert_close(relation(noisy), relation(batch), rtol=0, atol=0)
    torch.testing.assert_close(trajectory.goal_log_probs(noisy), trajectory.goal_log_probs(batch), rtol=0, atol=0)
    for a, b in zip(trajectory.predict(noisy), trajectory.predict(batch)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_goal_log_probs_normalised_over_valid_candidates():
    _, trajectory = models(small_config())
    batch = random_batch(2)
    log_probs = trajectory.goal_log_probs(batch)
    mask = torch.from_numpy(batch.goal_mask)
    assert torch.isneginf(log_probs[~mask]).all()
    assert torch.isfinite(log_probs[mask]).all()
    torch.testing.assert_close(log_probs.exp().sum(dim=1), torch.ones(B))
    _, mode_log_probs = trajectory.predict(batch)
    torch.testing.assert_close(mode_log_probs.exp().sum(dim=1), torch.ones(B))


def test_nms_keeps_goals_radius_apart_and_scales_with_speed():
    config = dataclasses.replace(small_config(), nms_radius_m=2.0, nms_max_scale=2.0)  # 2 m at 10 m/s, scale in [0.5, 2]
    goals = torch.stack([torch.arange(30.0), torch.zeros(30)], dim=-1)[None].repeat(3, 1, 1)  # (3, 30, 2), 1 m apart
    scores = -torch.arange(30.0)[None].repeat(3, 1)  # best first
    mask = torch.ones(3, 30, dtype=torch.bool)
    speed = torch.tensor([0.0, 10.0, 40.0])
    radius = nms_radius_m(speed, config)
    torch.testing.assert_close(radius, torch.tensor([1.0, 2.0, 4.0]))
    index, picked = select_goals_nms(goals, scores, mask, radius, num_modes=6)
    assert index[0].tolist() == [0, 1, 2, 3, 4, 5]
    assert index[1].tolist() == [0, 2, 4, 6, 8, 10]
    assert index[2].tolist() == [0, 4, 8, 12, 16, 20]
    for b in range(3):
        chosen = goals[b, index[b]]
        distance = torch.cdist(chosen, chosen) + torch.eye(6) * 1e9
        assert distance.min() >= radius[b] - 1e-6
    torch.testing.assert_close(picked, scores.gather(1, index))


def test_nms_fills_slots_when_candidates_run_out():
    goals = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [10.0, 0.0], [99.0, 0.0]]])
    scores = torch.tensor([[0.0, -1.0, -2.0, 5.0]])
    mask = torch.tensor([[True, True, True, False]])  # the best-scoring candidate is padding
    index, picked = select_goals_nms(goals, scores, mask, torch.tensor([2.0]), num_modes=6)
    assert index[0, :3].tolist() == [0, 2, 1]  # NMS picks 0 and 2, then 1 fills a slot
    assert torch.isneginf(picked[0, 3:]).all() and torch.isfinite(picked[0, :3]).all()


def test_predict_without_goal_candidates_falls_back_to_constant_velocity():
    config = small_config()
    _, trajectory = models(config)
    batch = random_batch(3)
    batch = dataclasses.replace(batch, goal_mask=np.zeros_like(batch.goal_mask),
                                goal_target=np.full(B, -1, np.int64))
    trajectories, log_probs = trajectory.predict(batch)
    assert torch.isfinite(trajectories).all()
    torch.testing.assert_close(log_probs.exp().sum(dim=1), torch.ones(B))
    assert torch.isfinite(trajectory.loss(batch)[0])


@pytest.mark.parametrize("cls", [RelationPredictor, TrajectoryPredictor])
def test_loss_decreases_when_overfitting_a_tiny_batch(cls):
    torch.manual_seed(0)
    model = cls(small_config()).train()
    t = to_tensors(random_batch(4))
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss, _ = model.loss(t)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


def test_bad_batch_names_the_field():
    _, trajectory = models(small_config())
    batch = random_batch()
    with pytest.raises(SpecError, match="vectors"):
        trajectory.predict(dataclasses.replace(batch, vectors=batch.vectors[..., :-1]))
    with pytest.raises(SpecError, match="raster"):
        trajectory.predict(random_batch(raster_channels=R + 2))
    bad_target = batch.goal_target.copy()
    bad_target[0] = G - 1  # a padded candidate (every sample has some padding at the end)
    with pytest.raises(SpecError, match="goal_target"):
        trajectory.loss(dataclasses.replace(batch, goal_target=bad_target))


@pytest.mark.parametrize("kind", [ModelKind.RELATION, ModelKind.MARGINAL])
def test_checkpoint_round_trip_gives_identical_outputs(tmp_path, kind):
    config = small_config()
    relation, trajectory = models(config, seed=3)
    model = relation if kind is ModelKind.RELATION else trajectory
    path = save_checkpoint(tmp_path / "m.pt", model, kind, config, {"epoch": 7, "metrics": {"ade": 1.5}})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]  # no temporary file left behind
    loaded, meta = load_checkpoint(path, expected_kind=kind, expected_config=config)
    assert meta["kind"] is kind and meta["config"] == config and meta["extra"]["epoch"] == 7
    assert meta["format_version"] == FORMAT_VERSION
    batch = random_batch(6)
    if kind is ModelKind.RELATION:
        torch.testing.assert_close(loaded(batch), model(batch), rtol=0, atol=0)
    else:
        for a, b in zip(loaded.predict(batch), model.predict(batch)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def _rewrite(path, **changes):
    payload = torch.load(path, weights_only=True)
    for key, value in changes.items():
        if value is None:
            del payload[key]
        else:
            payload[key] = value
    torch.save(payload, path)


@pytest.fixture
def saved(tmp_path):
    config = small_config()
    _, trajectory = models(config)
    return save_checkpoint(tmp_path / "marginal.pt", trajectory, ModelKind.MARGINAL, config), config


def test_checkpoint_truncated(saved):
    path, _ = saved
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="marginal.pt.*(truncated|damaged)"):
        load_checkpoint(path)


def test_checkpoint_garbage_bytes(tmp_path):
    path = tmp_path / "garbage.pt"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError, match="garbage.pt.*not a readable torch checkpoint"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.pt")


def test_checkpoint_wrong_version(saved):
    path, _ = saved
    _rewrite(path, format_version=FORMAT_VERSION + 1)
    with pytest.raises(CheckpointError, match=f"format version {FORMAT_VERSION + 1}"):
        load_checkpoint(path)


def test_checkpoint_missing_key(saved):
    path, _ = saved
    _rewrite(path, state_dict=None)
    with pytest.raises(CheckpointError, match="missing key.*state_dict"):
        load_checkpoint(path)


def test_checkpoint_wrong_kind(saved):
    path, _ = saved
    with pytest.raises(CheckpointError, match="holds a 'marginal' model, expected 'relation'"):
        load_checkpoint(path, expected_kind=ModelKind.RELATION)
    _rewrite(path, kind="planner")
    with pytest.raises(CheckpointError, match="unknown model kind 'planner'"):
        load_checkpoint(path)


def test_checkpoint_config_mismatch_names_the_field(saved):
    path, config = saved
    with pytest.raises(CheckpointError, match="config mismatch.*num_modes"):
        load_checkpoint(path, expected_config=dataclasses.replace(config, num_modes=3))


def test_checkpoint_shape_mismatch_names_the_parameter(saved):
    path, _ = saved
    payload = torch.load(path, weights_only=True)
    name = "head.goal_scorer.2.weight"
    payload["state_dict"][name] = torch.zeros(2, 7)
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=f"parameter '{name}' has shape"):
        load_checkpoint(path)


def test_conditional_model_loads_only_as_conditional(tmp_path):
    marginal_config = small_config()
    conditional_config = small_config(raster_channels=R + 4)  # + the influencer-future channels
    torch.manual_seed(0)
    model = TrajectoryPredictor(conditional_config).eval()
    path = save_checkpoint(tmp_path / "cond.pt", model, "conditional", conditional_config)
    with pytest.raises(CheckpointError, match="expected 'marginal'"):
        load_checkpoint(path, expected_kind=ModelKind.MARGINAL)
    with pytest.raises(CheckpointError, match="raster_channels"):
        load_checkpoint(path, expected_config=marginal_config)
    loaded, meta = load_checkpoint(path, expected_kind="conditional", expected_config=conditional_config)
    assert meta["kind"] is ModelKind.CONDITIONAL
    batch = random_batch(raster_channels=R + 4)
    torch.testing.assert_close(loaded.predict(batch)[0], model.predict(batch)[0], rtol=0, atol=0)
    with pytest.raises(CheckpointError, match="needs a RelationPredictor"):
        save_checkpoint(tmp_path / "x.pt", model, ModelKind.RELATION, conditional_config)


def test_checkpoint_extra_must_be_plain(tmp_path):
    config = small_config()
    _, trajectory = models(config)
    with pytest.raises(CheckpointError, match=r"extra\['where'\].*PosixPath"):
        save_checkpoint(tmp_path / "m.pt", trajectory, ModelKind.MARGINAL, config, {"where": tmp_path})
    assert not list(tmp_path.iterdir())


def test_presets():
    inputs = dict(vector_channels=C, raster_channels=60)
    cpu, paper = ModelConfig.cpu(**inputs), ModelConfig.paper(**inputs)
    assert ModelConfig.preset("paper", **inputs) == paper and ModelConfig.preset("cpu", **inputs) == cpu
    assert cpu.num_modes == paper.num_modes == 6 and cpu.future_steps == paper.future_steps == 80
    assert paper.hidden == 128 and paper.subgraph_layers == 3 and paper.raster_size_px == 224
    assert paper.raster_backbone == "vgg16" and cpu.dropout == paper.dropout == 0.0
    assert ModelConfig.from_dict(paper.to_dict()) == paper
    with pytest.raises(SpecError, match="attention_heads"):
        ModelConfig.cpu(vector_channels=C, raster_channels=60, hidden=65, attention_heads=2)
    torch.manual_seed(0)
    vgg = TrajectoryPredictor(dataclasses.replace(paper, raster_size_px=32)).eval()
    n_conv = sum(isinstance(m, torch.nn.Conv2d) for m in vgg.encoder.raster.backbone)
    assert n_conv == 13
    batch = random_batch(raster_channels=60, batch=1)
    batch = dataclasses.replace(batch, raster=np.zeros((1, 60, 32, 32), np.float32))
    trajectories, _ = vgg.predict(batch)
    assert trajectories.shape == (1, 6, 80, 2)
