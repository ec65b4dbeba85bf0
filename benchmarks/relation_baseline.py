"""A simple, strong relation baseline: hand-made pair features and a small MLP.

    python benchmarks/relation_baseline.py --train runs/big/data --heldout runs/heldout \\
        [--train-sizes 3200 12800] [--seeds 0 1 2] [--epochs 60] [--cache runs/relation_baseline]

Where is the relation model's gap to what the history allows (`relation_ceiling.py`)? This fits a
classifier to the `features.pair_geometry` numbers of each ordered pair (lane paths, where they meet,
when each agent gets there, kinematics; from the 1.1 s history and the map only), on the TRAIN split
of `--train` cut to each of `--train-sizes` scenes (a learning curve), each pair in both orders, and
scores it on every scene of `--heldout` (the prediction for (a, b) averages the probabilities of
(a, b) and of (b, a) with the labels swapped). It prints accuracy overall, by family and by true
label, each as the mean and the worst over `--seeds` (the MLP's initialisation and batch order).

The features of a dataset are computed once and kept in `--cache` (one .npz per dataset and split).
One thread; a 12,800-scene training set takes about 4 minutes of features here, then seconds per fit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from m2i_sim import load_dataset  # noqa: E402
from m2i_sim.features.pair_geometry import FEATURE_NAMES, pair_features  # noqa: E402
from m2i_sim.scenario.types import RelationLabel  # noqa: E402

SWAP = np.array([int(RelationLabel.SECOND_INFLUENCES), int(RelationLabel.FIRST_INFLUENCES), int(RelationLabel.NONE)])


def dataset_features(path: Path, split: str | None, cache: Path | None) -> dict[str, np.ndarray]:
    """Features of both orders of every scene's interacting pair: `ab` and `ba` (S, F), `label` (S,)
    of (a, b), `family` (S,) str; cached by the manifest's hash."""
    manifest = (path / "manifest.json").read_bytes()
    key = hashlib.sha256(manifest + str(split).encode() + ",".join(FEATURE_NAMES).encode()).hexdigest()[:16]
    file = None if cache is None else cache / f"{path.name}-{split or 'all'}-{key}.npz"
    if file is not None and file.is_file():
        with np.load(file) as data:
            return {k: data[k] for k in data.files}
    ab, ba, labels, families = [], [], [], []
    for scene in tqdm(load_dataset(path, split), desc=f"features {path.name}/{split or 'all'}", unit="scene"):
        if scene.relation is None:
            continue
        a, b = map(int, scene.interacting)
        ab.append(pair_features(scene, a, b))
        ba.append(pair_features(scene, b, a))
        labels.append(int(scene.relation.label_for(a, b)))
        families.append(scene.family)
    out = {"ab": np.array(ab), "ba": np.array(ba), "label": np.array(labels), "family": np.array(families)}
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        tmp = file.with_suffix(".tmp.npz")
        np.savez(tmp, **out)
        tmp.replace(file)
    return out


class PairMLP(torch.nn.Module):
    def __init__(self, num_features: int, hidden: int) -> None:
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(num_features, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, 3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, F) -> (B, 3) logits
        return self.net(x)


def fit(train: dict[str, np.ndarray], size: int, seed: int, epochs: int, hidden: int) -> tuple[PairMLP, np.ndarray,
                                                                                              np.ndarray]:
    """An MLP on the first `size` scenes, both orders; returns it with the input mean and scale."""
    x = np.concatenate([train["ab"][:size], train["ba"][:size]])  # (2S, F)
    y = np.concatenate([train["label"][:size], SWAP[train["label"][:size]]])  # (2S,)
    mean, scale = x.mean(axis=0), x.std(axis=0) + 1e-6
    xt = torch.tensor((x - mean) / scale, dtype=torch.float32)
    yt = torch.tensor(y, dtype=torch.int64)
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = PairMLP(x.shape[1], hidden)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, epochs)
    for _ in range(epochs):
        order = torch.randperm(len(yt), generator=generator)
        for start in range(0, len(yt), 256):
            batch = order[start:start + 256]
            loss = torch.nn.functional.cross_entropy(model(xt[batch]), yt[batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        schedule.step()
    return model, mean, scale


@torch.no_grad()
def predict(model: PairMLP, mean: np.ndarray, scale: np.ndarray, data: dict[str, np.ndarray]) -> np.ndarray:
    """(S,) predicted labels of (a, b): the mean of both orders' probabilities."""
    def probs(x: np.ndarray) -> np.ndarray:
        return torch.softmax(model(torch.tensor((x - mean) / scale, dtype=torch.float32)), -1).numpy()

    p_ab = probs(data["ab"])
    p_ba = probs(data["ba"])[:, SWAP]  # (b, a)'s probabilities as (a, b)'s labels
    return (p_ab + p_ba).argmax(axis=-1)


def scores(predicted: np.ndarray, data: dict[str, np.ndarray]) -> dict[str, float]:
    right = predicted == data["label"]
    out = {"accuracy": float(right.mean())}
    for family in sorted(set(data["family"].tolist())):
        out[f"family.{family}"] = float(right[data["family"] == family].mean())
    for label in RelationLabel:
        mine = data["label"] == int(label)
        if mine.any():
            out[f"label.{label.name}"] = float(right[mine].mean())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", type=Path, required=True, help="a dataset from m2i-sim generate (its train split)")
    parser.add_argument("--heldout", type=Path, required=True, help="a dataset of fresh scenes (every split)")
    parser.add_argument("--train-sizes", type=int, nargs="+", default=[3200, 12800])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--cache", type=Path, default=Path("runs/relation_baseline"))
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    train = dataset_features(args.train, "train", args.cache)
    heldout = dataset_features(args.heldout, None, args.cache)
    print(f"{len(train['label'])} training scenes, {len(heldout['label'])} held-out scenes, "
          f"{len(FEATURE_NAMES)} features")
    results = {}
    for size in args.train_sizes:
        if size > len(train["label"]):
            print(f"skipping {size}: only {len(train['label'])} training scenes")
            continue
        runs = []
        for seed in args.seeds:
            start = time.perf_counter()
            model, mean, scale = fit(train, size, seed, args.epochs, args.hidden)
            runs.append(scores(predict(model, mean, scale, heldout), heldout))
            runs[-1]["fit_s"] = time.perf_counter() - start
        keys = runs[0].keys()
        results[size] = {k: {"mean": float(np.mean([r[k] for r in runs])), "worst": float(np.min([r[k] for r in runs]))}
                         for k in keys}
        line = ", ".join(f"{k} {v['mean']:.3f} (worst {v['worst']:.3f})" for k, v in results[size].items()
                         if k != "fit_s")
        print(f"{size} training scenes: {line}; fit {results[size]['fit_s']['mean']:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
