"""Staging directories: a dataset is written into a hidden directory beside its target, then renamed onto it.

The staging directory of `out_dir` is `.<name>.partial-<pid>` in the same parent. The target must be
absent or an empty directory, before the writing and again when the finished dataset is moved into
place; a staging directory whose process is gone (a killed writer) is removed by the next writer.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

from m2i_sim.errors import DatasetError


def staging_directory(out_dir: Path) -> Path:
    """Where this process writes the dataset bound for `out_dir`."""
    return out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"


def _staging_re(name: str) -> re.Pattern[str]:
    return re.compile(rf"\.{re.escape(name)}\.partial-(\d+)")


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_dead_staging(directory: Path) -> None:
    """Remove staging directories for `directory` left by writers that were killed (their process is gone)."""
    parent, pattern = directory.parent, _staging_re(directory.name)
    if not parent.is_dir():
        return
    for entry in parent.iterdir():
        match = pattern.fullmatch(entry.name)
        if match and entry.is_dir() and int(match.group(1)) != os.getpid() and not _process_alive(int(match.group(1))):
            shutil.rmtree(entry, ignore_errors=True)


def check_new_target(directory: Path) -> None:
    """Raise unless `directory` is absent or an empty directory."""
    if directory.exists() and not directory.is_dir():
        raise DatasetError(f"{directory}: exists and is not a directory")
    if directory.is_dir():
        entries = sorted(directory.iterdir())
        if entries:
            raise DatasetError(f"{directory}: directory is not empty (holds {entries[0].name}); "
                               f"pick a new or empty directory")


def _fsync_directory(directory: Path) -> None:
    """Flush a directory's entries to disk, where the system allows it."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def publish(staging: Path, out_dir: Path) -> None:
    """Move the finished dataset in `staging` onto `out_dir` in one rename (an empty directory there is replaced)."""
    _fsync_directory(staging)
    check_new_target(out_dir)
    try:
        os.replace(staging, out_dir)
    except OSError as error:
        raise DatasetError(f"{out_dir}: cannot move the finished dataset into place "
                           f"({error.strerror or error})") from error
    _fsync_directory(out_dir.parent)
