"""Where a sweep's chunks run: a process pool on this machine (`Backend.LOCAL`) or Ray (`Backend.RAY`).

Each backend yields the outcomes of chunks as they finish. The local pool spawns its workers with
one torch thread each; Ray is optional (pip install 'm2i-sim[ray]').
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from m2i_sim.errors import SpecError
from m2i_sim.sim.workers import one_torch_thread
from m2i_sim.studies.sweep.chunks import ChunkTask, VariantOutcome, run_chunk
from m2i_sim.studies.sweep.config import Backend


def _run_local(tasks: Sequence[ChunkTask], workers: int) -> Iterator[list[VariantOutcome]]:
    if workers == 1 or len(tasks) <= 1:
        for task in tasks:
            yield run_chunk(task)
        return
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=ctx, initializer=one_torch_thread) as pool:
        pending = {pool.submit(run_chunk, task) for task in tasks}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    yield future.result()
        finally:
            for future in pending:
                future.cancel()


def _run_ray(tasks: Sequence[ChunkTask], workers: int) -> Iterator[list[VariantOutcome]]:
    """Chunks as Ray tasks. A local Ray instance with `workers` CPUs is started, unless Ray is already
    initialised or `RAY_ADDRESS` names a cluster to join (then the cluster's CPUs are used)."""
    try:
        import ray
    except ImportError:
        raise SpecError("backend ray: ray is not installed (pip install 'm2i-sim[ray]')") from None
    started = not ray.is_initialized()
    if started:
        if os.environ.get("RAY_ADDRESS"):
            ray.init(address=os.environ["RAY_ADDRESS"], log_to_driver=False, configure_logging=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_chunk)
        pending = [remote.remote(task) for task in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()


BACKENDS: dict[Backend, Callable[[Sequence[ChunkTask], int], Iterator[list[VariantOutcome]]]] = {
    Backend.LOCAL: _run_local, Backend.RAY: _run_ray}
