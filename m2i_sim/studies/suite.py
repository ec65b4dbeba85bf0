"""The closed-loop suite: every spec, under seeded perturbations of its influencer plan, for a set
of reactor policies, each scored for compliance and against the oracle reactor under the same plan.

For each spec the suite draws `variants_per_spec` influencer plans with the seed (the spec's own
plan, then delays / advances, speed scales, stops and hard brakes), rolls each out with the oracle
reactor (the reference: the true counterfactual response) and with every other policy, and writes
per policy:
  collision_rate   share of rollouts in which the reactor collides with anyone;
  order_agreement  share in which who passes the pair's conflict area first matches the oracle's;
  fidelity_ade     mean distance (m) between the reactor's and the oracle reactor's trajectories;
and more (min gap, off-road, feasibility), among them fallback_share: the mean share of a learned
reactor's replans that drove a fallback plan (stop, hard stop, hold speed) instead of a predicted mode.
The learned policies' rollouts of one spec run in lockstep, so each replan is one batched forward.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import queue
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.policies.learned import LearnedPolicyConfig
from m2i_sim.policies.perturbations import (
    Compose,
    HardBrake,
    InfeasiblePlanError,
    Perturbation,
    SpeedScale,
    StopAndWait,
    TimeShift,
)
from m2i_sim.sim.rollout import rollout, rollout_batched
from m2i_sim.sim.scene import PolicyKind, SimScene
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import EventKind, Rollout, RolloutConfig
from m2i_sim.sim.workers import load_predictor, one_torch_thread, single_torch_thread
from m2i_sim.studies.drivable_area import scene_drivable_area
from m2i_sim.studies.scoring import SceneScoring

SUITE_POLICIES = (PolicyKind.M2I, PolicyKind.MARGINAL, PolicyKind.CV, PolicyKind.IDM, PolicyKind.ORACLE)
LEARNED = (PolicyKind.M2I, PolicyKind.MARGINAL)


@dataclasses.dataclass(frozen=True)
class SuiteConfig:
    seed: int = 0
    variants_per_spec: int = 8
    policies: tuple[PolicyKind, ...] = SUITE_POLICIES
    workers: int = 1
    checkpoints: Path | None = None
    learned: LearnedPolicyConfig = dataclasses.field(default_factory=LearnedPolicyConfig)
    rollout: RolloutConfig = dataclasses.field(default_factory=RolloutConfig)

    def __post_init__(self) -> None:
        if self.variants_per_spec < 1:
            raise SpecError(f"variants_per_spec: expected at least 1, got {self.variants_per_spec}")
        if self.workers < 1:
            raise SpecError(f"workers: expected at least 1, got {self.workers}")


def default_scenarios_dir() -> Path:
    """`scenarios/` in the working directory, else the one next to the package (a source checkout)."""
    here = Path("scenarios")
    if here.is_dir():
        return here
    return Path(__file__).resolve().parents[2] / "scenarios"


def spec_files(directory: Path) -> list[Path]:
    files = sorted(Path(directory).glob("*.toml"))
    if not files:
        raise SpecError(f"{directory}: no scenario specs (*.toml) found")
    return files


def draw_perturbation(rng: np.random.Generator) -> Perturbation:
    """One random plan perturbation: a delay / advance, a speed scale, a stop or a hard brake."""
    kind = int(rng.integers(4))
    if kind == 0:
        return TimeShift(delay_s=round(float(rng.uniform(-1.5, 2.5)), 2))
    if kind == 1:
        return SpeedScale(factor=round(float(rng.uniform(0.6, 1.4)), 2))
    if kind == 2:
        return StopAndWait(at_m=round(float(rng.uniform(15.0, 40.0)), 1), wait_s=round(float(rng.uniform(0.5, 3.0)), 1))
    return HardBrake(at_s=round(float(rng.uniform(0.5, 3.0)), 1), decel_mps2=round(float(rng.uniform(4.0, 7.0)), 1),
                     to_speed_mps=round(float(rng.uniform(0.0, 5.0)), 1), hold_s=round(float(rng.uniform(0.5, 2.0)), 1))


def variants(scene: SimScene, count: int, seed: int, spec_index: int,
             rollout_config: RolloutConfig) -> tuple[list[tuple[Perturbation, SimScene, Rollout]], int]:
    """The spec's own plan, then `count - 1` random perturbations of it (seeded per spec), each with
    its oracle-reactor rollout (the reference). A perturbation is redrawn when it is not kinematically
    feasible, or when even the oracle reactor cannot avoid a collision under it (the influencer's
    plan alone decides that outcome: nothing to compare a reactor on). Returns the variants and how
    many draws were discarded as unavoidable collisions."""
    rng = np.random.default_rng(np.random.SeedSequence([0x5017E, seed, spec_index]))
    out: list[tuple[Perturbation, SimScene, Rollout]] = []
    unavoidable = 0
    candidate: tuple[Perturbation, SimScene] | None = (Compose(()), scene)
    attempts = 0
    while len(out) < count:
        attempts += 1
        if attempts > 50 * count:
            raise SpecError(f"{scene.name}: could not draw {count} usable perturbations of the influencer plan")
        if candidate is None:
            perturbation = draw_perturbation(rng)
            try:
                plan = perturbation.apply(scene.influencer_plan)
            except InfeasiblePlanError:
                continue
            if plan.end_s < scene.horizon_steps * scene.dt_s:
                continue
            candidate = (perturbation, scene.with_plan(plan))
        perturbation, variant = candidate
        candidate = None
        reference = rollout(variant, make_policies(variant, PolicyKind.ORACLE), rollout_config)
        if any(e.kind is EventKind.COLLISION and variant.reactor in e.agents for e in reference.events):
            unavoidable += 1
            continue
        out.append((perturbation, variant, reference))
    return out, unavoidable


@dataclasses.dataclass(frozen=True)
class _SpecTask:
    path: str
    index: int
    config: SuiteConfig
    finished: Any = None  # a queue (multiprocessing proxy) that hears the number of rollouts each time some finish


def run_spec(task: _SpecTask, predictor: Any = None) -> tuple[list[dict[str, Any]], int]:
    """Every variant x policy rollout of one spec, scored (one row per rollout), and the number of
    perturbations redrawn because the oracle reactor collided under them."""
    config = task.config
    report = (lambda count: None) if task.finished is None else task.finished.put
    scene = load_spec(task.path)
    if predictor is None and any(p in LEARNED for p in config.policies):
        predictor = load_predictor(config.checkpoints)
    drawn, unavoidable = variants(scene, config.variants_per_spec, config.seed, task.index, config.rollout)
    references = [reference for _, _, reference in drawn]
    # found once for the spec (a variant changes only the influencer's plan, not the history or the
    # routes the paths are read from) and reused for every policy; each reference's PET once
    scoring = SceneScoring.of(scene, scene_drivable_area(scene))
    reference_pets = [scoring.pet(reference) for reference in references]
    rows: list[dict[str, Any]] = []
    for kind in config.policies:
        if kind is PolicyKind.ORACLE:
            results = references
        elif kind in LEARNED:
            items = [(v, make_policies(v, kind, predictor=predictor, learned=config.learned), config.rollout)
                     for _, v, _ in drawn]
            results = rollout_batched(items)
        else:
            results = [rollout(v, make_policies(v, kind), config.rollout) for _, v, _ in drawn]
        for k, ((perturbation, _, reference), result) in enumerate(zip(drawn, results)):
            score = scoring.score(result, reference, reference_pet=reference_pets[k])
            rows.append({"spec": scene.name, "variant": k, "perturbation": perturbation.name, "policy": kind.value,
                         **score.as_dict()})
        report(len(drawn))
    return rows, unavoidable


def run_suite(directory: Path, config: SuiteConfig,
              progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run every spec of `directory`; returns the JSON-ready results (summary per policy and rows).

    `progress(done, total)` hears the number of finished rollouts (of specs x variants x policies) as
    they finish, from the worker processes too."""
    files = spec_files(directory)
    names = [load_spec(f).name for f in files]  # fail early, naming the file, before any work starts
    total = len(files) * config.variants_per_spec * len(config.policies)
    counter = _RolloutCounter(total, progress)
    counter.add(0)
    if config.workers == 1:
        with single_torch_thread():
            predictor = load_predictor(config.checkpoints) if any(p in LEARNED for p in config.policies) else None
            results = [run_spec(_SpecTask(str(f), i, config, finished=counter), predictor)
                       for i, f in enumerate(files)]
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Manager() as manager, ProcessPoolExecutor(min(config.workers, len(files), os.cpu_count() or 1),
                                                           mp_context=ctx, initializer=one_torch_thread) as pool:
            finished = manager.Queue()
            futures = [pool.submit(run_spec, _SpecTask(str(f), i, config, finished=finished))
                       for i, f in enumerate(files)]
            while not all(future.done() for future in futures):
                try:
                    counter.add(finished.get(timeout=0.2))
                except queue.Empty:
                    pass
            while not finished.empty():  # what the last tasks reported just before they ended
                counter.add(finished.get())
            results = [future.result() for future in futures]
    rows = [row for spec_rows, _ in results for row in spec_rows]
    unavoidable = sum(spec_unavoidable for _, spec_unavoidable in results)
    return {"seed": config.seed, "variants_per_spec": config.variants_per_spec,
            "specs": names, "num_rollouts": len(rows),
            "redrawn_unavoidable_collisions": unavoidable,
            "learned": {"reactor": config.learned.reactor.value, "mode": config.learned.mode.value,
                        "gate_by_relation": config.learned.gate_by_relation, "replan_hz": config.learned.replan_hz,
                        "clear_of_leaders": config.learned.clear_of_leaders},
            "policies": summarise(rows, config.policies), "rollouts": rows}


class _RolloutCounter:
    """Adds up finished rollouts and tells `progress` (done, total); `put` lets it stand in for the queue."""

    def __init__(self, total: int, progress: Callable[[int, int], None] | None) -> None:
        self.total, self.done, self.progress = total, 0, progress

    def add(self, count: int) -> None:
        self.done += count
        if self.progress is not None:
            self.progress(self.done, self.total)

    put = add


def summarise(rows: Sequence[dict[str, Any]], policies: Sequence[PolicyKind]) -> dict[str, dict[str, float | int]]:
    """Per policy: collision_rate, order_agreement, fidelity_ade (and more), over its rollouts."""
    def mean(mine: Sequence[dict[str, Any]], key: str) -> float | None:
        values = [r[key] for r in mine if r.get(key) is not None]
        return float(np.mean(values)) if values else None

    out: dict[str, dict[str, float | int]] = {}
    for kind in policies:
        mine = [r for r in rows if r["policy"] == kind.value]
        if not mine:
            continue

        out[kind.value] = {
            "num_rollouts": len(mine),
            "collision_rate": mean(mine, "reactor_collided"),
            "order_agreement": mean(mine, "order_agrees"),
            "fidelity_ade": mean(mine, "fidelity_ade_m"),
            "fidelity_fde": mean(mine, "fidelity_fde_m"),
            "pet_abs_difference_s": mean(mine, "pet_abs_difference_s"),
            "min_gap_m": mean(mine, "min_gap_m"),
            "offroad_rate": mean(mine, "reactor_offroad"),
            "feasible_rate": mean(mine, "reactor_feasible"),
            "fallback_share": mean(mine, "reactor_fallback_share"),
            "tracking_error_m": mean(mine, "tracking_error_m"),
            "real_time_factor": mean(mine, "real_time_factor"),
        }
    return out

