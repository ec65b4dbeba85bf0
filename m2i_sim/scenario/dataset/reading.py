"""Reading a dataset directory: only files of ours in it, every shard verified against the manifest.

A dataset directory holds exactly:

    manifest.json             the plan and, once finished, the summary (see `Manifest`)
    shard-00000.npz, ...      scenes of consecutive episodes (see `codec`)
    .shard-00003.npz.tmp-<pid>, .manifest.json.tmp-<pid>
                              only while a file is being written; a later run removes strays

It is a `RunDirectory` (`dataset_directory`) whose record is the manifest. A finished shard is
read only after its sha256 matches the manifest's (`read_verified`).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from pathlib import Path

from m2i_sim.errors import DatasetError, SpecError
from m2i_sim.run_directory import RunDirectory
from m2i_sim.scenario.dataset.codec import decode_shard, read_shard_bytes
from m2i_sim.scenario.dataset.manifest import MANIFEST_NAME, Manifest, read_manifest
from m2i_sim.scenario.dataset.plan import ShardRecord
from m2i_sim.scenario.types import Scenario

SHARD_NAME_RE = re.compile(r"shard-(\d{5})\.npz")
TMP_NAME_RE = re.compile(r"\.(?:shard-\d{5}\.npz|manifest\.json)\.tmp-\d+")


def dataset_directory(directory: Path) -> RunDirectory:
    """The dataset directory `directory` as a run directory: the manifest its record, `TMP_NAME_RE` ours."""
    return RunDirectory(directory, MANIFEST_NAME, TMP_NAME_RE)


def check_contents(directory: Path, manifest: Manifest | None) -> None:
    """Raise on any entry of `directory` that is not ours.

    Ours: the manifest, our temporary files, and (when `manifest` is given) its planned shards.
    """
    run_directory = dataset_directory(directory)
    planned = {s.file for s in manifest.shards} if manifest is not None else set()
    for entry in sorted(directory.iterdir()):
        if entry.name == MANIFEST_NAME and entry.is_file():
            continue
        if run_directory.is_temporary(entry):
            continue
        if entry.name in planned and entry.is_file():
            continue
        why = ("a shard name outside the plan" if SHARD_NAME_RE.fullmatch(entry.name)
               else "not a shard, the manifest or a temporary file of ours")
        raise DatasetError(f"{entry}: foreign file in dataset directory {directory} ({why}); move it elsewhere")


def _verify_shard(directory: Path, record: ShardRecord) -> bytes:
    """The bytes of a finished shard after checking its sha256 against the manifest."""
    path = directory / record.file
    if not path.is_file():
        raise DatasetError(f"{path}: missing shard listed in {MANIFEST_NAME}")
    data = read_shard_bytes(path)
    digest = hashlib.sha256(data).hexdigest()
    if digest != record.sha256:
        raise DatasetError(f"{path}: damaged shard: sha256 {digest} does not match {record.sha256} "
                           f"recorded in {MANIFEST_NAME} (truncated or modified)")
    return data


def read_verified(directory: Path, record: ShardRecord) -> list[Scenario]:
    """The scenes of a finished shard, its sha256 and scene count checked against the manifest."""
    path = directory / record.file
    scenes = decode_shard(_verify_shard(directory, record), str(path))
    if len(scenes) != record.num_scenes:
        raise DatasetError(f"{path}: holds {len(scenes)} scenes, {MANIFEST_NAME} says {record.num_scenes}")
    return scenes


def iter_dataset(path: Path, split: str | None = None) -> Iterator[Scenario]:
    """Yield the scenes of a complete dataset in episode order (optionally only one split).

    The manifest, the directory listing and the presence of every shard are checked now; each
    shard's sha256 and structure when it is reached.
    """
    path = Path(path)
    manifest = read_manifest(path)
    if not manifest.complete:
        raise DatasetError(f"{path / MANIFEST_NAME}: generation has not finished (status {manifest.status}); "
                           f"run it again with resume")
    names = [r.name for r in manifest.split_ranges]
    if split is not None and split not in names:
        raise SpecError(f"split: {split!r} is not one of {', '.join(names)}")
    check_contents(path, manifest)
    records = [s for s in manifest.shards if split is None or s.split == split]
    for record in records:
        if not (path / record.file).is_file():
            raise DatasetError(f"{path / record.file}: missing shard listed in {MANIFEST_NAME}")

    def scenes() -> Iterator[Scenario]:
        for record in records:
            yield from read_verified(path, record)

    return scenes()
