"""Counterfactual sweeps: one scene under a grid of influencer-plan perturbations.

    axes = parse_grids(["delay=-2:2:0.5", "speed=0.6:1.4:0.2"])
    result = run_sweep("scenarios/unprotected_left.toml", axes, SweepConfig(oracle=True), Path("runs/sweep"))

Every variant is one point of the cartesian product of the grid axes (the first axis varies
slowest). Each axis sets one perturbation parameter (`AXES`: `delay` -> TimeShift.delay_s,
`speed` -> SpeedScale.factor, `stop_at` / `stop_wait` -> StopAndWait, `brake_at` / `brake_decel` /
`brake_to` / `brake_hold` -> HardBrake, `offset` -> LateralOffset, `gap` -> GapAcceptance,
`route` -> AlternateRoute); a variant's perturbations are composed in a fixed order (gap, route,
delay, speed, stop, brake, offset). Its influencer plan is rolled out with the reactor policy and,
with `oracle`, with the oracle reactor (the true counterfactual response) to score fidelity.

Variants run in chunks of `batch_size` consecutive variants (fixed by index, so the chunks, and
with them every batched forward, are the same for any number of workers); a chunk's learned
reactors replan in lockstep, all their queries answered by one batched model forward per round
(`rollout_batched`). Chunks run on a process pool (`backend="local"`, spawn, one torch thread per
worker) or on Ray (`backend="ray"`, optional).

Output directory (`SweepLayout`):
    sweep.json                 the sweep's definition (spec hash, axes, policy, models, ...)
    variants/v0007.json        one finished variant's row, written atomically when it finishes
    variants/v0007.rollouts.npz  its rollouts, labelled v0007 (and v0007-oracle), written just
                               before the row, in the `sim.rollout_io` format (plain arrays and
                               JSON; read back only to build sweep.rrd)
    results.csv, results.parquet, summary.json, report.md, plots/*.png, sweep.rrd
                               rebuilt from all rows at the end of every run (`studies.sweep_outputs`)
A run killed midway and rerun with `resume=True` keeps every finished variant and computes only
the others; rerunning into a directory that holds another sweep is a `SpecError`.

Rows (`rows`): the variant, its axis values and perturbation, its status (ok / infeasible / error)
and outcome, the reactor's scores (against the oracle's with `oracle`), the oracle reactor's own,
and, where a reactor collided, whether any reactor could have escaped the influencer's plan.

The modules: `grid` (axes, parsing, variants), `config` (SweepConfig, Backend, the definition and
its hash), `rows` (a variant's row), `chunks` (running a chunk of variants), `backends` (local pool,
Ray), `directory` (the run directory: new, resume, refuse; finished variants), `run` (`run_sweep`).
`studies.sweep_outputs` writes the outputs. The names of all are importable from here.
"""

from __future__ import annotations

from m2i_sim.studies.sweep.backends import BACKENDS
from m2i_sim.studies.sweep.chunks import ChunkTask, VariantOutcome, chunk_variants, run_chunk, variant_plan
from m2i_sim.studies.sweep.config import (
    SWEEP_FORMAT,
    SWEEP_VERSION,
    Backend,
    SweepConfig,
    definition_hash,
    sweep_definition,
)
from m2i_sim.studies.sweep.directory import VARIANT_FILE_RE
from m2i_sim.studies.sweep.grid import (
    AXES,
    COMPOSE_ORDER,
    MAX_AXIS_VALUES,
    MAX_VARIANTS,
    AxisKind,
    GridAxis,
    Variant,
    check_axes_fit_scene,
    grid_variants,
    parse_grid,
    parse_grids,
    variant_perturbation,
)
from m2i_sim.studies.sweep.rows import TIMING_KEYS, outcome_of
from m2i_sim.studies.sweep.run import SweepResult, run_sweep
from m2i_sim.studies.sweep_outputs import (
    MAX_PLOT_SERIES,
    ORACLE_REPORT_COLUMNS,
    PLOT_METRICS,
    REPORT_COLUMNS,
    STATUSES,
    AxisValue,
    SweepLayout,
    SweptAxis,
    csv_text,
    parquet_bytes,
    plot_sweep,
    report_markdown,
    summarise,
    table_columns,
    write_outputs,
    write_sweep_recording,
)

# The public names of the sweep, both halves (the outputs' are defined in studies.sweep_outputs).
__all__ = [
    "AXES", "BACKENDS", "COMPOSE_ORDER", "MAX_AXIS_VALUES", "MAX_PLOT_SERIES", "MAX_VARIANTS",
    "ORACLE_REPORT_COLUMNS", "PLOT_METRICS", "REPORT_COLUMNS", "STATUSES", "SWEEP_FORMAT", "SWEEP_VERSION",
    "TIMING_KEYS", "VARIANT_FILE_RE", "AxisKind", "AxisValue", "Backend", "ChunkTask", "GridAxis", "SweepConfig",
    "SweepLayout", "SweepResult", "SweptAxis", "Variant", "VariantOutcome", "check_axes_fit_scene",
    "chunk_variants", "csv_text", "definition_hash", "grid_variants", "outcome_of", "parquet_bytes", "parse_grid",
    "parse_grids", "plot_sweep", "report_markdown", "run_chunk", "run_sweep", "summarise", "sweep_definition",
    "table_columns", "variant_perturbation", "variant_plan", "write_outputs", "write_sweep_recording",
]
