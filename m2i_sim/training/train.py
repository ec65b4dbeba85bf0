"""Train one model kind on a dataset directory: samples -> model -> `fit` (what `m2i-sim train` runs)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from m2i_sim.errors import SpecError
from m2i_sim.features import vectors
from m2i_sim.features.config import FeatureConfig
from m2i_sim.models.checkpoint import build_model, initialise_from
from m2i_sim.models.config import ModelConfig
from m2i_sim.models.joint_baseline import JointBaselinePredictor
from m2i_sim.training import distributed
from m2i_sim.training.config import TrainConfig, feature_config_from_dict, feature_config_to_dict
from m2i_sim.training.loop import FitResult, fit
from m2i_sim.training.samples import (ChainedSamples, check_kind, collate_fn_for, feature_config_for,
                                     load_split_samples)

if TYPE_CHECKING:
    from m2i_sim.scenario.dataset import Manifest, SplitRange


def model_config_for(feature_config: FeatureConfig, preset: str = "cpu", *, goal_plan_features: bool = False,
                     speed_anchored_completion: bool = False, relation_future_weight: float = 0.0) -> ModelConfig:
    """The `ModelConfig` preset whose inputs (C, R, raster size) match `feature_config`."""
    return ModelConfig.preset(preset, vector_channels=vectors.NUM_CHANNELS,
                              raster_channels=feature_config.raster_channels,
                              raster_size_px=feature_config.raster_size_px,
                              relation_pair_features=feature_config.relation_pair_features,
                              goal_plan_features=goal_plan_features,
                              speed_anchored_completion=speed_anchored_completion,
                              relation_future_weight=relation_future_weight)


def new_model(kind: str, config: ModelConfig, seed: int, goal_conflict_weight: float = 0.0) -> torch.nn.Module:
    """A freshly initialised model; the weights depend only on `seed` (global RNG state untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build_model(kind, config, goal_conflict_weight)


def _dataset_identity(data_dir: Path) -> dict[str, Any]:
    from m2i_sim.scenario.dataset import read_manifest

    manifest = read_manifest(data_dir)
    return {"seed": manifest.seed, "episodes": manifest.episodes, "generator_version": manifest.generator_version}


def _split_samples(data_dir: Path, split: str, kind: str, features: FeatureConfig, config: TrainConfig,
                   max_samples: int | None, progress: bool, feature_cache: Path | None) -> Sequence[Any]:
    """One split's samples: built into memory, or (with `feature_cache`) read from its memory-mapped cache."""
    both = config.relation_both_orders
    if feature_cache is None:
        return load_split_samples(data_dir, split, kind, features, workers=config.num_workers,
                                  max_samples=max_samples, progress=progress, relation_both_orders=both)
    from m2i_sim.training.feature_cache import cached_split_samples

    cached = cached_split_samples(data_dir, split, kind, features, feature_cache, workers=config.num_workers,
                                  progress=progress, relation_both_orders=both)
    return cached if max_samples is None else cached[:max_samples]


def _check_counterfactual_data(kind: str, data_dir: Path, extra: Sequence[Path]) -> list[Path]:
    """The counterfactual datasets, checked to hold counterfactual variants whose train split lies inside
    `data_dir`'s train split (its seeds are base scenes that train: a variant never trains where its base
    scene validates). A variant dataset made with the base's own --episodes and --seed pairs scene for scene;
    one made for the first scenes of a larger base (the same --seed, fewer --episodes) fits too, where its
    train seeds stay inside the base's."""
    from m2i_sim.scenario.dataset import read_manifest

    extra = [Path(d) for d in extra]
    if extra and kind != "reactor":
        raise SpecError(f"counterfactual_data: only for the reactor kind, not {kind}")
    base = _train_range(read_manifest(data_dir), data_dir)
    for directory in extra:
        if not directory.is_dir():
            raise SpecError(f"counterfactual_data: {directory} is not a dataset directory")
        manifest = read_manifest(directory)
        if "counterfactual_variant" not in manifest.config:
            raise SpecError(f"counterfactual_data: {directory} holds no counterfactual variants "
                            f"(make it with `m2i-sim generate --counterfactual K`)")
        train = _train_range(manifest, directory)
        if train.num_scenes and not base.first_seed <= train.first_seed <= train.end_seed <= base.end_seed:
            raise SpecError(f"counterfactual_data: {directory}'s train split holds seeds [{train.first_seed}, "
                            f"{train.end_seed}), outside {data_dir}'s train seeds [{base.first_seed}, "
                            f"{base.end_seed}); generate it with the base's --seed and --episodes")
    return extra


def _added_raster_channels(features: FeatureConfig, init_from: str | Path) -> int:
    """How many raster channels `features` has beyond those of the checkpoint a run starts from: the signal
    channel, where the run reads it and the checkpoint did not."""
    from m2i_sim.models import load_checkpoint

    _, meta = load_checkpoint(init_from)
    try:
        before = feature_config_from_dict(meta["extra"].get("feature_config"))
    except SpecError as error:
        raise SpecError(f"init_from: {init_from}: {error}") from None
    return int(features.signal_raster and not before.signal_raster)


def _train_range(manifest: Manifest, directory: Path) -> SplitRange:
    """The seed range of a dataset's train split."""
    for split in manifest.split_ranges:
        if split.name == "train":
            return split
    raise SpecError(f"data: {directory} has no train split")


def train_kind(kind: str, data_dir: str | Path, out_dir: str | Path, *, preset: str = "cpu",
               train_config: TrainConfig | None = None, resume: bool = False, progress: bool = True,
               feature_cache: str | Path | None = None,
               counterfactual_data: Sequence[str | Path] = (), init_from: str | Path | None = None) -> FitResult:
    """Build the train / val samples of `kind` from `data_dir` and train a fresh (or resumed) model into
    `out_dir` (last.pt, <kind>.pt, history.json). Under torchrun (WORLD_SIZE > 1) it trains with
    DistributedDataParallel on the gloo backend; only rank 0 writes files and shows progress.

    `feature_cache`: a directory of memory-mapped sample caches (`training.feature_cache`): the splits'
    samples are read from it, built there first when missing, instead of being built into memory; the
    cache holds whole splits (`max_samples` takes the first ones), and the run is the same either way.

    `counterfactual_data` (reactor only): datasets of counterfactual variants of `data_dir`'s scenes whose
    train splits are added to the training samples (validation stays on `data_dir`'s val split).

    `init_from`: a checkpoint whose weights start the run instead of a fresh initialisation (the plan-aware
    reactor fine-tuned from the conditional model: `models.checkpoint.initialise_from`); a resumed run
    continues from its last.pt, as always."""
    kind = check_kind(kind)
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise SpecError(f"data: {data_dir} is not a dataset directory (run `m2i-sim generate` first)")
    config = train_config or TrainConfig.preset(preset)
    identity = _dataset_identity(data_dir)
    extra = _check_counterfactual_data(kind, data_dir, counterfactual_data)
    context = distributed.init_from_env()
    try:
        features = feature_config_for(kind, preset)
        if config.relation_pair_features:
            if kind != "relation":
                raise SpecError(f"relation_pair_features: only for the relation kind, not {kind}")
            features = dataclasses.replace(features, relation_pair_features=True)
        if config.relation_future_weight:
            if kind != "relation":
                raise SpecError(f"relation_future_weight: only for the relation kind, not {kind}")
            features = dataclasses.replace(features, relation_other_future=True)
        if config.signal_features:
            features = dataclasses.replace(features, signal_raster=True)
        for option in ("goal_plan_features", "speed_anchored_completion", "goal_conflict_weight"):
            if getattr(config, option) and kind != "reactor":  # a flag set, or a weight above 0
                raise SpecError(f"{option}: only for the reactor kind, not {kind}")
        show = progress and context.is_main
        limit = config.max_samples
        cache = None if feature_cache is None else Path(feature_cache)
        train = _split_samples(data_dir, "train", kind, features, config, limit, show, cache)
        if extra:
            train = ChainedSamples([train] + [
                _split_samples(d, "train", kind, features, config, limit, show,
                               None if cache is None else cache / f"counterfactual-{k}")
                for k, d in enumerate(extra, start=1)], limit)
        if not train:
            raise SpecError(f"data: {data_dir} has no {kind} training samples in its train split")
        val = _split_samples(data_dir, "val", kind, features, config, None if limit is None else max(1, limit // 4),
                             show, cache)
        model_config = model_config_for(features, preset, goal_plan_features=config.goal_plan_features,
                                        speed_anchored_completion=config.speed_anchored_completion,
                                        relation_future_weight=config.relation_future_weight)
        model = new_model(kind, model_config, config.seed, config.goal_conflict_weight)
        initialised = None if init_from is None else initialise_from(
            model, init_from, added_raster_channels=_added_raster_channels(features, init_from))
        meta: dict[str, Any] = {"feature_config": feature_config_to_dict(features), "preset": preset, "kind": kind,
                                "dataset": identity, "data_dir": str(data_dir.resolve()),
                                "num_train_samples": len(train), "num_val_samples": len(val)}
        if extra:
            meta["counterfactual_data"] = [{"data_dir": str(d.resolve()), **_dataset_identity(d)} for d in extra]
        if initialised is not None:
            meta["init_from"] = initialised
        if isinstance(model, JointBaselinePredictor):
            meta["joint_top_k"] = model.top_k
        return fit(model, kind, train, val, collate_fn_for(kind, features), config, out_dir, resume=resume,
                   progress=progress, extra_meta=meta, context=context)
    finally:
        distributed.shutdown(context)
