"""Model speed on one CPU thread: batch-1 latency, batched throughput, training samples per second.

    python benchmarks/bench_models.py [--preset cpu] [--polylines 64] [--vectors 16] [--goals 600]
        [--vector-channels 29] [--raster-channels 15] [--conditional-raster-channels 23] [--raster-size 64]

Channel defaults follow the feature `cpu` preset; the paper's raster has 60 (+80 conditional) channels.

Latency is relation predict + conditional predict on one sample, from the numpy `FeatureBatch`
(checks and tensor conversion included), as the closed loop calls them. Throughput is the same on
a batch of `--batch` samples. Training is forward + backward + Adam step on a batch of `--batch`.
Inputs are random but shaped like real features: ragged polylines, ~20% padded ones, padded goals.
"""

from __future__ import annotations

import argparse
import os
import statistics

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from m2i_sim.features.batch import FeatureBatch  # noqa: E402
from m2i_sim.models import ModelConfig, RelationPredictor, TrajectoryPredictor, to_tensors  # noqa: E402
from m2i_sim.training.torch_threads import one_torch_thread  # noqa: E402
from timing import timed  # noqa: E402  (benchmarks/timing.py)

FUTURE_STEPS = 80


def make_batch(rng: np.random.Generator, size: int, polylines: int, vectors: int, channels: int, goals: int,
               raster_channels: int, raster_size: int) -> FeatureBatch:
    lengths = rng.integers(1, vectors + 1, size=(size, polylines))  # (B, P)
    vector_mask = np.arange(vectors)[None, None, :] < lengths[..., None]  # (B, P, V)
    polyline_mask = rng.uniform(size=(size, polylines)) < 0.8
    polyline_mask[:, 0] = True
    vector_mask &= polyline_mask[..., None]
    goal_mask = np.arange(goals)[None, :] < rng.integers(goals // 2, goals + 1, size=(size, 1))  # (B, G)
    return FeatureBatch(
        vectors=(rng.normal(size=(size, polylines, vectors, channels)) * vector_mask[..., None]).astype(np.float32),
        vector_mask=vector_mask, polyline_mask=polyline_mask,
        raster=rng.uniform(size=(size, raster_channels, raster_size, raster_size)).astype(np.float32),
        goals_m=rng.uniform(-20, 60, size=(size, goals, 2)).astype(np.float32), goal_mask=goal_mask,
        speed_mps=rng.uniform(0, 15, size=size).astype(np.float32),
        future_m=rng.normal(size=(size, FUTURE_STEPS, 2)).astype(np.float32) * 10,
        future_valid=np.ones((size, FUTURE_STEPS), bool), goal_target=np.zeros(size, np.int64),
        relation_label=rng.integers(0, 3, size=size).astype(np.int64),
        influencer_future_m=np.zeros((size, FUTURE_STEPS, 2), np.float32), has_influencer=np.ones(size, bool))


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=("cpu", "paper"), default="cpu")
    parser.add_argument("--polylines", type=int, default=64)
    parser.add_argument("--vectors", type=int, default=16)
    parser.add_argument("--goals", type=int, default=600)
    parser.add_argument("--vector-channels", type=int, default=29)  # features.vectors.NUM_CHANNELS
    parser.add_argument("--raster-channels", type=int, default=15)  # FeatureConfig.cpu()
    parser.add_argument("--conditional-raster-channels", type=int, default=23)  # FeatureConfig.cpu(conditional=True)
    parser.add_argument("--raster-size", type=int, default=None, help="default: the preset's")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--train-steps", type=int, default=10)
    args = parser.parse_args()
    one_torch_thread()
    torch.manual_seed(0)
    sizes = {} if args.raster_size is None else {"raster_size_px": args.raster_size}
    relation_config = ModelConfig.preset(args.preset, vector_channels=args.vector_channels,
                                         raster_channels=args.raster_channels, **sizes)
    conditional_config = ModelConfig.preset(args.preset, vector_channels=args.vector_channels,
                                            raster_channels=args.conditional_raster_channels, **sizes)
    size_px = relation_config.raster_size_px
    relation = RelationPredictor(relation_config).eval()
    conditional = TrajectoryPredictor(conditional_config).eval()
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    print(f"preset {args.preset}: hidden {relation_config.hidden}, P={args.polylines} V={args.vectors} "
          f"C={args.vector_channels} G={args.goals}, raster {size_px}x{size_px} "
          f"(R={args.raster_channels} relation, {args.conditional_raster_channels} conditional), one thread")
    print(f"parameters: relation {count(relation):,}, conditional {count(conditional):,}")

    rng = np.random.default_rng(0)
    shape = (args.polylines, args.vectors, args.vector_channels, args.goals)
    one_rel = make_batch(rng, 1, *shape, args.raster_channels, size_px)
    one_cond = make_batch(rng, 1, *shape, args.conditional_raster_channels, size_px)

    def both() -> None:
        relation.predict(one_rel)
        conditional.predict(one_cond)

    with torch.inference_mode():
        for name, fn in (("relation", lambda: relation.predict(one_rel)),
                         ("conditional", lambda: conditional.predict(one_cond)), ("relation + conditional", both)):
            t = timed(fn, args.repeats, warmup=10)
            print(f"batch-1 latency {name:>24}: p50 {1e3 * percentile(t, 50):6.2f} ms, "
                  f"p90 {1e3 * percentile(t, 90):6.2f} ms")
        many_rel = make_batch(rng, args.batch, *shape, args.raster_channels, size_px)
        many_cond = make_batch(rng, args.batch, *shape, args.conditional_raster_channels, size_px)
        for name, fn in (("relation", lambda: relation.predict(many_rel)),
                         ("conditional", lambda: conditional.predict(many_cond))):
            t = timed(fn, max(3, args.repeats // 20), warmup=1)
            print(f"batch-{args.batch} inference {name:>12}: {args.batch / statistics.median(t):8.1f} samples/s "
                  f"({1e3 * statistics.median(t):.1f} ms per batch)")

    for name, model, batch in (("relation", RelationPredictor(relation_config), many_rel),
                               ("conditional", TrajectoryPredictor(conditional_config), many_cond)):
        model.train()
        tensors = to_tensors(batch)
        optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)

        def step() -> None:
            loss, _ = model.loss(tensors)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()

        t = timed(step, args.train_steps, warmup=2)
        print(f"training batch-{args.batch} {name:>12}: {args.batch / statistics.median(t):8.1f} samples/s "
              f"({1e3 * statistics.median(t):.0f} ms per step)")


if __name__ == "__main__":
    main()
