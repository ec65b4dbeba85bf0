"""Counterfactual sweep throughput: batched against unbatched replanning, by m2i reactor.

    python benchmarks/bench_sweep.py [--workers 2] [--batch-sizes 8,32] [--repeats 1]
        [--reactor plan_aware|paper|both] [--no-gate] [--checkpoints DIR]

A 64-variant sweep (8 delays x 8 speed factors of the influencer) of scenarios/unprotected_left.toml
with the m2i reactor, run on a warmed-up process pool of `--workers` processes (spawn, one torch
thread each), as `run_sweep` runs it:
  unbatched: every variant of a chunk alone with `rollout` (one model forward per query);
  batched:   the chunk's variants in lockstep with `rollout_batched` (one forward per round).
Both modes are run for each reactor of `--reactor` (default both; `LearnedPolicyConfig.reactor`):
  plan_aware: the plan-aware reactor (the default), one `ReactorPredictor.respond` forward per replan
      (needs reactor.pt in the checkpoint directory);
  paper: the paper's relation gate, then the conditional predictor; `--no-gate` also runs it without
      the gate (learned.gate_by_relation=False), whose per-query relation forward is not batched.
The workers load the models of `--checkpoints` (default: the shipped ones; `SweepConfig.checkpoints`).
Reported per reactor: variants simulated per second (wall clock), CPU seconds per variant (the
workers' own process time, less sensitive to other load on the machine), and that cost against one
m2i rollout of the same reactor alone in this process (the per-variant cost of a sweep); with both
reactors, the plan-aware reactor's CPU seconds per variant against the paper's, mode by mode.
Timing covers the simulation and scoring only: not the pool start, tables, plots or recording.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from m2i_sim.policies.learned import LearnedPolicyConfig, Reactor
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.workers import one_torch_thread
from m2i_sim.studies.sweep import (
    ChunkTask,
    GridAxis,
    SweepConfig,
    chunk_variants,
    grid_variants,
    run_chunk,
)

SPEC = Path(__file__).resolve().parents[1] / "scenarios" / "unprotected_left.toml"
DELAYS_S = tuple(float(v) for v in np.round(np.linspace(-1.5, 2.0, 8), 3))
SPEED_FACTORS = tuple(float(v) for v in np.round(np.linspace(0.65, 1.35, 8), 3))


def one_rollout_s(learned: LearnedPolicyConfig, predictor: M2IPredictor, repeats: int = 3) -> float:
    """Median seconds of one m2i rollout of the spec, alone, in this process (one thread)."""
    one_torch_thread()
    scene = load_spec(SPEC)
    rollout(scene, make_policies(scene, PolicyKind.M2I, predictor=predictor, learned=learned))  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        rollout(scene, make_policies(scene, PolicyKind.M2I, predictor=predictor, learned=learned))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def cpu_timed_chunk(task: ChunkTask) -> tuple[list, float]:
    """`run_chunk` in a worker, with the CPU seconds it took there (less sensitive than wall time to
    other load on the machine)."""
    start = time.process_time()
    outcomes = run_chunk(task)
    return outcomes, time.process_time() - start


def timed_sweep(pool: ProcessPoolExecutor, config: SweepConfig) -> tuple[float, float, int]:
    """Wall seconds and worker CPU seconds to run every chunk of the 64 variants on the pool, and how
    many variants were simulated (the infeasible ones are not)."""
    variants = grid_variants([GridAxis("delay", DELAYS_S), GridAxis("speed", SPEED_FACTORS)])
    tasks = [ChunkTask(str(SPEC), chunk, config) for chunk in chunk_variants(variants, config.batch_size)]
    start = time.perf_counter()
    done = list(pool.map(cpu_timed_chunk, tasks))
    wall = time.perf_counter() - start
    outcomes = [o for chunk, _ in done for o in chunk]
    failed = [o.row for o in outcomes if o.row["status"] == "error"]
    if failed:
        raise RuntimeError(f"{len(failed)} variants failed, e.g. {failed[0]['error']}")
    return wall, sum(cpu for _, cpu in done), sum(o.row["status"] == "ok" for o in outcomes)


def reactor_runs(reactor: str, no_gate: bool) -> list[tuple[str, LearnedPolicyConfig]]:
    """(label, learned config) of every reactor run that `--reactor` and `--no-gate` ask for."""
    runs = []
    if reactor in ("plan_aware", "both"):
        runs.append(("plan-aware", LearnedPolicyConfig(reactor=Reactor.PLAN_AWARE)))
    if reactor in ("paper", "both"):
        runs.append(("paper", LearnedPolicyConfig(reactor=Reactor.PAPER)))
        if no_gate:
            runs.append(("paper, no gate", LearnedPolicyConfig(reactor=Reactor.PAPER, gate_by_relation=False)))
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch-sizes", default="8,32", help="chunk sizes of the batched runs (comma list)")
    parser.add_argument("--repeats", type=int, default=1, help="timed runs per mode (the median is shown)")
    parser.add_argument("--reactor", choices=("plan_aware", "paper", "both"), default="both",
                        help="which m2i reactor(s) to time (LearnedPolicyConfig.reactor)")
    parser.add_argument("--no-gate", action="store_true",
                        help="also time the paper reactor's two modes without the relation gate")
    parser.add_argument("--checkpoints", type=Path, default=None,
                        help="checkpoint directory for this process and the workers (default: the shipped ones)")
    args = parser.parse_args()
    batch_sizes = [int(b) for b in args.batch_sizes.split(",")]
    predictor = M2IPredictor.from_checkpoints(args.checkpoints)
    runs = reactor_runs(args.reactor, args.no_gate)
    if not predictor.has_reactor and any(c.reactor is Reactor.PLAN_AWARE for _, c in runs):
        if args.reactor == "plan_aware":
            parser.error(f"{predictor.checkpoint_dir}: no reactor.pt (the plan-aware reactor); pass --checkpoints DIR")
        print(f"({predictor.checkpoint_dir}: no reactor.pt, the plan-aware reactor is left out)")
        runs = [(label, c) for label, c in runs if c.reactor is not Reactor.PLAN_AWARE]

    ctx = multiprocessing.get_context("spawn")
    print(f"{len(DELAYS_S)} delays x {len(SPEED_FACTORS)} speeds = {len(DELAYS_S) * len(SPEED_FACTORS)} variants of "
          f"{SPEC.name}, m2i reactor ({', '.join(label for label, _ in runs)}), {args.workers} workers (one torch "
          f"thread each), {os.cpu_count()} CPUs, checkpoints {predictor.checkpoint_dir}")
    rows = []
    best_cpu: dict[str, dict[str, float]] = {}  # reactor label -> mode -> CPU s per variant
    with ProcessPoolExecutor(args.workers, mp_context=ctx, initializer=one_torch_thread) as pool:
        start = time.perf_counter()
        variants = grid_variants([GridAxis("delay", (0.0,))])
        for _, learned in runs:  # every reactor's path once in each worker (imports, first forwards)
            warm = SweepConfig(learned=learned, checkpoints=args.checkpoints, batch_size=1)
            list(pool.map(run_chunk, [ChunkTask(str(SPEC), tuple(variants), warm)] * args.workers))
        print(f"pool start and warm-up: {time.perf_counter() - start:.1f} s (not timed below)")
        for label, learned in runs:
            single_s = one_rollout_s(learned, predictor)
            modes = [("unbatched (rollout each)", SweepConfig(learned=learned, checkpoints=args.checkpoints,
                                                              batched=False, batch_size=max(batch_sizes)))]
            modes += [(f"batched, chunks of {b}", SweepConfig(learned=learned, checkpoints=args.checkpoints,
                                                              batch_size=b)) for b in batch_sizes]
            results: dict[str, list[tuple[float, float, int]]] = {}
            for _ in range(args.repeats):  # interleaved, so that load from elsewhere hits every mode alike
                for name, config in modes:
                    results.setdefault(name, []).append(timed_sweep(pool, config))
            for name, _ in modes:
                wall = statistics.median(w for w, _, _ in results[name])
                cpu = statistics.median(c for _, c, _ in results[name])
                simulated = results[name][0][2]
                rows.append((f"{label}: {name}", simulated, wall, simulated / wall, cpu / simulated,
                             cpu / simulated / single_s))
                best_cpu.setdefault(label, {})[name] = cpu / simulated
            base = rows[-len(modes)]
            best = max(rows[-len(modes) + 1:], key=lambda r: r[3])
            print(f"{label}: one m2i rollout alone {single_s:.3f} s; best batched / "
                  f"unbatched: {best[3] / base[3]:.2f}x in variants/s, {base[4] / best[4]:.2f}x in CPU s/variant")
    print()
    print(f"{'mode':<48} {'variants':>8} {'wall s':>8} {'variants/s':>11} {'CPU s/variant':>14} {'/ one rollout':>14}")
    for name, simulated, wall, rate, cpu, ratio in rows:
        print(f"{name:<48} {simulated:>8d} {wall:>8.2f} {rate:>11.2f} {cpu:>14.3f} {ratio:>14.2f}")
    if "plan-aware" in best_cpu and "paper" in best_cpu:
        print("plan-aware / paper, CPU s per variant: " + ", ".join(
            f"{name} {best_cpu['plan-aware'][name] / best_cpu['paper'][name]:.2f}x" for name in best_cpu["paper"]))


if __name__ == "__main__":
    main()
