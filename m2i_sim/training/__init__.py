"""Training: feature samples built in worker processes, one resumable loop for every model kind, DDP.

    config = TrainConfig.cpu(epochs=3)
    result = train_kind("marginal", "data/", "runs/marginal", train_config=config)
    model, meta = load_checkpoint(result.checkpoint, expected_kind="marginal")
    features = feature_config_from_dict(meta["extra"]["feature_config"])

`train_all` regenerates the default dataset and trains relation, marginal, conditional and joint.
Names are imported lazily: the sample-building worker processes import `m2i_sim.training.samples`
and must not pay for importing torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "PRESETS": "config", "TrainConfig": "config", "feature_config_from_dict": "config",
    "feature_config_to_dict": "config",
    "FitResult": "loop", "epoch_order": "loop", "evaluate": "loop", "fit": "loop",
    "KINDS": "samples", "build_samples": "samples", "collate_fn_for": "samples", "feature_config_for": "samples",
    "load_split_samples": "samples",
    "model_config_for": "train", "new_model": "train", "train_kind": "train",
    "train_all": "train_all",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'm2i_sim.training' has no attribute {name!r}")
    return getattr(importlib.import_module(f"m2i_sim.training.{_EXPORTS[name]}"), name)
