"""The checkpoints shipped in the package load, agree with each other and predict."""

from __future__ import annotations

import numpy as np
import torch

from m2i_sim.models import ModelKind, load_checkpoint
from m2i_sim.predict import M2IPredictor
from m2i_sim.predict.checkpoints import DEFAULT_CHECKPOINT_DIR
from m2i_sim.scenario.synthetic.generator import generate_episode


def test_shipped_checkpoints_are_small_and_load_as_their_kind():
    files = {kind: DEFAULT_CHECKPOINT_DIR / f"{kind.value}.pt" for kind in ModelKind}
    assert sum(path.stat().st_size for path in files.values()) <= 25 * 2**20
    for kind, path in files.items():
        _, meta = load_checkpoint(path, expected_kind=kind)
        assert "feature_config" in meta["extra"]


def test_shipped_m2i_predicts_a_normalised_joint_distribution():
    torch.set_num_threads(1)
    predictor = M2IPredictor.from_checkpoints()
    scene = generate_episode(4242)
    joint = predictor.predict_pair(scene)
    assert joint.trajectories.shape == (6, 2, 80, 2)
    np.testing.assert_allclose(np.exp(joint.log_probs).sum(), 1.0, atol=1e-5)
    # Predictions start near the agents' current positions (the scene frame, not an agent frame).
    now = scene.tracks.xy_m[joint.agents, scene.current_index]  # (2, 2)
    first_step = joint.trajectories[:, :, 0]  # (6, 2, 2)
    assert np.linalg.norm(first_step - now[None], axis=-1).max() < 5.0
