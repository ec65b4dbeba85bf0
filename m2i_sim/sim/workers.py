"""What the suite's and the sweep's worker processes share: one torch thread each, and the models."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def one_torch_thread() -> None:
    """Process-pool initializer: one intra-op torch thread per worker (the workers share the cores)."""
    import torch

    torch.set_num_threads(1)


def load_predictor(checkpoints: Path | None) -> Any:
    """The M2I predictor from `checkpoints` (None: the shipped ones), imported lazily so that runs
    without learned policies never load torch models."""
    from m2i_sim.predict.m2i import M2IPredictor

    return M2IPredictor.from_checkpoints(checkpoints)
