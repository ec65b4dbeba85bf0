"""The sweep: every variant of a grid on one scene spec, run in chunks on a backend, resumable.

`run_sweep` checks the grid, the spec and the directory before any work, runs the variants not yet
finished there, writes each as it finishes (`directory`), then rebuilds the outputs from all rows
(`studies.sweep_outputs`) and the summary with how the run went.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from m2i_sim.atomic_write import write_json_atomically
from m2i_sim.json_values import json_value
from m2i_sim.sim.spec import load_spec, perturbation_context
from m2i_sim.studies.oracle_check import oracle_log_check
from m2i_sim.studies.sweep.backends import BACKENDS
from m2i_sim.studies.sweep.chunks import ChunkTask, chunk_variants
from m2i_sim.studies.sweep.config import SweepConfig, definition_hash, sweep_definition
from m2i_sim.studies.sweep.directory import finished_rows, prepare_directory, write_outcome
from m2i_sim.studies.sweep.grid import GridAxis, check_axes_fit_scene, grid_variants, parse_grids
from m2i_sim.studies.sweep_outputs import SweepLayout, write_outputs


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """A finished sweep: its directory, rows in variant order, the summary, and which variants this
    run computed and which it found already done (resume)."""

    out_dir: Path
    rows: tuple[dict[str, Any], ...]
    summary: dict[str, Any]
    computed: tuple[str, ...]
    reused: tuple[str, ...]


def run_sweep(spec_path: str | Path, grids: Sequence[str | GridAxis], config: SweepConfig, out_dir: str | Path,
              resume: bool = False, progress: bool = False) -> SweepResult:
    """Run every variant of the grid on the spec (see `m2i_sim.studies.sweep`) and write the outputs.

    Raises `SpecError` (before any work) for a bad grid, spec or directory; variants that fail are
    rows with status infeasible / error, never exceptions."""
    from tqdm import tqdm

    started = time.perf_counter()
    spec_path = Path(spec_path)
    axes = parse_grids(grids)
    scene = load_spec(spec_path)
    check_axes_fit_scene(axes, scene, perturbation_context(scene))
    variants = grid_variants(axes)
    definition = sweep_definition(spec_path, scene, axes, config)
    sweep_hash = definition_hash(definition)
    layout = SweepLayout(Path(out_dir))
    prepare_directory(layout, definition, spec_path, resume, len(variants))
    done = finished_rows(layout, variants, sweep_hash)
    todo = [v for v in variants if v.index not in done]
    tasks = [ChunkTask(str(spec_path), chunk, config) for chunk in chunk_variants(todo, config.batch_size)]
    computed: list[str] = []
    simulate_started = time.perf_counter()
    with tqdm(total=len(todo), desc=f"sweep {scene.name}", unit="variant", file=sys.stderr,
              disable=not progress) as bar:
        for outcomes in BACKENDS[config.backend](tasks, config.workers):
            for outcome in outcomes:
                write_outcome(layout, outcome, sweep_hash)
                done[outcome.index] = outcome.row
                computed.append(outcome.row["variant"])
            bar.update(len(outcomes))
    simulate_s = time.perf_counter() - simulate_started
    rows = tuple(done[v.index] for v in variants)
    check = oracle_log_check(scene, config.rollout) if config.oracle else None
    summary = write_outputs(layout, scene, axes, rows, definition, config.recording, oracle_check=check)
    summary["run"] = {"computed": len(computed), "reused": len(variants) - len(computed),
                      "simulate_s": simulate_s, "wall_s": time.perf_counter() - started,
                      "variants_per_s": len(computed) / simulate_s if computed and simulate_s > 0 else None,
                      "backend": config.backend.value, "workers": config.workers, "batch_size": config.batch_size,
                      "batched": config.batched}
    write_json_atomically(layout.file("summary.json"), json_value(summary))
    return SweepResult(layout.root, rows, summary, tuple(sorted(computed)),
                       tuple(v.id for v in variants if v.id not in set(computed)))
