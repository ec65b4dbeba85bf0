"""A simple, strong relation baseline: hand-made pair features and a small MLP.

    python benchmarks/relation_baseline.py --train runs/big/data [MORE_DATA ...] --heldout runs/heldout \\
        [--train-sizes 3200 12800] [--seeds 0 1 2] [--epochs 60] [--hidden 128] [--cache runs/relation_baseline]

Where is the relation model's gap to what the history allows (`relation_ceiling.py`)? This fits a
classifier to the `features.pair_geometry` numbers of each ordered pair (lane paths, where they meet,
when each agent gets there, kinematics; from the 1.1 s history and the map only), on the TRAIN splits
of the `--train` datasets (in the order given, so a learning curve can grow past one dataset with
another of other seeds) cut to each of `--train-sizes` scenes (a learning curve), each pair in both orders, and
scores it on every scene of `--heldout` (the prediction for (a, b) averages the probabilities of
(a, b) and of (b, a) with the labels swapped). It prints accuracy overall, by family and by true
label, each as the mean and the worst over `--seeds` (the MLP's initialisation and batch order).

`--traffic-features` adds, for each agent of the pair, numbers about the traffic the 29 leave out
(`TRAFFIC_FEATURE_NAMES`: the gap to the nearest other agent ahead on its lane paths, that agent's
speed and the closing speed, how many other agents are on its paths before the pair's meeting point,
and where its partner is on its paths): issue 14's question whether a car in between explains the
NONE errors.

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
from m2i_sim.features.pair_geometry import (FAR_M, FEATURE_NAMES, AgentNow, _densify,  # noqa: E402
                                            agent_now, lane_paths, pair_features, path_meeting)
from m2i_sim.scenario.types import RelationLabel, Scenario  # noqa: E402
from m2i_sim.training.torch_threads import one_torch_thread  # noqa: E402

SWAP = np.array([int(RelationLabel.SECOND_INFLUENCES), int(RelationLabel.FIRST_INFLUENCES), int(RelationLabel.NONE)])


ON_PATH_M = 2.0  # an agent this close to a lane path (centre to centre line) is on it
PATH_STEP_M = 1.0  # lane paths are sampled this finely to find who is on them
AGENT_TRAFFIC = ("leader_gap_m", "leader_speed_mps", "closing_speed_mps", "agents_before_meeting",
                 "partner_on_path_s_m")
TRAFFIC_FEATURE_NAMES = tuple(f"{name}_{who}" for who in ("a", "b") for name in AGENT_TRAFFIC)


def _agent_traffic(scene: Scenario, agent: int, partner: int, state: AgentNow, paths: list[np.ndarray],
                   meeting_s_m: float) -> list[float]:
    """`AGENT_TRAFFIC` of one agent of the pair (`state`: its `agent_now`), from the current step (FAR_M
    where there is nothing)."""
    t, now = scene.tracks, scene.current_index
    speed = state.speed_mps
    others = [k for k in range(t.valid.shape[0]) if k not in (agent, partner) and t.valid[k, now]]
    xy = np.array([[t.x_m[k, now], t.y_m[k, now]] for k in others], np.float64).reshape(-1, 2)  # (K, 2)
    partner_xy = np.array([t.x_m[partner, now], t.y_m[partner, now]], np.float64)
    gap, leader_speed, before, partner_s = FAR_M, speed, 0, FAR_M
    for path in paths:
        points, arc = _densify(path, PATH_STEP_M)  # (N, 2), (N,)
        if len(others):
            d = np.hypot(xy[:, None, 0] - points[None, :, 0], xy[:, None, 1] - points[None, :, 1])  # (K, N)
            nearest = d.argmin(axis=1)  # (K,)
            on = (d[np.arange(len(others)), nearest] < ON_PATH_M) & (arc[nearest] > 1.0)  # (K,) ahead on it
            for k in np.flatnonzero(on):
                g = float(arc[nearest[k]]) - 0.5 * float(t.length_m[agent] + t.length_m[others[k]])
                if g < gap:
                    gap = g
                    leader_speed = float(np.hypot(t.vx_mps[others[k], now], t.vy_mps[others[k], now]))
            before = max(before, int((on & (arc[nearest] < meeting_s_m)).sum()))
        d_partner = np.hypot(*(points - partner_xy).T)  # (N,)
        j = int(d_partner.argmin())
        if d_partner[j] < ON_PATH_M and arc[j] > 1.0:
            partner_s = min(partner_s, float(arc[j]))
    return [min(gap, FAR_M), leader_speed, speed - leader_speed, float(before), partner_s]


def traffic_features(scene: Scenario, first: int, second: int) -> np.ndarray:
    """(len(TRAFFIC_FEATURE_NAMES),) the traffic around the ordered pair: the first agent's, then the second's."""
    states = [agent_now(scene, agent) for agent in (first, second)]
    paths = [lane_paths(scene.road, state) for state in states]
    meeting = (FAR_M, FAR_M)
    if paths[0] and paths[1]:
        met = path_meeting(paths[0], paths[1])
        k = np.unravel_index(int(met.closest_m.argmin()), met.closest_m.shape)
        meeting = (float(met.s_a_m[k]), float(met.s_b_m[k]))
    return np.array(_agent_traffic(scene, first, second, states[0], paths[0], meeting[0])
                    + _agent_traffic(scene, second, first, states[1], paths[1], meeting[1]))


def _swap_agents(features: np.ndarray) -> np.ndarray:
    """Traffic features of (a, b) -> those of (b, a): the two agents' halves exchanged."""
    half = len(AGENT_TRAFFIC)
    return np.concatenate([features[..., half:], features[..., :half]], axis=-1)


def dataset_traffic(path: Path, split: str | None, cache: Path | None) -> np.ndarray:
    """(S, len(TRAFFIC_FEATURE_NAMES)) traffic features of (a, b) of every labelled scene, as
    `dataset_features` orders them; cached like them."""
    manifest = (path / "manifest.json").read_bytes()
    key = hashlib.sha256(manifest + str(split).encode() + ",".join(TRAFFIC_FEATURE_NAMES).encode()).hexdigest()[:16]
    file = None if cache is None else cache / f"traffic-{path.name}-{split or 'all'}-{key}.npy"
    if file is not None and file.is_file():
        return np.load(file)
    rows = [traffic_features(scene, *map(int, scene.interacting))
            for scene in tqdm(load_dataset(path, split), desc=f"traffic {path.name}/{split or 'all'}", unit="scene")
            if scene.relation is not None]
    out = np.array(rows).reshape(len(rows), len(TRAFFIC_FEATURE_NAMES))
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        tmp = file.with_suffix(".tmp.npy")
        np.save(tmp, out)
        tmp.replace(file)
    return out


def with_traffic(data: dict[str, np.ndarray], traffic: np.ndarray) -> dict[str, np.ndarray]:
    """`dataset_features` output with the traffic features appended to both orders."""
    return {**data, "ab": np.hstack([data["ab"], traffic]), "ba": np.hstack([data["ba"], _swap_agents(traffic)])}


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
    parser.add_argument("--train", type=Path, nargs="+", required=True,
                        help="datasets from m2i-sim generate (their train splits, concatenated in this order)")
    parser.add_argument("--heldout", type=Path, required=True, help="a dataset of fresh scenes (every split)")
    parser.add_argument("--train-sizes", type=int, nargs="+", default=[3200, 12800])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--cache", type=Path, default=Path("runs/relation_baseline"))
    parser.add_argument("--traffic-features", action="store_true",
                        help="also the traffic features (TRAFFIC_FEATURE_NAMES) of each agent of the pair")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    one_torch_thread()
    def features(path: Path, split: str | None) -> dict[str, np.ndarray]:
        data = dataset_features(path, split, args.cache)
        return with_traffic(data, dataset_traffic(path, split, args.cache)) if args.traffic_features else data

    parts = [features(path, "train") for path in args.train]
    train = {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}
    heldout = features(args.heldout, None)
    print(f"{len(train['label'])} training scenes, {len(heldout['label'])} held-out scenes, "
          f"{train['ab'].shape[1]} features")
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
