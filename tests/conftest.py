"""Fixtures shared by several test files."""

from __future__ import annotations

from pathlib import Path

import pytest

from m2i_sim.scenario.womd import iter_womd
from m2i_sim.training.torch_threads import one_torch_thread

# One intra-op torch thread in every test, set here once, before any test module is imported: the
# count the product runs with (parallel workers, batch-1 replanning, the CLI's subprocesses under
# OMP_NUM_THREADS=1), so in-process results have the float sums those runs have.
one_torch_thread()

SHARED_WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"


@pytest.fixture(scope="session")
def shared_scenes():
    """Every scene of the shared WOMD test files (read from ../shared, never copied here)."""
    files = sorted(SHARED_WOMD.glob("*.tfrecord"))
    assert files, f"the shared WOMD test files are missing from {SHARED_WOMD}"
    return [scene for path in files for scene in iter_womd(path)]
