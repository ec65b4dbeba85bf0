"""Feature building time per sample, per preset, with and without influencer conditioning.

    python benchmarks/bench_features.py [--samples 100] [--seed 700000]

One process, one thread. Scenes are generated before timing starts; each timed call is one
`build_sample` (marginal: an interacting agent; conditional: the reactor with the influencer's true
future). Also prints `collate` time per sample (in batches of 64) and how far the ground-truth endpoint lies from its
nearest goal candidate (a check that the candidates cover where agents go).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from m2i_sim.features import FeatureConfig, build_sample, collate  # noqa: E402
from m2i_sim.features.training import ground_truth_future  # noqa: E402
from m2i_sim.scenario.synthetic.generator import generate_episode  # noqa: E402

BATCH = 64  # the paper's batch size; collate is timed per batch of this many


def jobs(samples: int, seed: int) -> list[tuple]:
    """(scene, agent, other, influencer future or None) for marginal and conditional timing."""
    out, episode = [], seed
    while len(out) < samples:
        scene = generate_episode(episode)
        episode += 1
        if scene.relation is None or scene.relation.is_none:
            continue
        future, valid = ground_truth_future(scene, scene.relation.influencer)
        out.append((scene, scene.relation.reactor, scene.relation.influencer, future, valid))
    return out


def time_preset(name: str, config: FeatureConfig, work: list[tuple]) -> None:
    build_times, samples = [], []
    for scene, agent, other, future, valid in work:
        kwargs = {"influencer_future_xy_m": future, "influencer_future_valid": valid} if config.conditional else {}
        start = time.perf_counter()
        samples.append(build_sample(scene, agent, config, other=other, **kwargs))
        build_times.append(time.perf_counter() - start)
    collate_times, miss = [], []
    for first in range(0, len(samples), BATCH):
        start = time.perf_counter()
        batch = collate(samples[first:first + BATCH], config)
        collate_times.append((time.perf_counter() - start) / batch.size)
        for b in range(batch.size):
            if batch.goal_target[b] >= 0:
                end = batch.future_m[b][np.flatnonzero(batch.future_valid[b])[-1]]
                miss.append(float(np.hypot(*(batch.goals_m[b, batch.goal_target[b]] - end))))
        del batch
    collate_ms = statistics.median(collate_times) * 1e3
    print(f"{name:18s} build median {statistics.median(build_times) * 1e3:6.2f} ms  "
          f"p90 {np.percentile(build_times, 90) * 1e3:6.2f} ms  collate {collate_ms:5.2f} ms/sample  "
          f"R={config.raster_channels:3d}  endpoint->goal median {np.median(miss):5.2f} m, "
          f"p90 {np.percentile(miss, 90):5.2f} m, >2 m {np.mean(np.array(miss) > 2.0):.0%}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--seed", type=int, default=700_000)
    args = parser.parse_args()
    work = jobs(args.samples, args.seed)
    build_sample(work[0][0], work[0][1], FeatureConfig.cpu())  # warm-up (imports, cv2)
    print(f"{len(work)} samples from scenes with a non-NONE relation (reactor as target)")
    for name, config in (("cpu", FeatureConfig.cpu()), ("cpu conditional", FeatureConfig.cpu(conditional=True)),
                         ("paper", FeatureConfig.paper()), ("paper conditional", FeatureConfig.paper(conditional=True))):
        time_preset(name, config, work)


if __name__ == "__main__":
    main()
