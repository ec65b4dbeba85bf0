"""Where generation starts: an empty dataset directory, or (resume) the finished shards of the same plan.

The directory is opened as a run directory (`m2i_sim.run_directory`): a new one is created or
emptied of our temporary files; one holding a dataset is resumed only when asked to and only when
its manifest records the requested plan (`plan_differences`); anything else is a `DatasetError`
that says what to do. On resume every finished shard is verified; a damaged one is regenerated
(with a warning).
"""

from __future__ import annotations

import functools
import warnings
from pathlib import Path

from m2i_sim.errors import DatasetError
from m2i_sim.run_directory import Refusal, Refused, open_run_directory
from m2i_sim.scenario.dataset.manifest import MANIFEST_NAME, Manifest, read_manifest
from m2i_sim.scenario.dataset.reading import check_contents, dataset_directory, read_verified

# What a resumed dataset must share with the requested one.
PLAN_FIELDS = ("episodes", "seed", "shard_size", "splits", "generator_version", "config")


def plan_differences(existing: Manifest, requested: Manifest) -> list[str]:
    """Each `PLAN_FIELDS` field in which the manifest on disk differs from the requested one, in words."""
    differences = []
    for field in PLAN_FIELDS:
        old, new = getattr(existing, field), getattr(requested, field)
        if old != new:
            detail = f"on disk {old!r}, requested {new!r}"
            if field == "config":
                keys = sorted(k for k in set(old) | set(new) if old.get(k, ...) != new.get(k, ...))
                detail = f"keys {', '.join(keys)} differ"
            differences.append(f"{field} differs ({detail})")
    return differences


def _refusal(directory: Path, resume: bool, refused: Refused) -> DatasetError:
    """The error of a directory generation cannot start in."""
    if refused.reason is Refusal.NOT_A_DIRECTORY:
        return DatasetError(f"{directory}: exists and is not a directory")
    if refused.reason is Refusal.ANOTHER_RUN:
        return DatasetError(f"{directory / MANIFEST_NAME}: cannot resume: {refused.differences[0]}; "
                            f"resume with the original settings or pick an empty directory")
    if refused.reason is Refusal.NOT_RESUMING:
        hint = "it holds a dataset: add --resume to finish it"
    else:
        hint = f"it has no {MANIFEST_NAME}, so it is not a dataset{' to resume' if resume else ''}"
    return DatasetError(f"{directory}: directory is not empty (holds {refused.first_entry}); {hint}, "
                        f"or pick an empty directory")


def _resume_state(directory: Path, requested: Manifest, existing: Manifest) -> Manifest:
    """The requested plan with every finished, verified shard on disk marked done."""
    check_contents(directory, existing)
    dataset_directory(directory).remove_temporary_files()
    state = requested
    for record in existing.shards:
        if not record.done:
            continue
        try:
            read_verified(directory, record)
        except DatasetError as error:
            warnings.warn(f"regenerating {record.file}: {error}", stacklevel=3)  # names generate_dataset's line
            continue
        state = state.with_shard(record)
    return state


def start_state(directory: Path, requested: Manifest, resume: bool) -> Manifest:
    """What generating `requested` into `directory` starts from: `requested` itself in a new directory,
    or, with `resume`, `requested` with the shards already finished there marked done."""
    existing = open_run_directory(dataset_directory(directory), resume=resume,
                                  read_record=lambda: read_manifest(directory),
                                  differences=lambda manifest: plan_differences(manifest, requested),
                                  refuse=functools.partial(_refusal, directory, resume))
    if existing is None:
        return requested
    return _resume_state(directory, requested, existing)
