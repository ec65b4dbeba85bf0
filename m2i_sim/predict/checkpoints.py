"""Reading an M2I checkpoint directory: the three (optionally four) model files and their feature configs.

Layout of a checkpoint directory (what `m2i-sim train-all` writes):
  relation.pt, marginal.pt, conditional.pt   required (`m2i_sim.models.save_checkpoint` files)
  joint.pt                                   optional, the Baseline Joint model
  reactor.pt                                 optional, the plan-aware reactor (`m2i-sim train reactor`)
Each file's `extra["feature_config"]` holds every `FeatureConfig` field as a plain dict; the models
are only usable with features built by that config, so it is rebuilt here and checked against the
model's own config (`m2i_sim.training.config.feature_config_from_dict`). The package's shipped
checkpoints live in `DEFAULT_CHECKPOINT_DIR`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from torch import nn

from m2i_sim.errors import CheckpointError, SpecError
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.vectors import NUM_CHANNELS
from m2i_sim.models import ModelConfig, ModelKind, load_checkpoint
from m2i_sim.scenario.types import NUM_FUTURE_STEPS
from m2i_sim.training.config import feature_config_from_dict

DEFAULT_CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "checkpoints"
CHECKPOINT_FILES = {ModelKind.RELATION: "relation.pt", ModelKind.MARGINAL: "marginal.pt",
                    ModelKind.CONDITIONAL: "conditional.pt"}
JOINT_FILE = "joint.pt"
REACTOR_FILE = "reactor.pt"
HOW_TO_GET = "pass --checkpoints DIR or run `m2i-sim train-all --ship`"


def check_model_features(model_config: ModelConfig, features: FeatureConfig, where: str,
                         conditional: bool) -> None:
    """Raise `SpecError` when a model cannot read features of `features` (or the wrong conditioning)."""
    checks = (("vector_channels", model_config.vector_channels, NUM_CHANNELS),
              ("raster_channels", model_config.raster_channels, features.raster_channels),
              ("raster_size_px", model_config.raster_size_px, features.raster_size_px),
              ("future_steps", model_config.future_steps, NUM_FUTURE_STEPS),
              ("relation_pair_features", model_config.relation_pair_features, features.relation_pair_features))
    for name, model_value, feature_value in checks:
        if model_value != feature_value:
            raise SpecError(f"{where}: model config {name}={model_value} but its features give {feature_value}")
    if features.conditional != conditional:
        raise SpecError(f"{where}: feature_config.conditional is {features.conditional}, expected {conditional}")


def load_model_and_features(path: Path, kind: ModelKind, map_location: str = "cpu",
                            conditional: bool = False) -> tuple[nn.Module, FeatureConfig, dict[str, Any]]:
    """One checkpoint file -> (model in eval mode, its FeatureConfig, meta); `CheckpointError` naming the file."""
    model, meta = load_checkpoint(path, expected_kind=kind, map_location=map_location)
    extra = meta["extra"]
    if "feature_config" not in extra:
        raise CheckpointError(f"{path}: extra has no 'feature_config' (the features the model was trained on)")
    try:
        features = feature_config_from_dict(extra["feature_config"])
        check_model_features(meta["config"], features, "config", conditional)
        # the other agent's future is a training target of the relation model only: inference does not build it
        features = dataclasses.replace(features, relation_other_future=False)
    except SpecError as error:
        raise CheckpointError(f"{path}: {error}") from error
    return model, features, meta


def checkpoint_dir(path: str | Path | None) -> Path:
    """The directory to read (`DEFAULT_CHECKPOINT_DIR` for None), checked to hold the required files."""
    directory = DEFAULT_CHECKPOINT_DIR if path is None else Path(path)
    if not directory.is_dir():
        what = "the shipped checkpoint directory" if path is None else "checkpoint directory"
        raise CheckpointError(f"{directory}: {what} does not exist; {HOW_TO_GET}")
    missing = [name for name in CHECKPOINT_FILES.values() if not (directory / name).is_file()]
    if missing:
        raise CheckpointError(f"{directory}: missing {', '.join(missing)}; {HOW_TO_GET}")
    return directory
