"""What the suite's and the sweep's worker processes share: one torch thread each (the setting lives in
`m2i_sim.training.torch_threads`; re-exported here for the pool initializers), and the models."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from m2i_sim.training.torch_threads import one_torch_thread, single_torch_thread

__all__ = ["load_predictor", "one_torch_thread", "single_torch_thread"]


def load_predictor(checkpoints: Path | None) -> Any:
    """The M2I predictor from `checkpoints` (None: the shipped ones), imported lazily so that runs
    without learned policies never load torch models."""
    from m2i_sim.predict.m2i import M2IPredictor

    return M2IPredictor.from_checkpoints(checkpoints)
