"""Training settings, and the feature config as a plain dict (so a checkpoint can rebuild it).

Two presets, as everywhere in the project (their table: `features.presets`):
  `cpu` (the default): sized so that `m2i-sim train-all` (4000 scenes, four models) finishes in
    well under an hour on a 2-core machine: 8 epochs, learning rate x0.3 every 3 epochs
    (measured rates and the estimate: benchmarks/bench_training.py).
  `paper`: the released M2I schedule: 30 epochs, x0.3 every 5 epochs (the paper's text says
    "decayed by 30%", its code multiplies by 0.3; we follow the code).
Both: Adam, lr 1e-3, batch 64.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from m2i_sim.config_dict import dataclass_kwargs
from m2i_sim.errors import SpecError
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.presets import PRESETS, NamedPresets, Preset

__all__ = ["PRESETS", "TrainConfig", "feature_config_from_dict", "feature_config_to_dict"]


@dataclasses.dataclass(frozen=True)
class TrainConfig(NamedPresets):
    """One training run's schedule and data-loading settings.

    Presets: `TrainConfig.cpu(...)` (these defaults), `TrainConfig.paper(...)`, `TrainConfig.preset(name, ...)`.

    Fields:
      epochs: passes over the training samples.
      batch_size: samples per optimiser step (the global batch under DistributedDataParallel:
        each of W ranks takes ceil(batch_size / W) per step).
      lr: Adam's initial learning rate.
      lr_decay_every_epochs: StepLR step size, in epochs.
      lr_decay_factor: StepLR gamma (the released M2I code: 0.3).
      seed: seeds model initialisation (torch) and the per-epoch shuffle (numpy, seed + epoch).
      num_workers: processes building feature samples (1: in this process).
      max_samples: keep only the first N training samples (None: all); validation keeps at most
        max(1, N // 4). For smoke tests and benchmarks.
      relation_both_orders: relation kind only: each labelled pair in both orders, (a, b) and (b, a) with
        the label swapped, for training and validation (twice the samples from the same scenes).
      relation_pair_features: relation kind only: the samples carry the pair's hand-made geometry
        (`FeatureConfig.relation_pair_features`) and the model reads it (`ModelConfig.relation_pair_features`).
      goal_plan_features: reactor kind only: every goal candidate reads where it lies relative to the other
        agent's plan (`ModelConfig.goal_plan_features`, `models.dense_tnt.plan_goal_features`).
      signal_features: the samples' raster has the signal channel (`FeatureConfig.signal_raster`: the stop points
        of the signals red or amber now), which the model reads as one more raster channel; a run started from a
        checkpoint without it (`init_from`) starts that channel's weights at zero.
      speed_anchored_completion: reactor kind only: trajectories are completed from the agent's current speed
        (`ModelConfig.speed_anchored_completion`, `models.dense_tnt.speed_anchored_progress`).
      goal_conflict_weight: reactor kind only: the weight of the loss term that teaches the goal scorer to keep
        its probability off goals whose trajectories run into the plan (`models.reactor.ReactorPredictor`);
        0: no such term.
      relation_future_weight: relation kind only: the weight of the relation model's auxiliary loss, both agents'
        positions at 1 .. 8 s regressed from its head (`ModelConfig.relation_future_weight`; the samples then carry
        the other agent's future, `FeatureConfig.relation_other_future`); 0: none.
    """

    epochs: int = 8
    batch_size: int = 64
    lr: float = 1e-3
    lr_decay_every_epochs: int = 3
    lr_decay_factor: float = 0.3
    seed: int = 0
    num_workers: int = 2
    max_samples: int | None = None
    relation_both_orders: bool = False
    relation_pair_features: bool = False
    goal_plan_features: bool = False
    speed_anchored_completion: bool = False
    signal_features: bool = False
    goal_conflict_weight: float = 0.0
    relation_future_weight: float = 0.0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "lr_decay_every_epochs", "num_workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SpecError(f"TrainConfig.{name}: expected a positive int, got {value!r}")
        for flag in _OPTIONAL_FLAGS:
            if not isinstance(getattr(self, flag), bool):
                raise SpecError(f"TrainConfig.{flag}: expected a bool, got {getattr(self, flag)!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise SpecError(f"TrainConfig.seed: expected an int, got {self.seed!r}")
        if not (isinstance(self.lr, (int, float)) and self.lr > 0):
            raise SpecError(f"TrainConfig.lr: expected > 0, got {self.lr!r}")
        if not (isinstance(self.lr_decay_factor, (int, float)) and 0 < self.lr_decay_factor <= 1):
            raise SpecError(f"TrainConfig.lr_decay_factor: expected in (0, 1], got {self.lr_decay_factor!r}")
        for name in ("goal_conflict_weight", "relation_future_weight"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and value >= 0):
                raise SpecError(f"TrainConfig.{name}: expected a number >= 0, got {value!r}")
        if self.max_samples is not None and (isinstance(self.max_samples, bool)
                                             or not isinstance(self.max_samples, int) or self.max_samples < 1):
            raise SpecError(f"TrainConfig.max_samples: expected None or a positive int, got {self.max_samples!r}")

    @classmethod
    def preset_fields(cls, preset: Preset) -> Mapping[str, Any]:
        return preset.train

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Any) -> TrainConfig:
        """Inverse of `to_dict`: every field must be present (but the `_OPTIONAL_FIELDS`, their defaults in runs
        saved before they existed), none unknown."""
        required = [f.name for f in dataclasses.fields(cls) if f.name not in _OPTIONAL_FIELDS]
        return cls(**dataclass_kwargs(cls, data, required=required))

    def differences(self, other: TrainConfig, ignore: tuple[str, ...] = ()) -> list[str]:
        return [f.name for f in dataclasses.fields(self)
                if f.name not in ignore and getattr(self, f.name) != getattr(other, f.name)]


_OPTIONAL_FLAGS = ("relation_both_orders", "relation_pair_features", "goal_plan_features",
                   "speed_anchored_completion", "signal_features")  # TrainConfig flags added later
# every TrainConfig field added later
_OPTIONAL_FIELDS = (*_OPTIONAL_FLAGS, "goal_conflict_weight", "relation_future_weight")
# FeatureConfig fields added later, with the value that reproduces the features of checkpoints saved before them
_LEGACY_FEATURE_VALUES: dict[str, Any] = {"relation_pair_features": False, "relation_other_future": False,
                                          "goal_min_reach_m": 0.0, "signal_raster": False}
_OPTIONAL_FEATURE_FIELDS = tuple(_LEGACY_FEATURE_VALUES)


def feature_config_to_dict(config: FeatureConfig) -> dict[str, Any]:
    """Every `FeatureConfig` field as plain types (what a checkpoint's extra["feature_config"] holds); the
    `_OPTIONAL_FEATURE_FIELDS` only where they differ from their legacy value, so that a run with them at
    those values writes (and resumes from) the same dict as before they existed."""
    out = dataclasses.asdict(config)
    for name, legacy in _LEGACY_FEATURE_VALUES.items():
        if out[name] == legacy and type(out[name]) is type(legacy):
            del out[name]
    return out


def feature_config_from_dict(data: Any) -> FeatureConfig:
    """Inverse of `feature_config_to_dict`: every field must be present (but `_OPTIONAL_FEATURE_FIELDS`,
    which checkpoints saved before them lack: their legacy values, the features those checkpoints were
    trained on); an unknown, missing or invalid field is a `SpecError` naming it."""
    values = dataclass_kwargs(FeatureConfig, data, required=[f.name for f in dataclasses.fields(FeatureConfig)
                                                             if f.name not in _OPTIONAL_FEATURE_FIELDS])
    values = {**_LEGACY_FEATURE_VALUES, **values}
    for field in dataclasses.fields(FeatureConfig):
        value, default = values[field.name], field.default
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not ok:
            raise SpecError(f"FeatureConfig.{field.name}: expected a {type(default).__name__}, got {value!r}")
    return FeatureConfig(**values)
