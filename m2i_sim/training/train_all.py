"""`m2i-sim train-all`: generate the default synthetic dataset and train every model kind.

Layout under `out_dir`:
  data/                      the dataset (all families; resumable: a rerun keeps finished shards)
  data-counterfactual-<k>/   k = 1 .. `counterfactual_variants`: the k-th counterfactual variant of each
                             scene of data/ (the plan-aware reactor's extra training data)
  train/<kind>/              each kind's run (last.pt, <kind>.pt, history.json; a rerun resumes); the
                             reactor's starts from the conditional model's weights (`train --init-from`), with
                             the options of the shipped reactor.pt (`reactor_options`); the relation model's
                             with those of the shipped relation.pt (`relation_options`)
  checkpoints/<kind>.pt      the final checkpoints
  train_all.json             seconds of every stage, sample counts and final validation metrics
                             (a rerun keeps the earlier runs' reports under "earlier_runs")
`ship=True` then copies the checkpoints into the package (`m2i_sim/checkpoints/`), refusing
when they total more than `SHIP_LIMIT_BYTES`.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any

from m2i_sim.errors import SpecError
from m2i_sim.training.config import TrainConfig
from m2i_sim.training.samples import KINDS
from m2i_sim.training.train import train_kind

DEFAULT_EPISODES = 4000
DEFAULT_COUNTERFACTUAL_VARIANTS = 1  # per scene, for the reactor kind
SHIPPED_GOAL_CONFLICT_WEIGHT = 300.0  # the shipped reactor.pt's last fine-tuning (README, Measured)
SHIPPED_RELATION_FUTURE_WEIGHT = 0.5  # the shipped relation.pt's auxiliary loss (README, Measured)
SHIP_LIMIT_BYTES = 25 * 1024 * 1024
PACKAGE_CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


def reactor_options(config: TrainConfig) -> TrainConfig:
    """The reactor's options of the shipped reactor.pt: goals that read the plan, modes completed from the
    current speed, and the goal-conflict term at the weight it was fine-tuned with."""
    return dataclasses.replace(config, goal_plan_features=True, speed_anchored_completion=True,
                               goal_conflict_weight=SHIPPED_GOAL_CONFLICT_WEIGHT)


def relation_options(config: TrainConfig) -> TrainConfig:
    """The relation options of the shipped relation.pt: every pair in both orders, and the auxiliary loss that
    regresses both agents' positions at 1 .. 8 s."""
    return dataclasses.replace(config, relation_both_orders=True, relation_future_weight=SHIPPED_RELATION_FUTURE_WEIGHT)


def ship_checkpoints(checkpoints: dict[str, Path], target: Path = PACKAGE_CHECKPOINTS,
                     limit_bytes: int = SHIP_LIMIT_BYTES) -> list[Path]:
    """Copy `checkpoints` ({kind: path}) into `target`; `SpecError` when they total over `limit_bytes`."""
    total = sum(path.stat().st_size for path in checkpoints.values())
    if total > limit_bytes:
        raise SpecError(f"ship: the checkpoints total {total / 2**20:.1f} MiB, over the "
                        f"{limit_bytes / 2**20:.0f} MiB limit for files shipped in the package")
    target.mkdir(parents=True, exist_ok=True)
    shipped = []
    for kind, path in checkpoints.items():
        destination = target / f"{kind}.pt"
        tmp = target / f".{kind}.pt.tmp"
        shutil.copyfile(path, tmp)
        tmp.replace(destination)
        shipped.append(destination)
    return shipped


def train_all(out_dir: str | Path, *, episodes: int = DEFAULT_EPISODES, seed: int = 0, workers: int = 2,
              epochs: int | None = None, preset: str = "cpu", max_samples: int | None = None,
              ship: bool = False, ship_target: Path = PACKAGE_CHECKPOINTS, progress: bool = True,
              counterfactual_variants: int = DEFAULT_COUNTERFACTUAL_VARIANTS) -> dict[str, Any]:
    """Run every stage (see the module docstring) and return the train_all.json report."""
    from m2i_sim.scenario.dataset import describe, generate_dataset
    from m2i_sim.scenario.synthetic.counterfactual import CounterfactualEpisodes
    from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes

    if isinstance(counterfactual_variants, bool) or not isinstance(counterfactual_variants, int) \
            or counterfactual_variants < 0:
        raise SpecError(f"counterfactual_variants: expected an int >= 0, got {counterfactual_variants!r}")

    out_dir = Path(out_dir)
    overrides: dict[str, Any] = {"num_workers": workers, "max_samples": max_samples}
    if epochs is not None:
        overrides["epochs"] = epochs
    config = TrainConfig.preset(preset, **overrides)
    report: dict[str, Any] = {"episodes": episodes, "seed": seed, "preset": preset, "workers": workers,
                              "counterfactual_variants": counterfactual_variants,
                              "train_config": config.to_dict(), "seconds": {}, "samples": {}, "val": {}}
    started = time.perf_counter()

    def stage(name: str, seconds: float) -> None:
        report["seconds"][name] = round(seconds, 2)
        print(f"train-all: {name} took {seconds:.1f} s", flush=True)

    t = time.perf_counter()
    maker = SyntheticEpisodes()
    manifest = generate_dataset(out_dir / "data", episodes, seed, maker, workers=workers, resume=True,
                                config=maker.config(), generator_version=GENERATOR_VERSION, progress=progress)
    stage("generate", time.perf_counter() - t)
    print(describe(manifest), flush=True)

    checkpoints: dict[str, Path] = {}
    for kind in KINDS:
        extra: list[Path] = []
        if kind == "reactor":
            t = time.perf_counter()
            for variant in range(1, counterfactual_variants + 1):
                variants = CounterfactualEpisodes(variant=variant)
                extra.append(out_dir / f"data-counterfactual-{variant}")
                generate_dataset(extra[-1], episodes, seed, variants, workers=workers, resume=True,
                                 config=variants.config(), generator_version=GENERATOR_VERSION, progress=progress)
            stage("generate_counterfactual", time.perf_counter() - t)
        t = time.perf_counter()
        # the plan-aware reactor starts from the conditional model just trained (same encoder and head)
        init_from = checkpoints["conditional"] if kind == "reactor" else None
        options = {"reactor": reactor_options, "relation": relation_options}.get(kind)
        result = train_kind(kind, out_dir / "data", out_dir / "train" / kind, preset=preset,
                            train_config=options(config) if options is not None else config,
                            resume=True, progress=progress, counterfactual_data=extra, init_from=init_from)
        destination = out_dir / "checkpoints" / f"{kind}.pt"
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(result.checkpoint, destination)
        checkpoints[kind] = destination
        stage(f"train_{kind}", time.perf_counter() - t)
        report["val"][kind] = result.val
        report["samples"][kind] = {"train": result.num_train_samples, "val": result.num_val_samples}
        report["epoch_seconds"] = {**report.get("epoch_seconds", {}),
                                   kind: [round(h["seconds"], 2) for h in result.history]}
    if ship:
        t = time.perf_counter()
        report["shipped"] = [str(p) for p in ship_checkpoints(checkpoints, ship_target)]
        stage("ship", time.perf_counter() - t)
    report["seconds"]["total"] = round(time.perf_counter() - started, 2)
    report["checkpoint_bytes"] = {kind: path.stat().st_size for kind, path in checkpoints.items()}
    report_path = out_dir / "train_all.json"
    if report_path.exists():  # a rerun (resume): keep the earlier runs' timings
        try:
            earlier = json.loads(report_path.read_text())
            report["earlier_runs"] = earlier.pop("earlier_runs", []) + [earlier]
        except (OSError, ValueError):
            pass
    tmp = report_path.with_name(".train_all.json.tmp")
    tmp.write_text(json.dumps(report, indent=1) + "\n")
    tmp.replace(report_path)
    print(f"train-all: total {report['seconds']['total']:.1f} s; report in {out_dir / 'train_all.json'}", flush=True)
    return report
