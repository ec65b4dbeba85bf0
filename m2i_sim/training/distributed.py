"""DistributedDataParallel under `torchrun`: which rank this process is, and metric reduction.

`torchrun --nproc_per_node W -m m2i_sim.cli train ...` sets WORLD_SIZE, RANK, MASTER_ADDR, ...;
`init_from_env` then joins a "gloo" process group (CPU). Without WORLD_SIZE > 1 everything runs
in this one process and the helpers below are no-ops.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import torch.distributed as dist

from m2i_sim.errors import SpecError


@dataclasses.dataclass(frozen=True)
class DistContext:
    """rank in [0, world_size); `owns_group`: this context created the process group (and ends it)."""

    rank: int = 0
    world_size: int = 1
    owns_group: bool = False

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_from_env() -> DistContext:
    """Join the gloo process group when WORLD_SIZE > 1 (torchrun); else a single-process context."""
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
    except ValueError as error:
        raise SpecError(f"WORLD_SIZE / RANK: not integers ({error})") from None
    if world <= 1:
        return DistContext()
    if not 0 <= rank < world:
        raise SpecError(f"RANK: {rank} is not in [0, WORLD_SIZE={world})")
    if dist.is_initialized():
        return DistContext(dist.get_rank(), dist.get_world_size(), owns_group=False)
    dist.init_process_group("gloo")
    return DistContext(dist.get_rank(), dist.get_world_size(), owns_group=True)


def shutdown(context: DistContext) -> None:
    if context.owns_group and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def barrier(context: DistContext) -> None:
    if context.active:
        dist.barrier()


def gather_sums(context: DistContext, sums: dict[str, list[float]]) -> dict[str, list[float]]:
    """{name: [sum, count]} of this rank -> the same summed over all ranks (every rank gets it)."""
    if not context.active:
        return sums
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, sums)
    total: dict[str, list[float]] = {}
    for part in gathered:
        for name, (value, count) in part.items():
            acc = total.setdefault(name, [0.0, 0.0])
            acc[0] += value
            acc[1] += count
    return {name: total[name] for name in sorted(total)}
