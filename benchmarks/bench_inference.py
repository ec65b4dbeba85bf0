"""M2I inference speed on one CPU thread, on real (synthetic) scenes with random-init models.

    python benchmarks/bench_inference.py [--preset cpu|paper] [--scenes 4] [--repeats 30] [--pairs 16]

Reported (p50 / p90 over repeats, milliseconds):
  relation+conditional, with features: build the relation sample and the reactor's conditional sample
      (true influencer future), collate, both `predict` calls, batch 1 each: what one closed-loop replan
      of a reactor costs when the influencer plan is given.
  relation+conditional, model only: the same two `predict` calls on pre-built batches.
  M2I predict_pair: relation -> influencer marginal -> N = 6 reactor conditionals in one batch ->
      selector (relation forced to non-NONE so the conditional branch always runs).
  predict_pairs throughput: `--pairs` pairs in one call (one forward per model), pairs per second.
Random weights give the same cost as trained ones (goal NMS aside), so this needs no checkpoint.
"""

from __future__ import annotations

import argparse
import os
import statistics

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import torch  # noqa: E402

from m2i_sim.features import FeatureConfig, build_sample, collate  # noqa: E402
from m2i_sim.features.training import ground_truth_future  # noqa: E402
from m2i_sim.features.vectors import NUM_CHANNELS  # noqa: E402
from m2i_sim.models import ModelConfig, RelationPredictor, TrajectoryPredictor  # noqa: E402
from m2i_sim.predict import M2IPredictor  # noqa: E402
from m2i_sim.scenario.synthetic.generator import generate_episode  # noqa: E402
from m2i_sim.scenario.types import Relation  # noqa: E402
from timing import p50_p90_ms, timed  # noqa: E402  (benchmarks/timing.py)


def percentiles_ms(samples_s: list[float]) -> str:
    p50, p90 = p50_p90_ms(samples_s)
    return f"p50 {p50:7.2f} ms   p90 {p90:7.2f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=("cpu", "paper"), default="cpu")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--pairs", type=int, default=16)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    make_features = FeatureConfig.paper if args.preset == "paper" else FeatureConfig.cpu
    make_model = ModelConfig.paper if args.preset == "paper" else ModelConfig.cpu
    marginal_f, conditional_f = make_features(False), make_features(True)
    marginal_c = make_model(NUM_CHANNELS, marginal_f.raster_channels)
    conditional_c = make_model(NUM_CHANNELS, conditional_f.raster_channels)
    relation = RelationPredictor(marginal_c).eval()
    marginal = TrajectoryPredictor(marginal_c).eval()
    conditional = TrajectoryPredictor(conditional_c).eval()
    predictor = M2IPredictor(relation, marginal, conditional, marginal_f, marginal_f, conditional_f)
    params = sum(p.numel() for p in conditional.parameters())
    scenes = [generate_episode(seed) for seed in range(args.scenes)]
    print(f"preset {args.preset}: {params / 1e3:.0f}k parameters per trajectory model, {args.scenes} scenes, "
          f"{args.repeats} repeats, torch threads {torch.get_num_threads()}")

    # pairs as (scene, influencer, reactor): the true relation when interactive, else interacting order
    pairs = []
    for scene in scenes:
        rel = scene.relation
        a, b = scene.interacting.tolist()
        pairs.append((scene, *((rel.influencer, rel.reactor) if rel is not None and not rel.is_none else (a, b))))
    counter = iter(range(10**9))

    def with_features() -> None:
        scene, inf, rea = pairs[next(counter) % len(pairs)]
        future, valid = ground_truth_future(scene, inf)
        a, b = scene.interacting.tolist()
        relation.predict(collate([build_sample(scene, a, marginal_f, other=b)], marginal_f))
        conditional.predict(collate([build_sample(scene, rea, conditional_f, influencer_future_xy_m=future,
                                                  influencer_future_valid=valid, other=inf)], conditional_f))

    prebuilt = []
    for scene, inf, rea in pairs:
        future, valid = ground_truth_future(scene, inf)
        a, b = scene.interacting.tolist()
        prebuilt.append((collate([build_sample(scene, a, marginal_f, other=b)], marginal_f),
                         collate([build_sample(scene, rea, conditional_f, influencer_future_xy_m=future,
                                               influencer_future_valid=valid, other=inf)], conditional_f)))

    def model_only() -> None:
        rel_batch, cond_batch = prebuilt[next(counter) % len(prebuilt)]
        relation.predict(rel_batch)
        conditional.predict(cond_batch)

    def build_only() -> None:
        scene, inf, rea = pairs[next(counter) % len(pairs)]
        future, valid = ground_truth_future(scene, inf)
        build_sample(scene, rea, conditional_f, influencer_future_xy_m=future, influencer_future_valid=valid, other=inf)

    def m2i_pair() -> None:
        scene, inf, rea = pairs[next(counter) % len(pairs)]
        predictor.predict_pair(scene, relation_override=Relation(inf, rea))

    def m2i_pair_predicted() -> None:
        scene, _, _ = pairs[next(counter) % len(pairs)]
        predictor.predict_pair(scene)

    cond6 = collate([build_sample(pairs[0][0], pairs[0][2], conditional_f,
                                  influencer_future_xy_m=ground_truth_future(pairs[0][0], pairs[0][1])[0],
                                  other=pairs[0][1])] * 6, conditional_f)

    print(f"relation+conditional, with features, batch 1:  {percentiles_ms(timed(with_features, args.repeats))}")
    print(f"relation+conditional, model only, batch 1:     {percentiles_ms(timed(model_only, args.repeats))}")
    print(f"one conditional sample build:                  {percentiles_ms(timed(build_only, args.repeats))}")
    print(f"conditional forward, batch 6 (model only):     "
          f"{percentiles_ms(timed(lambda: conditional.predict(cond6), args.repeats))}")
    print(f"M2I predict_pair (influencer given, N=6):      {percentiles_ms(timed(m2i_pair, args.repeats))}")
    print(f"M2I predict_pair (relation predicted):         {percentiles_ms(timed(m2i_pair_predicted, args.repeats))}")

    items = [(pairs[i % len(pairs)][0], None) for i in range(args.pairs)]
    overrides = [Relation(*pairs[i % len(pairs)][1:]) for i in range(args.pairs)]
    runs = timed(lambda: predictor.predict_pairs(items, relation_override=overrides), max(3, args.repeats // 10))
    print(f"predict_pairs, {args.pairs} pairs in one call:          "
          f"{args.pairs / statistics.median(runs):7.1f} pairs/s ({1000 * statistics.median(runs):.0f} ms per call)")


if __name__ == "__main__":
    main()
