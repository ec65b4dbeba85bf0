"""What the suite's and the sweep's worker processes share: one torch thread each, and the models."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def one_torch_thread() -> None:
    """Process-pool initializer: one intra-op torch thread per worker (the workers share the cores)."""
    import torch

    torch.set_num_threads(1)


@contextlib.contextmanager
def single_torch_thread() -> Iterator[None]:
    """One intra-op torch thread while the block runs in this process, as in a worker, then the count
    it had (the same thread count everywhere keeps results and speed independent of the number of
    workers; batch-1 forwards gain nothing from a second thread and lose much on a busy machine)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def load_predictor(checkpoints: Path | None) -> Any:
    """The M2I predictor from `checkpoints` (None: the shipped ones), imported lazily so that runs
    without learned policies never load torch models."""
    from m2i_sim.predict.m2i import M2IPredictor

    return M2IPredictor.from_checkpoints(checkpoints)
