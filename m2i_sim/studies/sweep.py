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

Rows: `variant`, `index`, one column per axis, `perturbation`, `status` (ok / infeasible / error),
`outcome`, `error`, `policy`, the reactor's scores (`score_rollout`: passed_first, pet_s, min_gap_m,
min_ttc_s, reactor_collided, ..., fidelity_* against the oracle), its arrival at the pair's
conflict area (`reactor_entry_s`, `influencer_entry_s`, seconds after now), the oracle
reactor's own scores prefixed `oracle_`, and, where the reactor or the oracle reactor collided,
whether any reactor could have escaped the influencer's plan (`collision_unavoidable`, `escape`:
`studies.escape`; None where nobody collided).

This module runs the sweep (grid, variants, chunks, backends, resume); `studies.sweep_outputs` writes
its outputs. The names of both are importable from here.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import re
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np

from m2i_sim.atomic_write import write_json_atomically
from m2i_sim.errors import FormatError, SpecError
from m2i_sim.policies.learned import LearnedPolicyConfig
from m2i_sim.policies.perturbations import (
    AlternateRoute,
    Compose,
    GapAcceptance,
    HardBrake,
    InfeasiblePlanError,
    LateralOffset,
    Perturbation,
    PerturbationContext,
    SpeedScale,
    StopAndWait,
    TimeShift,
)
from m2i_sim.policies.plan import Plan
from m2i_sim.sim.rollout import rollout, rollout_batched
from m2i_sim.sim.rollout_io import save_rollouts
from m2i_sim.sim.scene import REACTOR_POLICIES, PolicyKind, SimScene
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec, perturbation_context
from m2i_sim.sim.types import Rollout, RolloutConfig
from m2i_sim.sim.workers import load_predictor, one_torch_thread, single_torch_thread
from m2i_sim.studies.drivable_area import scene_drivable_area
from m2i_sim.studies.escape import check_escapes
from m2i_sim.studies.scoring import path_ahead, score_rollout
from m2i_sim.studies.suite import LEARNED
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

SWEEP_FORMAT = "m2i-sim-sweep"
SWEEP_VERSION = 1
MAX_AXIS_VALUES = 10_000
MAX_VARIANTS = 100_000
VARIANT_FILE_RE = re.compile(r"v(\d{4,})\.json")
# Columns that measure the machine, not the simulation: they differ between identical runs.
TIMING_KEYS = ("wall_time_s", "real_time_factor", "oracle_wall_time_s", "oracle_real_time_factor")


# ----------------------------------------------------------------------------------------------
# Grid axes


@dataclasses.dataclass(frozen=True)
class AxisKind:
    """How a grid axis maps onto a perturbation: `perturbation.field` takes the axis's values.

    primary: the axis makes the perturbation (the others only tune one made by a primary axis);
    minimum / strict: the smallest allowed value (strict: exclusive), None for any;
    label: the axis in plots and reports, with its unit.
    """

    name: str
    perturbation: type[Perturbation]
    field: str
    primary: bool
    label: str
    minimum: float | None = None
    strict: bool = False

    @property
    def categorical(self) -> bool:
        return self.perturbation is AlternateRoute


AXES: dict[str, AxisKind] = {a.name: a for a in (
    AxisKind("delay", TimeShift, "delay_s", True, "influencer delay (s)"),
    AxisKind("speed", SpeedScale, "factor", True, "influencer speed factor", 0.0, strict=True),
    AxisKind("stop_at", StopAndWait, "at_m", True, "influencer stops at (m along its path)", 0.0),
    AxisKind("stop_wait", StopAndWait, "wait_s", False, "influencer stop duration (s)", 0.0),
    AxisKind("brake_at", HardBrake, "at_s", True, "influencer brakes at (s)", 0.0),
    AxisKind("brake_decel", HardBrake, "decel_mps2", False, "influencer braking (m/s^2)", 0.0, strict=True),
    AxisKind("brake_to", HardBrake, "to_speed_mps", False, "influencer brakes to (m/s)", 0.0),
    AxisKind("brake_hold", HardBrake, "hold_s", False, "influencer holds the braked speed (s)", 0.0),
    AxisKind("offset", LateralOffset, "offset_m", True, "influencer lateral offset (m, left +)"),
    AxisKind("gap", GapAcceptance, "factor", True, "influencer critical-gap factor", 0.0, strict=True),
    AxisKind("route", AlternateRoute, "route", True, "influencer route"),
)}
# The order in which one variant's perturbations are composed: the oracle re-drive and the route
# swap make a new plan, the timing changes re-time its path, the offset moves it last.
COMPOSE_ORDER: tuple[type[Perturbation], ...] = (GapAcceptance, AlternateRoute, TimeShift, SpeedScale, StopAndWait,
                                                 HardBrake, LateralOffset)


@dataclasses.dataclass(frozen=True)
class GridAxis:
    """One swept parameter: an `AXES` name and its values (floats; route names for `route`)."""

    name: str
    values: tuple[AxisValue, ...]

    @property
    def kind(self) -> AxisKind:
        return AXES[self.name]

    @property
    def label(self) -> str:
        return self.kind.label

    @property
    def categorical(self) -> bool:
        return self.kind.categorical

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "values": list(self.values)}


def _known_axes() -> str:
    return ", ".join(AXES)


def _number(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SpecError(f"{where}: {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise SpecError(f"{where}: expected a finite number, got {text.strip()!r}")
    return value


def _range_values(spec: str, where: str) -> tuple[float, ...]:
    parts = spec.split(":")
    if len(parts) != 3:
        raise SpecError(f"{where}: expected start:stop:step (an inclusive range), got {spec!r}")
    start, stop, step = (_number(p, where) for p in parts)
    if step <= 0:
        raise SpecError(f"{where}: the step must be positive, got {step:g}")
    if stop < start:
        raise SpecError(f"{where}: the range ends ({stop:g}) before it starts ({start:g})")
    count = math.floor((stop - start) / step + 1e-9) + 1
    if count > MAX_AXIS_VALUES:
        raise SpecError(f"{where}: {count} values, more than the {MAX_AXIS_VALUES} an axis may have")
    return tuple(round(start + k * step, 10) + 0.0 for k in range(count))  # + 0.0: no -0.0


def parse_grid(expression: str) -> GridAxis:
    """`NAME=start:stop:step` (inclusive), `NAME=v1,v2,...`, or `route=name1,name2` -> a `GridAxis`.

    Raises `SpecError` naming the expression: an unknown axis, a malformed range or number, a
    duplicate or out-of-range value."""
    if not isinstance(expression, str):
        raise SpecError(f"grid: expected a string like 'delay=-2:2:0.5', got {type(expression).__name__}")
    name, sep, spec = expression.partition("=")
    name, spec = name.strip(), spec.strip()
    if not sep or not name:
        raise SpecError(f"grid {expression!r}: expected NAME=VALUES, e.g. 'delay=-2:2:0.5' (axes: {_known_axes()})")
    kind = AXES.get(name)
    if kind is None:
        raise SpecError(f"grid {expression!r}: unknown axis {name!r} (known: {_known_axes()})")
    where = f"grid {name}"
    if not spec:
        raise SpecError(f"{where}: no values given")
    values: tuple[AxisValue, ...]
    if kind.categorical:
        names = tuple(v.strip() for v in spec.split(","))
        if any(not v for v in names):
            raise SpecError(f"{where}: empty route name in {spec!r}")
        values = names
    elif ":" in spec:
        values = _range_values(spec, where)
    else:
        values = tuple(_number(v, where) + 0.0 for v in spec.split(","))
    if len(set(values)) != len(values):
        repeated = next(v for v in values if values.count(v) > 1)
        raise SpecError(f"{where}: value {repeated!r} is given twice")
    if kind.minimum is not None:
        for v in values:
            assert isinstance(v, float)
            if v < kind.minimum or (kind.strict and v == kind.minimum):
                bound = ">" if kind.strict else ">="
                raise SpecError(f"{where}: {v:g} is out of range (expected {bound} {kind.minimum:g})")
    return GridAxis(name, values)


def parse_grids(expressions: Sequence[str | GridAxis]) -> tuple[GridAxis, ...]:
    """Several grid axes (expressions or `GridAxis`), checked together: at least one, no axis twice,
    every tuning axis (e.g. `stop_wait`) with its primary one (`stop_at`), not too many variants."""
    axes = tuple(e if isinstance(e, GridAxis) else parse_grid(e) for e in expressions)
    if not axes:
        raise SpecError("grid: no axes given (e.g. --grid 'delay=-2:2:0.5')")
    names = [a.name for a in axes]
    for a in axes:
        if a.name not in AXES:
            raise SpecError(f"grid {a.name}: unknown axis (known: {_known_axes()})")
        if not a.values:
            raise SpecError(f"grid {a.name}: no values given")
        if names.count(a.name) > 1:
            raise SpecError(f"grid {a.name}: the axis is given twice")
    for a in axes:
        if not a.kind.primary:
            primary = next(k.name for k in AXES.values() if k.perturbation is a.kind.perturbation and k.primary)
            if primary not in names:
                raise SpecError(f"grid {a.name}: needs a {primary} axis too (e.g. --grid '{primary}=20'), which "
                                f"places the {a.kind.perturbation.kind} it tunes")
    total = math.prod(len(a.values) for a in axes)
    if total > MAX_VARIANTS:
        raise SpecError(f"grid: {total} variants, more than the {MAX_VARIANTS} a sweep may have")
    return axes


@dataclasses.dataclass(frozen=True)
class Variant:
    """One point of the grid: `values` are (axis name, value) pairs in the axes' order."""

    index: int
    values: tuple[tuple[str, AxisValue], ...]

    @property
    def id(self) -> str:
        return f"v{self.index:04d}"

    @property
    def perturbation(self) -> Perturbation:
        return variant_perturbation(dict(self.values))


def variant_perturbation(values: Mapping[str, AxisValue]) -> Perturbation:
    """The perturbation of one grid point (axis name -> value): one per perturbation kind, composed
    in `COMPOSE_ORDER`; a kind's fields without an axis keep their defaults."""
    fields: dict[type[Perturbation], dict[str, AxisValue]] = {}
    for name, value in values.items():
        kind = AXES[name]
        fields.setdefault(kind.perturbation, {})[kind.field] = value
    parts = [cls(**fields[cls]) for cls in COMPOSE_ORDER if cls in fields]
    return parts[0] if len(parts) == 1 else Compose(tuple(parts))


def grid_variants(axes: Sequence[GridAxis]) -> list[Variant]:
    """The cartesian product of the axes, the first axis varying slowest."""
    names = [a.name for a in axes]
    return [Variant(i, tuple(zip(names, combo))) for i, combo in enumerate(itertools.product(*(a.values for a in axes)))]


def check_axes_fit_scene(axes: Sequence[GridAxis], scene: SimScene, context: PerturbationContext) -> None:
    """Fail before any work when an axis cannot apply to the scene: an unknown route, a route that does
    not start where the influencer is, a gap axis on a scene without an oracle."""
    for axis in axes:
        if axis.name == "gap" and context.replan is None:
            raise SpecError(f"grid gap: scene {scene.name} has no oracle to re-drive its influencer")
        if axis.name != "route":
            continue
        for route in axis.values:
            try:
                AlternateRoute(str(route)).apply(scene.influencer_plan, context)
            except InfeasiblePlanError:
                continue  # a property of this variant, recorded as such
            except SpecError as err:
                raise SpecError(f"grid route: {err}") from None


# ----------------------------------------------------------------------------------------------
# Configuration and the sweep's definition


class Backend(enum.Enum):
    LOCAL = "local"  # a process pool on this machine (spawn)
    RAY = "ray"  # Ray tasks (optional: pip install 'm2i-sim[ray]')

    @staticmethod
    def parse(name: str) -> Backend:
        try:
            return Backend(name)
        except ValueError:
            raise SpecError(f"backend: unknown backend {name!r} (known: {', '.join(b.value for b in Backend)})") from None


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """How a sweep runs.

    policy: the reactor policy swept (m2i, marginal, oracle, idm or cv).
    oracle: also run the oracle reactor under every variant and score fidelity against it.
    learned: the learned policies' replanning (its seed draws sampled modes).
    rollout: the closed-loop settings.
    checkpoints: model directory (None: the shipped checkpoints).
    backend, workers: where chunks run (workers: processes, or Ray tasks at a time).
    batch_size: variants per chunk (the unit of work of a worker), replanned in lockstep (one batched
      forward per round).
    batched: False runs every variant of a chunk alone with `rollout` (the unbatched baseline).
    recording: write sweep.rrd (every variant's rollouts).
    """

    policy: PolicyKind = PolicyKind.M2I
    oracle: bool = False
    learned: LearnedPolicyConfig = dataclasses.field(default_factory=LearnedPolicyConfig)
    rollout: RolloutConfig = dataclasses.field(default_factory=RolloutConfig)
    checkpoints: Path | None = None
    backend: Backend = Backend.LOCAL
    workers: int = 1
    batch_size: int = 16
    batched: bool = True
    recording: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.policy, PolicyKind) or self.policy not in REACTOR_POLICIES:
            known = ", ".join(k.value for k in REACTOR_POLICIES)
            raise SpecError(f"policy: expected a reactor policy ({known}), got {self.policy!r}")
        if not isinstance(self.backend, Backend):
            raise SpecError(f"backend: expected a Backend, got {self.backend!r}")
        for name in ("workers", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SpecError(f"{name}: expected an integer >= 1, got {value!r}")

    @property
    def learned_policy(self) -> bool:
        return self.policy in LEARNED


def _plain(value: Any) -> Any:
    """Dataclasses, enums, paths and tuples as JSON-ready values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _models_identity(config: SweepConfig) -> dict[str, Any] | None:
    """The checkpoints' content hashes (None for policies without a model): the same models in another
    directory are the same sweep."""
    if not config.learned_policy:
        return None
    from m2i_sim.predict.checkpoints import CHECKPOINT_FILES, REACTOR_FILE, checkpoint_dir

    directory = checkpoint_dir(config.checkpoints)
    names = sorted(CHECKPOINT_FILES.values()) + ([REACTOR_FILE] if (directory / REACTOR_FILE).is_file() else [])
    return {"sha256": {name: _sha256_file(directory / name) for name in names}}


def sweep_definition(spec_path: Path, scene: SimScene, axes: Sequence[GridAxis], config: SweepConfig) -> dict[str, Any]:
    """What decides a sweep's results (stored in sweep.json and compared on resume): the spec's
    content, the axes, the policy, the oracle flag, the learned and rollout settings, the models.
    Workers, backend and batch size are left out: they do not change the results."""
    return {
        "format": SWEEP_FORMAT, "version": SWEEP_VERSION,
        "spec": {"name": scene.name, "sha256": _sha256_file(spec_path)},
        "axes": [a.as_dict() for a in axes],
        "policy": config.policy.value, "oracle": config.oracle,
        "learned": _plain(config.learned) if config.learned_policy else None,
        "rollout": _plain(config.rollout),
        "models": _models_identity(config),
    }


def definition_hash(definition: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(definition, sort_keys=True).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------------------------
# Running one chunk of variants


@dataclasses.dataclass(frozen=True, eq=False)
class VariantOutcome:
    """One variant, finished: its row (JSON-ready) and its rollouts (label -> Rollout, e.g.
    "v0003" and "v0003-oracle"; empty for infeasible and failed variants)."""

    index: int
    row: dict[str, Any]
    rollouts: dict[str, Rollout]


@dataclasses.dataclass(frozen=True)
class ChunkTask:
    """Variants of one spec to run together (what a worker receives)."""

    spec_path: str
    variants: tuple[Variant, ...]
    config: SweepConfig


def _json_value(value: Any) -> Any:
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_value(v) for v in value]
    return value


def _error_text(err: BaseException) -> str:
    frames = traceback.extract_tb(err.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    return f"{type(err).__name__}: {err}{where}"


def variant_plan(scene: SimScene, variant: Variant, context: PerturbationContext,
                 horizon_steps: int | None = None) -> Plan:
    """The influencer's plan under the variant; `InfeasiblePlanError` when the perturbation asks too
    much of the vehicle or leaves a plan that ends before the horizon (None: the scene's)."""
    perturbation = variant.perturbation
    plan = perturbation.apply(scene.influencer_plan, context)
    horizon_s = (horizon_steps or scene.horizon_steps) * scene.dt_s
    if plan.end_s < horizon_s - 1e-6:
        raise InfeasiblePlanError(f"{perturbation.name}: the plan ends at {plan.end_s:.1f} s, before the "
                                  f"{horizon_s:.1f} s horizon")
    return plan


def _base_row(variant: Variant, config: SweepConfig) -> dict[str, Any]:
    return {"variant": variant.id, "index": variant.index, **dict(variant.values),
            "perturbation": variant.perturbation.name, "status": "ok", "outcome": None, "error": None,
            "policy": config.policy.value}


def _conflict_entry_s(scene: SimScene, result: Rollout) -> tuple[float, float]:
    """When the influencer and the reactor first enter their conflict area (seconds after now; nan:
    never), with the same conflict area as the PET of `score_rollout`."""
    from m2i_sim.metrics.compliance import post_encroachment

    a, b = result.influencer, result.reactor
    ci = result.current_index
    xy, heading, valid = result.xy_m[:, ci:], result.heading_rad[:, ci:], result.valid[:, ci:]
    pet = post_encroachment(xy[a], heading[a], float(result.length_m[a]), float(result.width_m[a]), valid[a],
                            xy[b], heading[b], float(result.length_m[b]), float(result.width_m[b]), valid[b],
                            float(result.t_s[1] - result.t_s[0]), path_a_xy_m=path_ahead(scene, a, result),
                            path_b_xy_m=path_ahead(scene, b, result))
    return pet.entry_a_s, pet.entry_b_s


def _scores(scene: SimScene, result: Rollout, reference: Rollout | None, area: Any) -> dict[str, Any]:
    score = score_rollout(scene, result, reference, area).as_dict()
    influencer_entry_s, reactor_entry_s = _conflict_entry_s(scene, result)
    score["influencer_entry_s"], score["reactor_entry_s"] = influencer_entry_s, reactor_entry_s
    return score


def outcome_of(row: Mapping[str, Any]) -> str:
    """A row's outcome in words: its status when not ok, else collision / reactor first /
    reactor yields / no conflict."""
    if row.get("status") != "ok":
        return str(row.get("status"))
    if row.get("reactor_collided"):
        return "collision (unavoidable)" if row.get("collision_unavoidable") else "collision"
    return {"reactor": "reactor first", "influencer": "reactor yields"}.get(str(row.get("passed_first")),
                                                                            "no conflict")


def _simulate(items: Sequence[tuple[int, SimScene]], kind: PolicyKind, config: SweepConfig, predictor: Any,
              batched: bool) -> dict[int, Rollout | BaseException]:
    """Roll out each (index, scene) with the reactor `kind`: learned ones in lockstep when `batched`
    (if that fails, each alone, so that one failing variant fails alone)."""
    def one(scene: SimScene) -> Rollout:
        return rollout(scene, make_policies(scene, kind, predictor=predictor, learned=config.learned), config.rollout)

    if batched and kind in LEARNED and len(items) > 1:
        try:
            batch = [(scene, make_policies(scene, kind, predictor=predictor, learned=config.learned), config.rollout)
                     for _, scene in items]
            return {index: result for (index, _), result in zip(items, rollout_batched(batch))}
        except Exception as err:  # noqa: BLE001 - isolated below, variant by variant
            print(f"m2i-sim: a batch of {len(items)} variants failed ({type(err).__name__}: {err}); running them "
                  f"one by one", file=sys.stderr)
    out: dict[int, Rollout | BaseException] = {}
    for index, scene in items:
        try:
            out[index] = one(scene)
        except Exception as err:  # noqa: BLE001 - a failing variant is recorded, the sweep goes on
            out[index] = err
    return out


def _load_predictor(config: SweepConfig) -> Any:
    return load_predictor(config.checkpoints) if config.learned_policy else None


def run_chunk(task: ChunkTask) -> list[VariantOutcome]:
    """Run one chunk of variants (in this process): plans, rollouts (batched), oracle rollouts, rows."""
    with single_torch_thread():
        return _run_chunk(task)


def _variant_scenes(scene: SimScene, variants: Sequence[Variant], rows: Mapping[int, dict[str, Any]],
                    config: SweepConfig) -> list[tuple[int, SimScene]]:
    """(index, scene under the variant's plan) of each variant whose plan can be made; the others'
    rows get status infeasible or error."""
    context = perturbation_context(scene)
    scenes = []
    for variant in variants:
        row = rows[variant.index]
        try:
            plan = variant_plan(scene, variant, context, config.rollout.horizon_steps)
            scenes.append((variant.index, scene.with_plan(plan)))
        except InfeasiblePlanError as err:
            row["status"], row["error"] = "infeasible", str(err)
        except Exception as err:  # noqa: BLE001 - a failing variant is recorded, the sweep goes on
            row["status"], row["error"] = "error", _error_text(err)
    return scenes


def _scored(variant: Variant, scene: SimScene, result: Rollout, reference: Rollout | None,
            area: Any) -> tuple[dict[str, Any], dict[str, Rollout]]:
    """A variant's scores (the reactor's, against the oracle's with `reference`, and the oracle
    reactor's own prefixed `oracle_`) and its rollouts by recording label."""
    scores = _scores(scene, result, reference, area)
    rollouts = {variant.id: result}
    if reference is not None:
        own = _scores(scene, reference, None, area)
        scores.update({f"oracle_{k}": v for k, v in own.items()})
        if reference is not result:
            rollouts[f"{variant.id}-oracle"] = reference
    return scores, rollouts


def _escape_columns(scene: SimScene, row: Mapping[str, Any]) -> dict[str, Any]:
    """`collision_unavoidable` and `escape` (the first escape that clears the influencer's plan) when
    the reactor or the oracle reactor collided; None otherwise, or without a route to escape along."""
    check = (check_escapes(scene) if row.get("reactor_collided") or row.get("oracle_reactor_collided")
             else None)
    if check is None:
        return {"collision_unavoidable": None, "escape": None}
    return {"collision_unavoidable": check.unavoidable, "escape": check.escape}


def _run_chunk(task: ChunkTask) -> list[VariantOutcome]:
    config = task.config
    scene = load_spec(task.spec_path)
    area = scene_drivable_area(scene)
    rows = {v.index: _base_row(v, config) for v in task.variants}
    scenes = _variant_scenes(scene, task.variants, rows, config)
    results = _simulate(scenes, config.policy, config, _load_predictor(config), config.batched)
    references: dict[int, Rollout | BaseException] = {}
    if config.oracle:
        references = (results if config.policy is PolicyKind.ORACLE
                      else _simulate(scenes, PolicyKind.ORACLE, config, None, False))
    by_index = dict(scenes)
    outcomes = []
    for variant in task.variants:
        row, rollouts = rows[variant.index], {}
        result, reference = results.get(variant.index), references.get(variant.index)
        failure = next((r for r in (result, reference) if isinstance(r, BaseException)), None)
        if row["status"] == "ok" and failure is not None:
            row["status"], row["error"] = "error", _error_text(failure)
        elif row["status"] == "ok":
            assert isinstance(result, Rollout)
            try:
                scores, rollouts = _scored(variant, by_index[variant.index], result,
                                           reference if isinstance(reference, Rollout) else None, area)
                row.update(scores)
                row.update(_escape_columns(by_index[variant.index], row))
            except Exception as err:  # noqa: BLE001 - a failing variant is recorded, the sweep goes on
                row["status"], row["error"], rollouts = "error", _error_text(err), {}
        row["outcome"] = outcome_of(row)
        outcomes.append(VariantOutcome(variant.index, _json_value(row), rollouts))
    return outcomes


def chunk_variants(variants: Sequence[Variant], batch_size: int) -> list[tuple[Variant, ...]]:
    """Variants grouped by `index // batch_size` (the same chunks whatever runs them), in order."""
    groups: dict[int, list[Variant]] = {}
    for v in variants:
        groups.setdefault(v.index // batch_size, []).append(v)
    return [tuple(groups[k]) for k in sorted(groups)]


# ----------------------------------------------------------------------------------------------
# Backends: each yields the outcomes of chunks as they finish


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


# ----------------------------------------------------------------------------------------------
# The output directory: checking it, finding finished variants, writing one


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FormatError(f"{path}: not a readable JSON file ({err}); delete it to recompute it") from None


def _differences(stored: Mapping[str, Any], wanted: Mapping[str, Any]) -> list[str]:
    keys = sorted(set(stored) | set(wanted))
    out = []
    for key in keys:
        if key == "spec":
            a, b = stored.get(key) or {}, wanted.get(key) or {}
            if a.get("sha256") != b.get("sha256"):
                out.append("spec (its content)")
            elif a != b:
                out.append("spec")
        elif stored.get(key) != wanted.get(key):
            out.append(key)
    return out


def _prepare_directory(layout: SweepLayout, definition: Mapping[str, Any], spec_path: Path, resume: bool,
                       num_variants: int) -> None:
    """Check `layout.root` can take this sweep (new, empty, or this sweep with `resume`) and store
    its definition. Raises `SpecError` naming the directory and what differs."""
    root = layout.root
    if root.exists() and not root.is_dir():
        raise SpecError(f"--out {root}: exists and is not a directory")
    entries = [p for p in root.iterdir()] if root.is_dir() else []
    if entries:
        if not layout.definition.is_file():
            raise SpecError(f"--out {root}: not empty and not a sweep directory (no sweep.json); choose another "
                            f"--out or empty it")
        stored = _read_json(layout.definition)
        if not isinstance(stored, dict) or stored.get("format") != SWEEP_FORMAT:
            raise FormatError(f"{layout.definition}: not a sweep definition (format {SWEEP_FORMAT!r})")
        stored_definition = stored.get("definition", {})
        differs = _differences(stored_definition, definition)
        done = len(list(layout.variants.glob("v*.json"))) if layout.variants.is_dir() else 0
        if differs and resume:
            raise SpecError(f"--resume: {root} holds another sweep (it differs in: {', '.join(differs)}); rerun "
                            f"with that sweep's spec and grids, or choose another --out")
        if differs:
            raise SpecError(f"--out {root}: already holds a different sweep (it differs in: {', '.join(differs)}); "
                            f"choose another --out or delete it")
        if not resume:
            raise SpecError(f"--out {root}: already holds this sweep ({done} of {num_variants} variants done); pass "
                            f"--resume to finish it, or choose another --out")
    else:
        root.mkdir(parents=True, exist_ok=True)
    layout.variants.mkdir(exist_ok=True)
    for stray in layout.variants.glob(".*.tmp-*"):  # left by a run killed while writing
        stray.unlink(missing_ok=True)
    write_json_atomically(layout.definition, {"format": SWEEP_FORMAT, "version": SWEEP_VERSION,
                                              "hash": definition_hash(definition), "spec_path": str(spec_path),
                                              "definition": definition})


def _finished_rows(layout: SweepLayout, variants: Sequence[Variant], sweep_hash: str) -> dict[int, dict[str, Any]]:
    """The rows of finished variants on disk (index -> row), each checked to belong to this sweep."""
    by_id = {v.id: v for v in variants}
    rows: dict[int, dict[str, Any]] = {}
    for path in sorted(layout.variants.glob("v*.json")):
        if not VARIANT_FILE_RE.fullmatch(path.name):
            continue
        data = _read_json(path)
        if not isinstance(data, dict) or not isinstance(data.get("row"), dict):
            raise FormatError(f"{path}: not a sweep variant record; delete it to recompute it")
        variant = by_id.get(path.stem)
        if variant is None or data.get("sweep") != sweep_hash or data["row"].get("variant") != path.stem:
            raise FormatError(f"{path}: does not belong to this sweep (sweep {data.get('sweep')!r}, expected "
                              f"{sweep_hash!r}); delete it to recompute it")
        rows[variant.index] = data["row"]
    return rows


def _write_outcome(layout: SweepLayout, outcome: VariantOutcome, sweep_hash: str) -> None:
    """A finished variant: its rollouts first, then its row (whose presence marks it done)."""
    variant_id = outcome.row["variant"]
    if outcome.rollouts:
        save_rollouts(layout.rollouts(variant_id), outcome.rollouts)
    write_json_atomically(layout.row(variant_id), {"sweep": sweep_hash, "row": outcome.row})

# ----------------------------------------------------------------------------------------------
# The sweep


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
    """Run every variant of the grid on the spec (see the module docstring) and write the outputs.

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
    _prepare_directory(layout, definition, spec_path, resume, len(variants))
    done = _finished_rows(layout, variants, sweep_hash)
    todo = [v for v in variants if v.index not in done]
    tasks = [ChunkTask(str(spec_path), chunk, config) for chunk in chunk_variants(todo, config.batch_size)]
    computed: list[str] = []
    simulate_started = time.perf_counter()
    with tqdm(total=len(todo), desc=f"sweep {scene.name}", unit="variant", file=sys.stderr,
              disable=not progress) as bar:
        for outcomes in BACKENDS[config.backend](tasks, config.workers):
            for outcome in outcomes:
                _write_outcome(layout, outcome, sweep_hash)
                done[outcome.index] = outcome.row
                computed.append(outcome.row["variant"])
            bar.update(len(outcomes))
    simulate_s = time.perf_counter() - simulate_started
    rows = tuple(done[v.index] for v in variants)
    summary = write_outputs(layout, scene, axes, rows, definition, config.recording)
    summary["run"] = {"computed": len(computed), "reused": len(variants) - len(computed),
                      "simulate_s": simulate_s, "wall_s": time.perf_counter() - started,
                      "variants_per_s": len(computed) / simulate_s if computed and simulate_s > 0 else None,
                      "backend": config.backend.value, "workers": config.workers, "batch_size": config.batch_size,
                      "batched": config.batched}
    write_json_atomically(layout.file("summary.json"), _json_value(summary))
    return SweepResult(layout.root, rows, summary, tuple(sorted(computed)),
                       tuple(v.id for v in variants if v.id not in set(computed)))
