"""Torch models: VectorNet + raster context encoder, relation head, DenseTNT head, checkpoints.

    config = ModelConfig.cpu(vector_channels=C, raster_channels=R)
    model = TrajectoryPredictor(config)
    loss, metrics = model.loss(feature_batch)
    trajectories, log_probs = model.predict(feature_batch)  # (B, N, T_f, 2), (B, N)
    save_checkpoint("m.pt", model, ModelKind.MARGINAL, config, {"epoch": 3})
    model, meta = load_checkpoint("m.pt", expected_kind=ModelKind.MARGINAL)
"""

from m2i_sim.models.checkpoint import (FORMAT_VERSION, ModelKind, build_model, load_checkpoint,
                                       save_checkpoint)
from m2i_sim.models.config import ModelConfig
from m2i_sim.models.dense_tnt import nms_radius_m, select_goals_nms
from m2i_sim.models.predictors import RelationPredictor, TrajectoryPredictor, check_batch, to_tensors
from m2i_sim.models.reactor import ReactorPredictor

__all__ = [
    "FORMAT_VERSION", "ModelConfig", "ModelKind", "ReactorPredictor", "RelationPredictor", "TrajectoryPredictor", "build_model",
    "check_batch", "load_checkpoint", "nms_radius_m", "save_checkpoint", "select_goals_nms", "to_tensors",
]
