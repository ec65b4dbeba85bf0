"""Running a chunk of variants: their plans, their rollouts (batched), the oracle's, their rows.

Variants run in chunks of `batch_size` consecutive variants (fixed by index, so the chunks, and
with them every batched forward, are the same for any number of workers); a chunk's learned
reactors replan in lockstep, all their queries answered by one batched model forward per round
(`rollout_batched`). Its influencer plan is rolled out with the reactor policy and, with `oracle`,
with the oracle reactor (the true counterfactual response) to score fidelity. A variant that fails
is a row with status infeasible or error, never an exception.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from m2i_sim.json_values import json_value
from m2i_sim.policies.perturbations import InfeasiblePlanError, PerturbationContext
from m2i_sim.policies.plan import Plan
from m2i_sim.sim.rollout import rollout, rollout_batched
from m2i_sim.sim.scene import PolicyKind, SimScene
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec, perturbation_context
from m2i_sim.sim.types import Rollout
from m2i_sim.sim.workers import load_predictor, single_torch_thread
from m2i_sim.studies.drivable_area import scene_drivable_area
from m2i_sim.studies.scoring import SceneScoring
from m2i_sim.studies.suite import LEARNED
from m2i_sim.studies.sweep.config import SweepConfig
from m2i_sim.studies.sweep.grid import Variant
from m2i_sim.studies.sweep.rows import base_row, error_text, escape_columns, outcome_of, scored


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
            row["status"], row["error"] = "error", error_text(err)
    return scenes


def _run_chunk(task: ChunkTask) -> list[VariantOutcome]:
    config = task.config
    scene = load_spec(task.spec_path)
    # the scene's paths and drivable area, found once: a variant changes only the influencer's plan
    scoring = SceneScoring.of(scene, scene_drivable_area(scene))
    rows = {v.index: base_row(v, config) for v in task.variants}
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
            row["status"], row["error"] = "error", error_text(failure)
        elif row["status"] == "ok":
            assert isinstance(result, Rollout)
            try:
                scores, rollouts = scored(variant, scoring, result,
                                          reference if isinstance(reference, Rollout) else None)
                row.update(scores)
                row.update(escape_columns(by_index[variant.index], row))
            except Exception as err:  # noqa: BLE001 - a failing variant is recorded, the sweep goes on
                row["status"], row["error"], rollouts = "error", error_text(err), {}
        row["outcome"] = outcome_of(row)
        outcomes.append(VariantOutcome(variant.index, json_value(row), rollouts))
    return outcomes


def chunk_variants(variants: Sequence[Variant], batch_size: int) -> list[tuple[Variant, ...]]:
    """Variants grouped by `index // batch_size` (the same chunks whatever runs them), in order."""
    groups: dict[int, list[Variant]] = {}
    for v in variants:
        groups.setdefault(v.index // batch_size, []).append(v)
    return [tuple(groups[k]) for k in sorted(groups)]
