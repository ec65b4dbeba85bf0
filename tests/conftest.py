"""Fixtures shared by several test files."""

from __future__ import annotations

from pathlib import Path

import pytest

from m2i_sim.scenario.womd import iter_womd

SHARED_WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"


@pytest.fixture(scope="session")
def shared_scenes():
    """Every scene of the shared WOMD test files (read from ../shared, never copied here)."""
    files = sorted(SHARED_WOMD.glob("*.tfrecord"))
    assert files, f"the shared WOMD test files are missing from {SHARED_WOMD}"
    return [scene for path in files for scene in iter_womd(path)]
