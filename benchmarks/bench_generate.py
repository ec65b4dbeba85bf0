"""Scenes generated per second per core, per family and for the default mix.

    python benchmarks/bench_generate.py [--scenes 200] [--seed 500000]

Runs in one process with one thread (one core); route tables are built before timing starts.
Prints the median of three repeats per family.
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from m2i_sim.scenario.synthetic.generator import DEFAULT_FAMILIES, generate_episode  # noqa: E402
from m2i_sim.scenario.synthetic.layouts import Family  # noqa: E402
from m2i_sim.scenario.synthetic.routes import route_tables  # noqa: E402


def rate(families: tuple[Family, ...], scenes: int, seed: int, rejections: collections.Counter[str]) -> float:
    start = time.perf_counter()
    for episode in range(seed, seed + scenes):
        generate_episode(episode, families, rejections)
    return scenes / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=500_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    start = time.perf_counter()
    for family in Family:
        route_tables(family)
    print(f"route tables for {len(Family)} families: {time.perf_counter() - start:.2f} s (once per process)")
    print(f"{'families':<14} {'scenes/s/core':>14}  rejected draws per scene (median of {args.repeats}, {args.scenes} scenes each)")
    mixes = [(f.value, (f,)) for f in Family] + [("default mix", DEFAULT_FAMILIES)]
    for name, families in mixes:
        rejections: collections.Counter[str] = collections.Counter()
        rates = [rate(families, args.scenes, args.seed + r * args.scenes, rejections) for r in range(args.repeats)]
        total = args.scenes * args.repeats
        why = ", ".join(f"{reason} {count / total:.2f}" for reason, count in rejections.most_common()) or "none"
        print(f"{name:<14} {statistics.median(rates):>14.1f}  {why}")


if __name__ == "__main__":
    main()
