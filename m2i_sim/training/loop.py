"""The training loop shared by every model kind: Adam + StepLR, per-epoch validation, resumable.

Per epoch e (0-based): the training samples are shuffled by `numpy.random.default_rng([seed, e])`
(under DDP the order is padded to a multiple of the world size and rank r takes every W-th sample
from r), cut into batches, and each batch takes one Adam step on the model's `loss`. The learning
rate is multiplied by `lr_decay_factor` every `lr_decay_every_epochs` epochs. Then the model is
validated, and rank 0 writes, atomically:

  out_dir/last.pt       model, optimiser, scheduler, epoch, history: what `resume` continues from
  out_dir/<kind>.pt     the model of the best validation epoch so far (relation: accuracy; trajectories:
                        minFDE) as a `save_checkpoint` file (extra: feature_config, epoch, val, train_config, ...)
  out_dir/history.json  per-epoch train / val metrics, learning rate and seconds

Resuming from last.pt gives bit-for-bit the same parameters as an uninterrupted run (the shuffle
depends only on the seed and the epoch; the model has no other randomness). `epochs` may grow on
resume; every other `TrainConfig` field except `num_workers` must match.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from m2i_sim.atomic_write import write_atomically
from m2i_sim.errors import CheckpointError, SpecError
from m2i_sim.models.checkpoint import ModelKind, save_checkpoint
from m2i_sim.training import distributed
from m2i_sim.training.config import TrainConfig
from m2i_sim.training.distributed import DistContext

LAST_NAME = "last.pt"
HISTORY_NAME = "history.json"
STATE_VERSION = 1
_RESUME_IGNORES = ("epochs", "num_workers")  # fields that may change between a run and its resume


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What `fit` leaves behind: the per-epoch history, the last validation metrics, the files."""

    history: list[dict[str, Any]]
    val: dict[str, float]
    checkpoint: Path
    last: Path
    resumed_from_epoch: int
    num_train_samples: int = 0
    num_val_samples: int = 0


class _LossModule(nn.Module):
    """`forward` = the model's `loss`, so DistributedDataParallel sees (and syncs) the training pass."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        return self.model.loss(batch)


def epoch_order(num_samples: int, seed: int, epoch: int, context: DistContext = DistContext()) -> np.ndarray:
    """This rank's sample indices for `epoch`: a seeded permutation, padded and strided by rank."""
    order = np.random.default_rng([seed, epoch]).permutation(num_samples)
    if context.active:
        pad = -num_samples % context.world_size
        order = np.concatenate([order, order[:pad]])
        order = order[context.rank::context.world_size]
    return order


def _mean(sums: dict[str, list[float]]) -> dict[str, float]:
    return {name: value / count for name, (value, count) in sums.items() if count > 0}


def _add(sums: dict[str, list[float]], name: str, value: float, count: float) -> None:
    acc = sums.setdefault(name, [0.0, 0.0])
    acc[0] += float(value) * count
    acc[1] += count


def displacement_sums(kind: str, model: nn.Module, batch: Any, sums: dict[str, list[float]]) -> None:
    """Add the kind-specific validation metrics of one batch to `sums` ({name: [sum, count]}).

    relation: accuracy of the argmax over known labels. marginal / conditional: minADE (mean over
    valid future steps) and minFDE (at 8 s, samples whose last step is valid) over the N predicted
    trajectories, in the agent's frame (distances do not depend on the frame). joint: the same
    over the K joint samples, each mode's error averaged over the two agents (FDE only where both
    agents' last steps are valid). reactor: the trajectory metrics (its loss metrics already carry
    its relation head's accuracy, "relation_accuracy").
    """
    if kind == "relation":
        label = torch.as_tensor(batch.relation_label)
        known = label >= 0
        if bool(known.any()):
            correct = (model.predict(batch).argmax(dim=1).cpu() == label)[known].float()
            _add(sums, "accuracy", float(correct.mean()), float(known.sum()))
        return
    trajectories, _ = model.predict(batch)
    trajectories = trajectories.cpu()
    if kind == "joint":  # (B, K, 2, T, 2) -> per agent
        future = torch.stack([torch.as_tensor(batch.first.future_m), torch.as_tensor(batch.second.future_m)], 1)
        valid = torch.stack([torch.as_tensor(batch.first.future_valid),
                             torch.as_tensor(batch.second.future_valid)], 1)  # (B, 2, T)
    else:  # (B, N, T, 2) -> one "agent"
        trajectories = trajectories.unsqueeze(2)
        future = torch.as_tensor(batch.future_m).unsqueeze(1)  # (B, 1, T, 2)
        valid = torch.as_tensor(batch.future_valid).unsqueeze(1)  # (B, 1, T)
    error = (trajectories - future.unsqueeze(1)).norm(dim=-1)  # (B, N, A, T)
    steps = valid.sum(-1)  # (B, A)
    ade_ok = (steps > 0).all(dim=1)  # (B,)
    ade = ((error * valid.unsqueeze(1)).sum(-1) / steps.clamp(min=1).unsqueeze(1)).mean(-1)  # (B, N)
    fde_ok = valid[..., -1].all(dim=1)  # (B,)
    fde = error[..., -1].mean(-1)  # (B, N)
    if bool(ade_ok.any()):
        _add(sums, "min_ade_m", float(ade.min(dim=1).values[ade_ok].mean()), float(ade_ok.sum()))
    if bool(fde_ok.any()):
        _add(sums, "min_fde_m", float(fde.min(dim=1).values[fde_ok].mean()), float(fde_ok.sum()))


@torch.no_grad()
def evaluate(model: nn.Module, kind: str, samples: Sequence[Any], collate_fn: Callable[[Sequence[Any]], Any],
             batch_size: int, context: DistContext = DistContext()) -> dict[str, float]:
    """Mean validation metrics over `samples` (the model's loss metrics prefixed by nothing, plus
    `displacement_sums`' ones); under DDP each rank takes every W-th sample and the sums are all-reduced."""
    was_training = model.training
    model.eval()
    sums: dict[str, list[float]] = {}
    indices = np.arange(len(samples))[context.rank::context.world_size]
    for start in range(0, len(indices), batch_size):
        batch = collate_fn([samples[i] for i in indices[start:start + batch_size]])
        count = float(len(indices[start:start + batch_size]))
        _, metrics = model.loss(batch)
        for name, value in metrics.items():
            _add(sums, name, value, count)
        displacement_sums(kind, model, batch, sums)
    model.train(was_training)
    return _mean(distributed.gather_sums(context, sums))


def _load_state(path: Path) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # damaged / truncated file
        raise CheckpointError(f"{path}: not a readable training state ({type(exc).__name__}: {exc})") from exc
    keys = ("state_version", "kind", "epoch", "model", "optimizer", "scheduler", "history", "train_config", "meta")
    missing = [k for k in keys if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: training state lacks {missing}")
    if state["state_version"] != STATE_VERSION:
        raise CheckpointError(f"{path}: training state version {state['state_version']!r}, this code reads "
                              f"{STATE_VERSION}")
    return state


def _check_resumable(path: Path, state: dict[str, Any], kind: str, config: TrainConfig,
                     meta: dict[str, Any]) -> None:
    if state["kind"] != kind:
        raise SpecError(f"{path}: holds a {state['kind']!r} run, cannot resume it as {kind!r}")
    saved = TrainConfig.from_dict(state["train_config"])
    diff = saved.differences(config, ignore=_RESUME_IGNORES)
    if diff:
        name = diff[0]
        raise SpecError(f"TrainConfig.{name}: {path} was trained with {getattr(saved, name)!r}, "
                        f"resume asks for {getattr(config, name)!r}")
    for key in sorted(set(meta) | set(state["meta"])):
        if key in ("data_dir",):  # the dataset may move; its identity is checked via "dataset"
            continue
        if state["meta"].get(key) != meta.get(key):
            raise SpecError(f"{key}: {path} was trained with {state['meta'].get(key)!r}, "
                            f"resume asks for {meta.get(key)!r}")


def fit(model: nn.Module, kind: str | ModelKind, train_samples: Sequence[Any], val_samples: Sequence[Any],
        collate_fn: Callable[[Sequence[Any]], Any], train_config: TrainConfig, out_dir: str | Path, *,
        resume: bool = False, progress: bool = True, extra_meta: dict[str, Any] | None = None,
        context: DistContext | None = None) -> FitResult:
    """Train `model` (a predictor with `loss(batch) -> (loss, metrics)` and `predict`) on `train_samples`.

    Args:
      kind: the `ModelKind` the checkpoint is saved as; also picks the validation metrics.
      collate_fn: list of samples -> batch for the model.
      out_dir: where last.pt, <kind>.pt and history.json go (see the module docstring).
      resume: continue from out_dir/last.pt (a fresh start when there is none). Without it an existing
        last.pt is an error, so a finished run is never overwritten by accident.
      extra_meta: plain values stored in <kind>.pt's extra and in last.pt (must include
        "feature_config"); on resume they must match the saved ones (except "data_dir").
      context: the DDP context (default: single process).
    """
    kind = ModelKind(kind).value
    context = context or DistContext()
    if not train_samples:
        raise SpecError(f"train_samples: no {kind} training samples")
    out_dir = Path(out_dir)
    last_path, ckpt_path, history_path = out_dir / LAST_NAME, out_dir / f"{kind}.pt", out_dir / HISTORY_NAME
    meta = dict(extra_meta or {})
    optimizer = torch.optim.Adam(model.parameters(), lr=train_config.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=train_config.lr_decay_every_epochs,
                                                gamma=train_config.lr_decay_factor)
    start_epoch, history = 0, []
    if last_path.exists():
        if not resume:
            raise SpecError(f"out: {last_path} exists; pass --resume to continue that run or choose another --out")
        state = _load_state(last_path)
        _check_resumable(last_path, state, kind, train_config, meta)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, history = int(state["epoch"]), list(state["history"])
    resumed_from = start_epoch

    module: nn.Module = _LossModule(model)
    if context.active:
        module = torch.nn.parallel.DistributedDataParallel(module)
    per_rank_batch = math.ceil(train_config.batch_size / context.world_size)
    show = progress and context.is_main
    val: dict[str, float] = dict(history[-1]["val"]) if history else {}

    for epoch in range(start_epoch, train_config.epochs):
        started = time.perf_counter()
        model.train()
        lr = optimizer.param_groups[0]["lr"]
        order = epoch_order(len(train_samples), train_config.seed, epoch, context)
        sums: dict[str, list[float]] = {}
        batches = range(0, len(order), per_rank_batch)
        bar = tqdm(batches, desc=f"{kind} epoch {epoch + 1}/{train_config.epochs}", unit="batch",
                   disable=not show, leave=False)
        for start in bar:
            index = order[start:start + per_rank_batch]
            batch = collate_fn([train_samples[i] for i in index])
            loss, metrics = module(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            for name, value in metrics.items():
                _add(sums, name, value, float(len(index)))
            bar.set_postfix(loss=f"{sums['loss'][0] / sums['loss'][1]:.3f}", lr=f"{lr:.2e}")
        bar.close()
        scheduler.step()
        train_metrics = _mean(distributed.gather_sums(context, sums))
        val = evaluate(model, kind, val_samples, collate_fn, per_rank_batch, context) if val_samples else {}
        seconds = time.perf_counter() - started
        history.append({"epoch": epoch + 1, "lr": lr, "seconds": seconds, "train": train_metrics, "val": val})
        if context.is_main:
            _write_outputs(model, kind, optimizer, scheduler, epoch + 1, history, train_config, meta,
                           last_path, ckpt_path, history_path, best=_is_best(kind, history))
            if progress:
                shown = ", ".join(f"{k} {v:.3f}" for k, v in val.items())
                tqdm.write(f"{kind} epoch {epoch + 1}/{train_config.epochs}: train loss "
                           f"{train_metrics.get('loss', float('nan')):.3f}; val {shown or '(no samples)'}; "
                           f"{seconds:.1f} s")
        distributed.barrier(context)
    if not ckpt_path.exists() and context.is_main:  # resumed a finished run whose <kind>.pt was removed
        _write_outputs(model, kind, optimizer, scheduler, len(history), history, train_config, meta,
                       last_path, ckpt_path, history_path)
    distributed.barrier(context)
    return FitResult(history=history, val=val, checkpoint=ckpt_path, last=last_path,
                     resumed_from_epoch=resumed_from, num_train_samples=len(train_samples),
                     num_val_samples=len(val_samples))


def _val_score(kind: str, val: dict[str, float]) -> float | None:
    """Higher is better: relation accuracy, or minus the trajectory minFDE (None: no validation)."""
    if kind == ModelKind.RELATION.value:
        return val.get("accuracy")
    return -val["min_fde_m"] if "min_fde_m" in val else None


def _is_best(kind: str, history: list[dict[str, Any]]) -> bool:
    """Whether the last epoch validates at least as well as every earlier one (early stopping)."""
    scores = [_val_score(kind, h["val"]) for h in history]
    if scores[-1] is None:
        return True
    return all(earlier is None or scores[-1] >= earlier for earlier in scores[:-1])


def _write_outputs(model: nn.Module, kind: str, optimizer: torch.optim.Optimizer,
                   scheduler: torch.optim.lr_scheduler.LRScheduler, epoch: int, history: list[dict[str, Any]],
                   train_config: TrainConfig, meta: dict[str, Any], last_path: Path, ckpt_path: Path,
                   history_path: Path, best: bool = True) -> None:
    """Write `last.pt` and the history every epoch; `<kind>.pt` only when the epoch is the best so far.

    `last.pt` is written last: a run killed between the writes resumes from the previous epoch, whose
    best checkpoint is on disk (written first, `<kind>.pt` of an epoch that resume recomputes is the same)."""
    extra = {**meta, "epoch": epoch, "val": dict(history[-1]["val"]) if history else {},
             "train_config": train_config.to_dict()}
    if best or not ckpt_path.exists():
        save_checkpoint(ckpt_path, model, kind, model.config, extra)
    write_atomically(history_path, lambda f: f.write(json.dumps(history, indent=1) + "\n"), mode="w")
    state = {"state_version": STATE_VERSION, "kind": kind, "epoch": epoch,
             "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
             "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "history": history,
             "train_config": train_config.to_dict(), "meta": meta}
    write_atomically(last_path, lambda f: torch.save(state, f))
