"""Run directories: the one directory a resumable job (a dataset's generation, a sweep) works in.

A run directory holds the run's record (a file that says what the run computes: a dataset's
`manifest.json`, a sweep's `sweep.json`), the units of work the run has finished (shards, variant
rows) and, after a run was killed while writing, temporary files of ours (`atomic_write`'s
`.<name>.tmp-<pid>`). A run starts in a directory (`open_run_directory`) in one of three ways:

    new       the path is absent, or an empty directory (temporary files of ours aside): it is
              created and the temporary files are removed
    resumed   it holds a run's record, resuming was asked for, and the recorded run is the
              requested one: the caller checks and keeps what the run finished
    refused   otherwise, for one of the `Refusal` reasons

The caller says how the record is read and compared with the requested run, and builds the error
of each refusal (its type and message are the caller's). A record of any kind (a directory too)
marks a run: reading it says what is wrong with it.
"""

from __future__ import annotations

import dataclasses
import enum
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

RecordT = TypeVar("RecordT")


class Refusal(enum.Enum):
    """Why a run cannot start in a directory."""

    NOT_A_DIRECTORY = "not_a_directory"  # the path exists and is not a directory
    NOT_A_RUN = "not_a_run"  # it holds entries but no record
    NOT_RESUMING = "not_resuming"  # it holds a run, and resuming was not asked for
    ANOTHER_RUN = "another_run"  # resuming was asked for, and the recorded run differs


@dataclasses.dataclass(frozen=True)
class Refused:
    """A refusal and what it is about.

    first_entry:  the directory's first entry by name (temporary files of ours aside), where it has one.
    differences:  for ANOTHER_RUN, how the recorded run differs from the requested one (the caller's words).
    """

    reason: Refusal
    first_entry: str | None = None
    differences: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class RunDirectory:
    """Where a run lives: `root`, its record `root / record_name`, and the names of our temporary files.

    temporary_name: the names (full match) of the temporary files of ours that may lie directly
      under `root`; they do not count as entries and are removed when a run starts. None: every
      entry counts.
    """

    root: Path
    record_name: str
    temporary_name: re.Pattern[str] | None = None

    @property
    def record(self) -> Path:
        return self.root / self.record_name

    def is_temporary(self, entry: Path) -> bool:
        """Whether `entry` (of `root`) is a temporary file of ours."""
        return (self.temporary_name is not None and self.temporary_name.fullmatch(entry.name) is not None
                and entry.is_file())

    def entries(self) -> list[Path]:
        """The entries of `root` by name, temporary files of ours left out; none when it is absent."""
        if not self.root.is_dir():
            return []
        return [entry for entry in sorted(self.root.iterdir()) if not self.is_temporary(entry)]

    def remove_temporary_files(self) -> None:
        """Remove the temporary files of ours under `root` (left by a run killed while writing)."""
        if self.temporary_name is None:
            return
        for entry in sorted(self.root.iterdir()):
            if self.is_temporary(entry):
                entry.unlink(missing_ok=True)


def open_run_directory(directory: RunDirectory, *, resume: bool, read_record: Callable[[], RecordT],
                       differences: Callable[[RecordT], Sequence[str]],
                       refuse: Callable[[Refused], Exception]) -> RecordT | None:
    """Start a run in `directory`: a new one, or (with `resume`) the one it holds.

    Args:
      resume: continue the run the directory holds, if it is the requested one.
      read_record: the record on disk (called only when resuming; raises when it is damaged).
      differences: how a record differs from the requested run (empty: it is the requested run).
      refuse: the error to raise for a refusal.
    Returns:
      None for a new run (the directory now exists, without temporary files of ours); the record
      for a resumed one (its temporary files are the caller's to remove, once it has checked the rest).
    """
    root = directory.root
    if root.exists() and not root.is_dir():
        raise refuse(Refused(Refusal.NOT_A_DIRECTORY))
    entries = directory.entries()
    if not entries:
        root.mkdir(parents=True, exist_ok=True)
        directory.remove_temporary_files()
        return None
    if not directory.record.exists():
        raise refuse(Refused(Refusal.NOT_A_RUN, entries[0].name))
    if not resume:
        raise refuse(Refused(Refusal.NOT_RESUMING, entries[0].name))
    record = read_record()
    differs = tuple(differences(record))
    if differs:
        raise refuse(Refused(Refusal.ANOTHER_RUN, entries[0].name, differs))
    return record
