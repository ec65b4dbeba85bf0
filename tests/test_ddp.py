"""DDP: two gloo ranks on CPU, each running the project's training loop (`fit`) on its half of one batch,
take the same gradient step as one process on the whole batch.

The gradient each rank's optimiser steps with is read by a global optimiser step pre-hook. DDP averages
the ranks' gradients; the losses are means over the samples, so with equal halves that average is the
whole batch's gradient, up to float32 summation order. One known difference is left out on purpose:
batch norm normalises by each rank's own half (SyncBatchNorm, which would share the statistics, runs on
GPUs only), so the raster CNN's batch norms are held on their running statistics in both runs here.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from torch import nn
from torch.optim.optimizer import register_optimizer_step_pre_hook

from m2i_sim.scenario.dataset import generate_dataset, iter_dataset
from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes
from m2i_sim.training import (TrainConfig, build_samples, collate_fn_for, distributed, feature_config_for,
                              feature_config_to_dict, fit, model_config_for, new_model)
from m2i_sim.training.torch_threads import one_torch_thread

KIND, BATCH, WORLD = "relation", 4, 2


def _hold_batch_norms(model: nn.Module) -> nn.Module:
    """Batch norms on their running statistics, even after `model.train()` (which `fit` calls each epoch)."""
    for module in model.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.eval()
            module.train = lambda mode=True, module=module: module  # type: ignore[method-assign]
    return model


def _first_step_gradients(samples, out: Path, context=None) -> list[torch.Tensor | None]:
    """`fit` one epoch of one batch (per rank: its half); the gradients its optimiser first steps with."""
    features = feature_config_for(KIND)
    config = TrainConfig.cpu(epochs=1, batch_size=BATCH, num_workers=1)
    model = _hold_batch_norms(new_model(KIND, model_config_for(features), config.seed))
    seen: list[list[torch.Tensor | None]] = []

    def record(optimizer, args, kwargs):
        if not seen:
            seen.append([None if p.grad is None else p.grad.detach().clone()
                         for group in optimizer.param_groups for p in group["params"]])

    handle = register_optimizer_step_pre_hook(record)
    try:
        fit(model, KIND, samples, [], collate_fn_for(KIND, features), config, out, progress=False,
            extra_meta={"feature_config": feature_config_to_dict(features)}, context=context)
    finally:
        handle.remove()
    return seen[0]


def _rank(rank: int, port: int, samples, out: str) -> None:
    os.environ.update(WORLD_SIZE=str(WORLD), RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    one_torch_thread()  # a spawned process: conftest's setting is the parent's only
    context = distributed.init_from_env()  # what `m2i-sim train` does under torchrun
    try:
        assert context.active and context.rank == rank
        gradients = _first_step_gradients(samples, Path(out) / "run", context)
        torch.save(gradients, Path(out) / f"rank{rank}.pt")
    finally:
        distributed.shutdown(context)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    """Four relation samples with known labels: each rank's cross-entropy is a mean over two of them."""
    out = tmp_path_factory.mktemp("ddp") / "data"
    maker = SyntheticEpisodes()
    generate_dataset(out, 12, 0, maker, config=maker.config(), generator_version=GENERATOR_VERSION, progress=False)
    scenes = [s for s in iter_dataset(out, "train") if s.relation is not None]
    built = [s for s in build_samples(scenes, KIND, feature_config_for(KIND), progress=False) if s.relation_label >= 0]
    assert len(built) >= BATCH
    return built[:BATCH]


@pytest.mark.slow
def test_two_gloo_ranks_give_the_one_process_gradients(tmp_path, samples):
    single = _first_step_gradients(samples, tmp_path / "single")
    mp.spawn(_rank, args=(_free_port(), samples, str(tmp_path)), nprocs=WORLD, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]

    assert len(single) == len(ranks[0]) == len(ranks[1]) > 10
    used = [i for i, g in enumerate(single) if g is not None]
    assert used and [i for i, g in enumerate(ranks[0]) if g is not None] == used
    for i in used:
        torch.testing.assert_close(ranks[0][i], ranks[1][i], rtol=0, atol=0)  # all-reduced: the same on each rank
        # float32 gradients summed over the batch in another order (two halves, then averaged): measured at
        # most 1.3e-6 of the tensor's largest entry. 1e-4 of it is far above that and far below a real
        # difference: one half's gradient alone is off by 6.8 times the largest entry, and batch norms on
        # each rank's own half (not held) by 2.2 times.
        scale = float(single[i].abs().max())
        torch.testing.assert_close(ranks[0][i], single[i], rtol=1e-4, atol=1e-4 * scale + 1e-12)
    assert any(float(single[i].abs().max()) > 0 for i in used)
