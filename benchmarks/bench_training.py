"""Training throughput: feature-sample building (1 and 2 workers) and optimiser steps per model kind.

    python benchmarks/bench_training.py [--scenes 40] [--steps 3] [--data DIR] [--threads 1] [--json out.json]

Generates `--scenes` synthetic scenes (2 processes) unless `--data` names a dataset, times them,
builds every kind's samples with 1 and 2 workers, times `--steps` Adam steps of the cpu preset at
batch 64 per kind (after one warm-up step) and a validation pass, and from these rates estimates
how long `m2i-sim train-all` takes (default 4000 scenes, cpu preset epochs). `--threads`
(default 1) sets torch's threads; `m2i-sim train` uses torch's default (all cores).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

# Light imports only at module level: spawned feature workers re-import this script as __mp_main__.
from m2i_sim.scenario.dataset import DEFAULT_SPLITS, generate_dataset, iter_dataset
from m2i_sim.training.samples import KINDS, build_samples, collate_fn_for, feature_config_for

DEFAULT_EPISODES, DEFAULT_EPOCHS = 4000, 5  # m2i_sim.training.train_all / TrainConfig.cpu()


def bench_steps(kind: str, samples: list, steps: int, batch_size: int) -> tuple[float, float]:
    """-> (training samples/s, validation samples/s) at `batch_size`."""
    import torch

    from m2i_sim.training import evaluate, model_config_for, new_model

    features = feature_config_for(kind)
    collate_fn = collate_fn_for(kind, features)
    model = new_model(kind, model_config_for(features), seed=0).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch_samples = (samples * (batch_size // len(samples) + 1))[:batch_size]
    timings = []
    for step in range(steps + 1):
        started = time.perf_counter()
        loss, _ = model.loss(collate_fn(batch_samples))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step:  # the first step warms up allocators
            timings.append(time.perf_counter() - started)
    started = time.perf_counter()
    evaluate(model, kind, batch_samples, collate_fn, batch_size)
    return batch_size * len(timings) / sum(timings), batch_size / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--data", type=Path)
    parser.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="train-all size to estimate")
    parser.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS, help="epochs to estimate")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for the training steps")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    import torch

    from m2i_sim.training import TrainConfig
    from m2i_sim.training.train_all import DEFAULT_EPISODES as episodes

    assert (episodes, TrainConfig.cpu().epochs) == (DEFAULT_EPISODES, DEFAULT_EPOCHS)
    torch.set_num_threads(args.threads)
    report: dict = {"batch_size": args.batch_size, "torch_threads": args.threads}
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes

            data = Path(tmp) / "data"
            maker = SyntheticEpisodes()
            started = time.perf_counter()
            generate_dataset(data, args.scenes, 10_000, maker, workers=2, config=maker.config(),
                             generator_version=GENERATOR_VERSION, progress=False)
            report["generate_scenes_per_s_2_workers"] = args.scenes / (time.perf_counter() - started)
        scenes = list(iter_dataset(data))
    report["scenes"] = len(scenes)
    builds, train_rates, val_rates, per_scene = {}, {}, {}, {}
    for kind in KINDS:
        features = feature_config_for(kind)
        for workers in (1, 2):
            started = time.perf_counter()
            samples = build_samples(scenes, kind, features, workers=workers, progress=False)
            builds[f"{kind}_{workers}_workers"] = len(scenes) / (time.perf_counter() - started)
        per_scene[kind] = len(samples) / len(scenes)
        train_rates[kind], val_rates[kind] = bench_steps(kind, samples, args.steps, args.batch_size)
        print(f"{kind:12s} {per_scene[kind]:.2f} samples/scene; build {builds[f'{kind}_1_workers']:.1f} scenes/s "
              f"(1 worker), {builds[f'{kind}_2_workers']:.1f} (2 workers); train {train_rates[kind]:.1f} "
              f"samples/s, validate {val_rates[kind]:.1f} samples/s", flush=True)
    report.update(build_scenes_per_s=builds, train_samples_per_s=train_rates, val_samples_per_s=val_rates,
                  samples_per_scene=per_scene)
    # estimate of train-all (cpu preset)
    fractions = dict(DEFAULT_SPLITS)
    train_scenes, val_scenes = args.episodes * fractions["train"], args.episodes * fractions["val"]
    estimate = {}
    if "generate_scenes_per_s_2_workers" in report:
        estimate["generate"] = args.episodes / report["generate_scenes_per_s_2_workers"]
    for kind in KINDS:
        features_s = (train_scenes + val_scenes) / max(builds[f"{kind}_1_workers"], builds[f"{kind}_2_workers"])
        train_s = args.epochs * train_scenes * per_scene[kind] / train_rates[kind]
        val_s = args.epochs * val_scenes * per_scene[kind] / val_rates[kind]
        estimate[f"train_{kind}"] = features_s + train_s + val_s
    estimate["total"] = sum(estimate.values())
    report["train_all_estimate_s"] = {"episodes": args.episodes, "epochs": args.epochs, **estimate}
    print("train-all estimate (s):", json.dumps({k: round(v) for k, v in estimate.items()}))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
