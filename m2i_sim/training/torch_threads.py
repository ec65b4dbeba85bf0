"""One intra-op torch thread per process: the setting that parallel workers and batch-1 replanning share.

Parallel workers share the machine's cores, so each takes one thread; the same thread count everywhere
keeps results and speed independent of the number of workers, and batch-1 forwards gain nothing from a
second thread while losing much on a busy machine.

This module imports nothing at module level (torch included): the sample-building worker processes
import it and must not pay for importing torch (`one_torch_thread_if_loaded`).
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator


def one_torch_thread() -> None:
    """One intra-op torch thread in this process (imports torch); a process-pool initializer."""
    import torch

    torch.set_num_threads(1)


def one_torch_thread_if_loaded() -> None:
    """One intra-op torch thread in this process if torch is already imported; never imports it."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


@contextlib.contextmanager
def single_torch_thread() -> Iterator[None]:
    """One intra-op torch thread while the block runs in this process, as in a worker, then the count
    it had before."""
    import torch

    before = torch.get_num_threads()
    one_torch_thread()
    try:
        yield
    finally:
        torch.set_num_threads(before)
