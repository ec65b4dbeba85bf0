"""Generating a dataset: episode seeds -> scenes -> shards, in this process or in worker processes.

Every shard is written to a temporary name in the same directory and moved into place with
`os.replace`: an interrupted run leaves only complete files. The manifest is rewritten after each
finished shard (its sha256 and counts), so a run killed midway loses at most the shards in flight
and `resume=True` finishes it (`resume.start_state`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import pickle
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from m2i_sim.errors import SpecError
from m2i_sim.scenario.dataset.codec import write_shard
from m2i_sim.scenario.dataset.manifest import (
    STATUS_COMPLETE,
    STATUS_IN_PROGRESS,
    Manifest,
    family_counts_of,
    json_config,
    label_histogram_of,
    read_manifest,
    write_manifest,
)
from m2i_sim.scenario.dataset.plan import DEFAULT_SPLITS, check_splits, plan_shards
from m2i_sim.scenario.dataset.resume import start_state
from m2i_sim.scenario.types import Scenario


@dataclasses.dataclass(frozen=True)
class _ShardTask:
    """Generate the scenes of seeds [first_seed, end_seed) and write them to `path`."""

    path: Path
    first_seed: int
    end_seed: int
    make_scene: Callable[[int], Scenario]


@dataclasses.dataclass(frozen=True)
class _ShardResult:
    """A written shard: its sha256 and the counts its manifest record holds."""

    sha256: str
    label_histogram: dict[str, int]
    family_counts: dict[str, int]


def _run_shard_task(task: _ShardTask, on_scene: Callable[[], None] | None = None) -> _ShardResult:
    """Build one shard; runs in a worker process when generating in parallel."""
    scenes = []
    for episode_seed in range(task.first_seed, task.end_seed):
        try:
            scene = task.make_scene(episode_seed)
        except Exception as error:
            if hasattr(error, "add_note"):
                error.add_note(f"while generating episode seed {episode_seed} for {task.path.name}")
            raise
        if not isinstance(scene, Scenario):
            raise SpecError(f"make_scene({episode_seed}): expected a Scenario, got {type(scene).__name__}")
        scenes.append(scene)
        if on_scene is not None:
            on_scene()
    sha256 = write_shard(task.path, scenes)
    return _ShardResult(
        sha256=sha256,
        label_histogram=label_histogram_of(scenes),
        family_counts=family_counts_of(scenes),
    )


def generate_dataset(out_dir: str | Path, episodes: int, seed: int, make_scene: Callable[[int], Scenario], *,
                     shard_size: int = 256, workers: int = 1, resume: bool = False, config: Mapping[str, Any],
                     generator_version: str, splits: Sequence[tuple[str, float]] = DEFAULT_SPLITS,
                     progress: bool = True) -> Manifest:
    """Generate episodes [0, episodes) with `make_scene(seed + i)` into shards under `out_dir`.

    Args:
      out_dir: the dataset directory; must be empty or absent unless `resume`.
      episodes, seed: the dataset covers episode seeds [seed, seed + episodes).
      make_scene: episode seed -> Scenario; deterministic; picklable (module-level) when workers > 1.
      shard_size: episodes per shard (shards are also cut at split boundaries).
      workers: processes ("spawn" start method, one shard per task); 1 runs in this process.
      resume: continue an interrupted (or re-check a finished) dataset in `out_dir`: the recorded
        plan must match these arguments; finished shards whose sha256 verifies are kept, the rest
        (missing, unrecorded or damaged) are generated again.
      config, generator_version: recorded in the manifest and compared on resume.
      splits: (name, fraction) pairs; contiguous seed ranges in this order.
      progress: show a tqdm bar over scenes.
    Returns:
      the final, complete `Manifest` (also written to out_dir/manifest.json).
    """
    directory = Path(out_dir)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SpecError(f"workers: must be an integer >= 1, got {workers!r}")
    if not isinstance(generator_version, str) or not generator_version:
        raise SpecError(f"generator_version: must be a non-empty string, got {generator_version!r}")
    if not callable(make_scene):
        raise SpecError(f"make_scene: must be callable, got {type(make_scene).__name__}")
    split_ranges, plan = plan_shards(episodes, seed, shard_size, splits)
    requested = Manifest(
        status=STATUS_IN_PROGRESS, episodes=int(episodes), seed=int(seed), shard_size=int(shard_size),
        generator_version=generator_version, config=json_config(config), splits=check_splits(splits),
        split_ranges=split_ranges, shards=plan,
    )
    if workers > 1:
        try:
            pickle.dumps(make_scene)
        except Exception as error:  # noqa: BLE001 - pickle raises many types
            raise SpecError(f"make_scene: must be picklable (a module-level function or object) for "
                            f"workers > 1 ({type(error).__name__}: {error})") from error

    state = start_state(directory, requested, resume)
    todo = [s for s in state.shards if not s.done]
    if not todo:
        final = dataclasses.replace(state, status=STATUS_COMPLETE)
        if read_manifest(directory).to_json() != final.to_json():
            write_manifest(directory, final)
        return final
    state = dataclasses.replace(state, status=STATUS_IN_PROGRESS)
    write_manifest(directory, state)

    tasks = {s.index: _ShardTask(directory / s.file, s.first_seed, s.end_seed, make_scene) for s in todo}
    with tqdm(total=state.episodes, initial=state.num_scenes, unit="scene", desc=f"generate {directory.name}",
              disable=not progress) as bar:

        def finish(index: int, result: _ShardResult) -> None:
            nonlocal state
            record = dataclasses.replace(state.shards[index], sha256=result.sha256,
                                         label_histogram=result.label_histogram,
                                         family_counts=result.family_counts)
            state = state.with_shard(record)
            write_manifest(directory, state)

        if workers == 1 or len(tasks) == 1:
            for index, task in tasks.items():
                finish(index, _run_shard_task(task, on_scene=lambda: bar.update(1)))
        else:
            context = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(min(workers, len(tasks)), mp_context=context) as pool:
                futures = {pool.submit(_run_shard_task, task): index for index, task in tasks.items()}
                try:
                    for future in concurrent.futures.as_completed(futures):
                        index = futures[future]
                        finish(index, future.result())
                        bar.update(state.shards[index].num_scenes)
                except BaseException:
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise

    final = dataclasses.replace(state, status=STATUS_COMPLETE)
    write_manifest(directory, final)
    return final
