"""`run_suite` reports finished rollouts as they finish (also from worker processes), not only specs."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from m2i_sim.sim.scene import PolicyKind
from m2i_sim.studies.suite import SuiteConfig, run_suite

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


@pytest.mark.parametrize("workers", [1, 2])
def test_progress_counts_rollouts_from_the_start(tmp_path: Path, workers: int):
    for name in ("braking_lead.toml", "cut_in_ahead.toml"):
        shutil.copy(SCENARIOS / name, tmp_path / name)
    config = SuiteConfig(seed=11, variants_per_spec=1, policies=(PolicyKind.CV, PolicyKind.ORACLE), workers=workers)
    calls: list[tuple[int, int]] = []
    result = run_suite(tmp_path, config, lambda done, total: calls.append((done, total)))
    total = 2 * 1 * 2  # specs x variants x policies
    assert result["num_rollouts"] == total
    assert calls[0] == (0, total)  # the bar is up before the first rollout
    assert calls[-1] == (total, total)
    done = [d for d, _ in calls]
    assert done == sorted(done) and len(set(done)) == len(done)
    # one report per policy of each spec, not one per spec
    assert len(calls) == 1 + 2 * 2
