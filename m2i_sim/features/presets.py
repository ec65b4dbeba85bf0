"""The named presets of every config, in one table (as nanoGPT keeps its presets in one place).

  `cpu` (the default everywhere): each config's own defaults, sized so that `m2i-sim train-all`
    (4000 scenes, four models) finishes in well under an hour on a 2-core machine: a 64x64 raster
    at 2 m/px, a small CNN, 8 epochs with the learning rate x0.3 every 3.
  `paper`: M2I / DenseTNT sizes and the released M2I schedule: a 224x224 raster at 1 m/px with one
    channel per history step (+ one per influencer future step), hidden 128, 3 subgraph layers, a
    VGG16-shaped backbone, 30 epochs with the learning rate x0.3 every 5.

A preset holds, for each config, the fields it sets over that config's defaults. Every config takes
a preset the same way (`NamedPresets`): `Config.preset(name, **fields)`, or `Config.cpu(**fields)`
and `Config.paper(**fields)`: the preset's fields, then `fields` over them. The table lives in the
lowest layer that has a config, so that models/ and training/ may import it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, TypeVar

from m2i_sim.errors import SpecError
from m2i_sim.scenario.types import CURRENT_INDEX, NUM_FUTURE_STEPS

_Config = TypeVar("_Config", bound="NamedPresets")


@dataclasses.dataclass(frozen=True)
class Preset:
    """The fields one preset sets, per config (over each config's defaults); read-only mappings.

    Fields:
      features: `FeatureConfig` fields.
      model: `ModelConfig` fields.
      train: `TrainConfig` fields.
    """

    features: Mapping[str, Any]
    model: Mapping[str, Any]
    train: Mapping[str, Any]

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            object.__setattr__(self, field.name, MappingProxyType(dict(getattr(self, field.name))))


PRESETS: Mapping[str, Preset] = MappingProxyType({
    "cpu": Preset(features={}, model={}, train={}),
    "paper": Preset(
        features=dict(radius_m=100.0, max_polylines=256, max_vectors=20, road_vector_length_m=5.0,
                      raster_size_px=224, raster_resolution_m=1.0,
                      raster_history_groups=CURRENT_INDEX + 1,  # one channel per history step (11)
                      raster_influencer_groups=NUM_FUTURE_STEPS,  # one channel per future step (80)
                      goal_spacing_m=1.0, goal_radius_m=200.0, goal_behind_m=10.0, max_goals=4000),
        model=dict(hidden=128, subgraph_layers=3, attention_layers=1, attention_heads=2,
                   raster_backbone="vgg16", raster_size_px=224),
        train=dict(epochs=30, lr_decay_every_epochs=5),  # batch 64, Adam 1e-3: the defaults
    ),
})


def preset_named(name: str) -> Preset:
    """The preset called `name`; any other name is a `SpecError` naming the choices."""
    if not isinstance(name, str) or name not in PRESETS:
        raise SpecError(f"preset: expected one of {', '.join(PRESETS)}, got {name!r}")
    return PRESETS[name]


class NamedPresets:
    """Mixin of a config dataclass: the presets of `PRESETS`, one signature for all configs.

    A subclass says which part of a `Preset` is its own (`preset_fields`)."""

    @classmethod
    def preset_fields(cls, preset: Preset) -> Mapping[str, Any]:
        """The fields of `preset` this config takes."""
        raise NotImplementedError

    @classmethod
    def preset(cls: type[_Config], name: str, **fields: Any) -> _Config:
        """The preset called `name`, with `fields` over its values."""
        return cls(**{**cls.preset_fields(preset_named(name)), **fields})

    @classmethod
    def cpu(cls: type[_Config], **fields: Any) -> _Config:
        """The default preset (this config's defaults), with `fields` over them."""
        return cls.preset("cpu", **fields)

    @classmethod
    def paper(cls: type[_Config], **fields: Any) -> _Config:
        """The paper's sizes, with `fields` over them."""
        return cls.preset("paper", **fields)
