"""Checkpoints: one torch file holding the weights with the config and kind that built them.

Layout (plain types only, so `torch.load(weights_only=True)` reads it):
  {"format_version": int, "kind": "relation" | "marginal" | "conditional" | "joint" | "reactor", "config": dict,
   "state_dict": {name: tensor}, "extra": dict}
Written atomically (temporary file in the same folder, then `os.replace`): a crash never leaves a
half-written checkpoint under the real name. Every problem on load is a `CheckpointError` naming
the file and what is wrong.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Any

import torch
from torch import nn

from m2i_sim.atomic_write import write_atomically
from m2i_sim.errors import CheckpointError, SpecError
from m2i_sim.models.config import ModelConfig
from m2i_sim.models.joint_baseline import JointBaselinePredictor
from m2i_sim.models.predictors import RelationPredictor, TrajectoryPredictor
from m2i_sim.models.reactor import ReactorPredictor

FORMAT_VERSION = 1
REQUIRED_KEYS = ("format_version", "kind", "config", "state_dict", "extra")


class ModelKind(str, enum.Enum):
    """Which model a checkpoint holds (the three M2I predictors, Baseline Joint, the plan-aware reactor); stored by value."""

    RELATION = "relation"
    MARGINAL = "marginal"
    CONDITIONAL = "conditional"
    JOINT = "joint"  # the Baseline Joint model (models/joint_baseline.py)
    REACTOR = "reactor"  # the plan-aware reactor (models/reactor.py)


def build_model(kind: ModelKind | str, config: ModelConfig, goal_conflict_weight: float = 0.0) -> nn.Module:
    """A fresh model of `kind` for `config` (`goal_conflict_weight`: the reactor's training loss term,
    `ReactorPredictor`; 0 for every other kind)."""
    kind = ModelKind(kind)
    if goal_conflict_weight and kind is not ModelKind.REACTOR:
        raise SpecError(f"goal_conflict_weight: only for the reactor kind, not {kind.value}")
    if kind is ModelKind.JOINT:
        return JointBaselinePredictor(config)
    if kind is ModelKind.REACTOR:
        return ReactorPredictor(config, goal_conflict_weight)
    return RelationPredictor(config) if kind is ModelKind.RELATION else TrajectoryPredictor(config)


def _check_model_kind(model: nn.Module, kind: ModelKind) -> None:
    expected = {ModelKind.RELATION: RelationPredictor,
                ModelKind.JOINT: JointBaselinePredictor}.get(kind, TrajectoryPredictor)
    if not isinstance(model, expected):
        raise CheckpointError(f"kind {kind.value!r} needs a {expected.__name__}, got {type(model).__name__}")


def _check_plain(value: Any, where: str) -> None:
    """`torch.load(weights_only=True)` reads only these types back; refuse anything else at save time."""
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor)):
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, (str, int)):
                raise CheckpointError(f"{where}: key {key!r} is not a str or int")
            _check_plain(item, f"{where}[{key!r}]")
        return
    raise CheckpointError(f"{where}: {type(value).__name__} cannot be stored (plain types only)")


def save_checkpoint(path: str | Path, model: nn.Module, kind: ModelKind | str, config: ModelConfig,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write `model`'s weights with its kind and config to `path` atomically; returns the path.

    `extra` (epoch, metrics, dataset id, ...) must hold plain types only: dicts, lists, numbers,
    strings, booleans, None, tensors.
    """
    path = Path(path)
    try:
        kind = ModelKind(kind)
    except ValueError:
        raise CheckpointError(f"{path}: unknown model kind {kind!r}; expected one of "
                              f"{[k.value for k in ModelKind]}") from None
    _check_model_kind(model, kind)
    _check_plain(dict(extra or {}), f"{path}: extra")
    if getattr(model, "config", config) != config:
        raise CheckpointError(f"{path}: the model was built with another config than the one given "
                              f"(fields {model.config.differences(config)})")
    payload = {"format_version": FORMAT_VERSION, "kind": kind.value, "config": config.to_dict(),
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
               "extra": dict(extra or {})}
    write_atomically(path, lambda f: torch.save(payload, f))
    return path


def load_checkpoint(path: str | Path, expected_kind: ModelKind | str | None = None,
                    expected_config: ModelConfig | None = None,
                    map_location: torch.device | str = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model saved at `path` (in eval mode) -> (model, meta).

    meta: {"format_version", "kind" (a `ModelKind`), "config" (a `ModelConfig`), "extra"}.
    Raises `CheckpointError` when the file is missing, not a torch file, truncated or damaged, lacks
    a key, has another format version, holds another kind than `expected_kind`, another config than
    `expected_config` (naming the differing fields), or weights that do not fit its config.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, zipfile errors ...
        raise CheckpointError(f"{path}: not a readable torch checkpoint (truncated or damaged?): "
                              f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: expected a dict checkpoint, got {type(payload).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: missing key(s) {missing}")
    version = payload["format_version"]
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format version {version!r}, this code reads version {FORMAT_VERSION}")
    try:
        kind = ModelKind(payload["kind"])
    except ValueError:
        raise CheckpointError(f"{path}: unknown model kind {payload['kind']!r}") from None
    if expected_kind is not None and kind is not ModelKind(expected_kind):
        raise CheckpointError(f"{path}: holds a {kind.value!r} model, expected {ModelKind(expected_kind).value!r}")
    try:
        config = ModelConfig.from_dict(payload["config"])
    except (SpecError, TypeError) as exc:
        raise CheckpointError(f"{path}: bad config: {exc}") from exc
    if expected_config is not None:
        diff = config.differences(expected_config)
        if diff:
            details = ", ".join(f"{name}: checkpoint {getattr(config, name)!r} != expected "
                                f"{getattr(expected_config, name)!r}" for name in diff)
            raise CheckpointError(f"{path}: config mismatch ({details})")
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: state_dict is not a dict of tensors")
    if not isinstance(payload["extra"], dict):
        raise CheckpointError(f"{path}: extra is not a dict")
    model = build_model(kind, config)
    own = model.state_dict()
    absent = sorted(set(own) - set(state))
    if absent:
        raise CheckpointError(f"{path}: state_dict lacks parameter {absent[0]!r} ({len(absent)} missing)")
    unexpected = sorted(set(state) - set(own))
    if unexpected:
        raise CheckpointError(f"{path}: state_dict has unexpected parameter {unexpected[0]!r}")
    for name, tensor in own.items():
        if state[name].shape != tensor.shape:
            raise CheckpointError(f"{path}: parameter {name!r} has shape {tuple(state[name].shape)}, "
                                  f"the config builds {tuple(tensor.shape)}")
    model.load_state_dict(state)
    model.to(map_location).eval()
    meta = {"format_version": version, "kind": kind, "config": config, "extra": payload["extra"]}
    return model, meta


# ModelConfig flags that add an input through new, zero-initialised parameters: a model with one set starts as
# the same model without it, so it may be initialised from a checkpoint that lacks it
ADDED_INPUTS = ("goal_plan_features",)
# ModelConfig flags that change what existing weights feed (the completion's prior): a model with one set may start
# from a checkpoint without it, not as it; the fine-tuning refits those weights
REFITTED_CHOICES = ("speed_anchored_completion",)


def initialise_from(model: nn.Module, path: str | Path, added_raster_channels: int = 0) -> dict[str, Any]:
    """Copy the weights of the checkpoint at `path` into a freshly built `model` (in place) -> a summary
    for the run's metadata: {"path", "kind", "fresh_parameters"}.

    Fine-tuning one kind from another: the plan-aware reactor from the conditional model (the same
    encoder and trajectory head, plus a relation head the conditional model lacks). The checkpoint's
    config must equal the model's but for the `ADDED_INPUTS` and `REFITTED_CHOICES` the model sets, and every
    parameter it holds must exist in the model with the same shape; the model's parameters it lacks keep
    their fresh initialisation (zero for an added input) and are listed. Raises `CheckpointError` naming
    what does not fit.

    `added_raster_channels`: the model's raster has this many channels more than the checkpoint's, after all
    of them (the signal channel, `FeatureConfig.signal_raster`): the first raster convolution's weights for them
    start at zero, so the model starts as the checkpoint's.
    """
    source, meta = load_checkpoint(path)
    config = getattr(model, "config", None)
    if config is not None:
        differences = meta["config"].differences(config)
        added = [name for name in differences if name in ADDED_INPUTS + REFITTED_CHOICES and getattr(config, name)]
        if added_raster_channels and "raster_channels" in differences:
            if config.raster_channels != meta["config"].raster_channels + added_raster_channels:
                raise CheckpointError(f"{path}: its raster has {meta['config'].raster_channels} channels, the model's "
                                      f"{config.raster_channels}, not {added_raster_channels} more")
            added.append("raster_channels")
        if len(added) < len(differences):
            raise CheckpointError(f"{path}: cannot initialise from it: its config differs in "
                                  f"{[name for name in differences if name not in added]}")
    own, state = model.state_dict(), dict(source.state_dict())
    foreign = sorted(set(state) - set(own))
    if foreign:
        raise CheckpointError(f"{path}: cannot initialise a {type(model).__name__} from it: the model has no "
                              f"parameter {foreign[0]!r} ({len(foreign)} such)")
    widened = []
    for name, tensor in state.items():
        want = own[name].shape
        if (added_raster_channels and tensor.dim() == 4 and want[1] == tensor.shape[1] + added_raster_channels
                and (want[0], *want[2:]) == (tensor.shape[0], *tensor.shape[2:]) and not widened):
            wide = torch.zeros(want, dtype=tensor.dtype)
            wide[:, :tensor.shape[1]] = tensor  # the added input channels (last) start with zero weights
            state[name] = wide
            widened.append(name)
        elif want != tensor.shape:
            raise CheckpointError(f"{path}: parameter {name!r} has shape {tuple(tensor.shape)}, the model's is "
                                  f"{tuple(want)}")
    if added_raster_channels and len(widened) != 1:
        raise CheckpointError(f"{path}: no raster convolution to widen by {added_raster_channels} input channels")
    model.load_state_dict({**own, **state})
    return {"path": str(Path(path).resolve()), "kind": meta["kind"].value,
            "fresh_parameters": sorted(set(own) - set(state))}
