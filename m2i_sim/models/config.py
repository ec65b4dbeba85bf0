"""Model sizes and head settings: one frozen config shared by the relation, marginal and conditional models.

The conditional predictor is the marginal predictor with a different config: the influencer's
future is already in the features (an extra polyline inside `vectors`, extra raster channels), so
its config simply has more `raster_channels`. A checkpoint stores this config as a plain dict.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from m2i_sim.config_dict import dataclass_kwargs, fields_without_default
from m2i_sim.errors import SpecError
from m2i_sim.features.presets import NamedPresets, Preset

RASTER_BACKBONES = ("small", "vgg16")


@dataclasses.dataclass(frozen=True)
class ModelConfig(NamedPresets):
    """Sizes of the context encoder and the heads.

    Take `vector_channels` and `raster_channels` from the feature config (they are C and R of
    `FeatureBatch`); the rest are model choices. Presets (`features.presets`):
    `ModelConfig.cpu(vector_channels=C, raster_channels=R, ...)` (these defaults: trains on a 2-core CPU
    in minutes; a 64x64 raster and a small CNN), `ModelConfig.paper(...)` (hidden 128, 3 subgraph
    layers, a VGG16-shaped backbone on a 224x224 raster), `ModelConfig.preset(name, ...)`.
    """

    # --- inputs (from the feature config) ---
    vector_channels: int  # C: channels of one polyline vector
    raster_channels: int  # R: raster channels (the conditional model has the influencer's future ones too)
    raster_size_px: int = 64  # H = W of the raster the features produce; checked on every batch
    future_steps: int = 80  # T_f: 8 s at 10 Hz
    dt_s: float = 0.1  # future step length; only used by the constant-velocity fallback goal
    # --- context encoder ---
    hidden: int = 64  # width of every embedding (paper: 128)
    subgraph_layers: int = 2  # per-vector MLP + max-pool rounds inside a polyline (paper: 3)
    attention_layers: int = 1  # global self-attention blocks over polylines
    attention_heads: int = 2  # hidden must divide by it
    raster_backbone: str = "small"  # "small": a few strided convs; "vgg16": VGG16-shaped, from scratch
    raster_widths: tuple[int, ...] = (16, 32, 64, 64)  # channels of the "small" backbone's stride-2 convs
    dropout: float = 0.0  # none in the paper; kept as a field so a sweep can try it
    # --- heads ---
    goal_scale_m: float = 50.0  # goal coordinates are divided by this before the goal MLP (O(1) inputs)
    relation_hidden: int = 128  # the relation head's one MLP layer (paper: 128)
    # the relation head also reads an embedding of `FeatureBatch.pair_features` (the features must come
    # from a FeatureConfig with relation_pair_features); off in every checkpoint saved before it existed
    relation_pair_features: bool = False
    # weight of the relation model's auxiliary loss: regress both agents' positions at 1 .. 8 s from the head's hidden
    # layer (`predictors.RelationPredictor`; the features must come from a FeatureConfig with
    # relation_other_future); 0: no such head (every checkpoint saved before it existed)
    relation_future_weight: float = 0.0
    # every goal candidate also reads where it lies relative to the other agent's plan
    # (`dense_tnt.plan_goal_features`; the plan-aware reactor's option); off in every checkpoint saved before it
    goal_plan_features: bool = False
    # the completion's prior from the origin to a goal: False, uniform progress along the straight line (constant
    # speed from t = 0, DenseTNT's); True, constant acceleration from the agent's current speed
    # (`dense_tnt.speed_anchored_progress`), so the residual need not undo a jump in speed at t = 0
    speed_anchored_completion: bool = False
    num_modes: int = 6  # N trajectory samples per agent (paper: 6)
    # NMS radius at the reference speed. 8 s futures are uncertain mostly along the lane, so the six
    # goals must spread far along it: on the synthetic validation split, minFDE@8s of the trained
    # marginal model falls from 11.7 m (radius 2 m, max scale 2) to 5.6 m (10 m, max scale 3).
    nms_radius_m: float = 10.0
    nms_reference_speed_mps: float = 10.0  # radius = nms_radius_m * clip(speed / this, min, max)
    nms_min_scale: float = 0.5  # a stopped car's goals may be closer together ...
    nms_max_scale: float = 3.0  # ... a fast car's goals must be further apart

    def __post_init__(self) -> None:
        positive = ("vector_channels", "raster_channels", "raster_size_px", "future_steps", "hidden",
                    "subgraph_layers", "attention_heads", "relation_hidden", "num_modes")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise SpecError(f"ModelConfig.{name}: expected a positive int, got {value!r}")
        if not isinstance(self.attention_layers, int) or self.attention_layers < 0:
            raise SpecError(f"ModelConfig.attention_layers: expected an int >= 0, got {self.attention_layers!r}")
        if self.hidden % self.attention_heads:
            raise SpecError(f"ModelConfig.attention_heads: hidden {self.hidden} does not divide by "
                            f"{self.attention_heads} heads")
        for flag in ("relation_pair_features", "goal_plan_features", "speed_anchored_completion"):
            if not isinstance(getattr(self, flag), bool):
                raise SpecError(f"ModelConfig.{flag}: expected a bool, got {getattr(self, flag)!r}")
        if isinstance(self.relation_future_weight, bool) or not (
                isinstance(self.relation_future_weight, (int, float)) and self.relation_future_weight >= 0):
            raise SpecError(f"ModelConfig.relation_future_weight: expected a number >= 0, got "
                            f"{self.relation_future_weight!r}")
        if self.raster_backbone not in RASTER_BACKBONES:
            raise SpecError(f"ModelConfig.raster_backbone: expected one of {RASTER_BACKBONES}, "
                            f"got {self.raster_backbone!r}")
        if not self.raster_widths or any(not isinstance(w, int) or w <= 0 for w in self.raster_widths):
            raise SpecError(f"ModelConfig.raster_widths: expected positive ints, got {self.raster_widths!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise SpecError(f"ModelConfig.dropout: expected 0 <= p < 1, got {self.dropout}")
        for name in ("dt_s", "goal_scale_m", "nms_radius_m", "nms_reference_speed_mps", "nms_min_scale",
                     "nms_max_scale"):
            if not getattr(self, name) > 0:
                raise SpecError(f"ModelConfig.{name}: expected > 0, got {getattr(self, name)}")
        if self.nms_min_scale > self.nms_max_scale:
            raise SpecError(f"ModelConfig.nms_min_scale: {self.nms_min_scale} > nms_max_scale "
                            f"{self.nms_max_scale}")

    @classmethod
    def preset_fields(cls, preset: Preset) -> Mapping[str, Any]:
        return preset.model

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (ints, floats, strings, lists): loadable with `torch.load(weights_only=True)`."""
        out = dataclasses.asdict(self)
        out["raster_widths"] = list(self.raster_widths)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of `to_dict`; an unknown or missing field is a `SpecError` naming it."""
        values = dataclass_kwargs(cls, data, required=fields_without_default(cls))
        if "raster_widths" in values:
            values["raster_widths"] = tuple(values["raster_widths"])
        return cls(**values)

    def differences(self, other: ModelConfig) -> list[str]:
        """Names of the fields whose values differ (empty when equal)."""
        return [f.name for f in dataclasses.fields(self) if getattr(self, f.name) != getattr(other, f.name)]
