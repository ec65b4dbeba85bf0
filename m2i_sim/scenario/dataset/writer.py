"""Writing a dataset of given scenes (converted WOMD files, ...): `DatasetWriter`, `write_dataset`.

Such a dataset has the layout and the manifest of a generated one: scene k of the stream (from 0)
takes the place of episode seed k (seed 0, episodes = the number of scenes), every scene lies in
one split, and the other default split names are listed empty (see `single_split`). It is written
into a hidden staging directory next to the target and renamed onto it once complete (`staging`),
so the target is either absent (or the empty directory it was) or a complete dataset.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, final

import numpy as np
from tqdm import tqdm

from m2i_sim.errors import DatasetError, SpecError
from m2i_sim.scenario.dataset.codec import write_shard
from m2i_sim.scenario.dataset.manifest import (
    STATUS_COMPLETE,
    Manifest,
    family_counts_of,
    json_config,
    label_histogram_of,
    write_manifest,
)
from m2i_sim.scenario.dataset.plan import DEFAULT_SPLITS, MAX_SHARDS, ShardRecord, check_splits, plan_shards
from m2i_sim.scenario.dataset.staging import check_new_target, publish, remove_dead_staging, staging_directory
from m2i_sim.scenario.types import Scenario

SPLIT_NAMES: tuple[str, ...] = tuple(name for name, _ in DEFAULT_SPLITS)
DEFAULT_WRITE_SPLIT = "test"  # what `evaluate` reads by default


def single_split(name: str) -> tuple[tuple[str, float], ...]:
    """The splits of a dataset whose scenes all lie in split `name`.

    Every default split name (train, val, test) is listed, empty except `name`, so that tools
    asking for one of them find it (`train` reads train and val, `evaluate` test by default);
    a `name` outside them is appended.
    """
    if not isinstance(name, str) or not name:
        raise SpecError(f"split: must be a non-empty name, got {name!r}")
    splits = [(split, 1.0 if split == name else 0.0) for split in SPLIT_NAMES]
    if name not in SPLIT_NAMES:
        splits.append((name, 1.0))
    return check_splits(splits)


@final
class DatasetWriter:
    """Write scenes, as they come, into a new dataset directory (all of them in one split).

    Shards of `shard_size` scenes are written, as each fills, into a hidden staging directory next
    to `out_dir` (`.<name>.partial-<pid>`); `finish` writes the manifest there and renames the
    staging directory onto `out_dir` in one step. Until then `out_dir` is untouched. `abort`, or
    leaving a `with` block by an exception, removes the staging directory; one left by a killed
    process is removed by the next writer for the same `out_dir`. Memory: one shard of scenes.

    Args:
      out_dir: the dataset directory; must be absent or empty.
      shard_size: scenes per shard.
      split: the split that holds every scene (see `single_split`).
    """

    def __init__(self, out_dir: str | Path, *, shard_size: int = 256, split: str = DEFAULT_WRITE_SPLIT) -> None:
        if isinstance(shard_size, bool) or not isinstance(shard_size, int | np.integer) or shard_size < 1:
            raise SpecError(f"shard_size: must be an integer >= 1, got {shard_size!r}")
        self.out_dir = Path(out_dir).resolve()  # a name of its own, whatever the caller wrote (".", "a/")
        self.shard_size = int(shard_size)
        self.split = split
        self.splits = single_split(split)
        check_new_target(self.out_dir)
        remove_dead_staging(self.out_dir)
        self.staging = staging_directory(self.out_dir)
        if self.staging.exists():
            shutil.rmtree(self.staging)
        self.staging.mkdir(parents=True)
        self._pending: list[Scenario] = []
        self._records: list[ShardRecord] = []
        self._closed = False

    @property
    def num_scenes(self) -> int:
        """Scenes added so far."""
        return sum(r.num_scenes for r in self._records) + len(self._pending)

    def add(self, scene: Scenario) -> None:
        """Append one scene; writes a shard whenever `shard_size` scenes are pending."""
        if self._closed:
            raise SpecError(f"{self.out_dir}: DatasetWriter.add after finish or abort")
        if not isinstance(scene, Scenario):
            raise SpecError(f"scene {self.num_scenes}: expected Scenario, got {type(scene).__name__}")
        self._pending.append(scene)
        if len(self._pending) >= self.shard_size:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        first = self.num_scenes - len(self._pending)
        if len(self._records) >= MAX_SHARDS:
            raise SpecError(f"shard_size: more than {MAX_SHARDS} shards do not fit five-digit names")
        record = ShardRecord(len(self._records), self.split, first, first + len(self._pending))
        sha256 = write_shard(self.staging / record.file, self._pending)
        self._records.append(dataclasses.replace(
            record, sha256=sha256,
            label_histogram=label_histogram_of(self._pending), family_counts=family_counts_of(self._pending)))
        self._pending = []

    def finish(self, *, config: Mapping[str, Any], generator_version: str) -> Manifest:
        """Write the last shard and the manifest, then move the dataset into `out_dir`.

        Args:
          config: JSON values recorded in the manifest (where the scenes came from, ...); a string
            under "description" is shown by `describe`.
          generator_version: what produced the scenes (e.g. the converter's version).
        Returns:
          the complete `Manifest`. With no scene added: `SpecError`, and nothing is left behind.
        """
        try:
            if self._closed:
                raise SpecError(f"{self.out_dir}: DatasetWriter.finish after finish or abort")
            if not isinstance(generator_version, str) or not generator_version:
                raise SpecError(f"generator_version: must be a non-empty string, got {generator_version!r}")
            if self.num_scenes == 0:
                raise SpecError(f"{self.out_dir}: no scenes to write; a dataset holds at least one scene")
            recorded = json_config(config)
            self._flush()
            split_ranges, plan = plan_shards(self.num_scenes, 0, self.shard_size, self.splits)
            if [r.planned() for r in self._records] != list(plan):  # holds by construction
                raise DatasetError(f"{self.staging}: written shards do not match the shard plan")
            manifest = Manifest(
                status=STATUS_COMPLETE, episodes=self.num_scenes, seed=0, shard_size=self.shard_size,
                generator_version=generator_version, config=recorded, splits=self.splits,
                split_ranges=split_ranges, shards=tuple(self._records))
            write_manifest(self.staging, manifest)
            publish(self.staging, self.out_dir)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        return manifest

    def abort(self) -> None:
        """Drop everything written so far (`out_dir` stays as it was)."""
        self._closed = True
        self._pending = []
        shutil.rmtree(self.staging, ignore_errors=True)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 traceback: TracebackType | None) -> None:
        if kind is not None or not self._closed:
            self.abort()


def write_dataset(out_dir: str | Path, scenes: Iterable[Scenario], *, config: Mapping[str, Any],
                  generator_version: str, shard_size: int = 256, split: str = DEFAULT_WRITE_SPLIT,
                  progress: bool = True, total: int | None = None) -> Manifest:
    """Write `scenes` (any iterable, consumed once) as a new dataset in `out_dir`, all in split `split`.

    See `DatasetWriter` for the layout and the atomicity; `config` and `generator_version` go into
    the manifest; `progress` shows a tqdm bar (on stderr) over scenes, `total` its length if known.
    Returns the complete `Manifest`.
    """
    with DatasetWriter(out_dir, shard_size=shard_size, split=split) as writer, \
            tqdm(total=total, unit="scene", desc=f"write {Path(out_dir).name}", disable=not progress) as bar:
        for scene in scenes:
            writer.add(scene)
            bar.update(1)
        return writer.finish(config=config, generator_version=generator_version)
