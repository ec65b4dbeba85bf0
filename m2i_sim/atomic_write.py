"""Atomic file writes: write beside the target, fsync, then rename onto it.

A reader (or a run interrupted half-way) sees either the old file or the complete new one, never
a partial one. The temporary name `.<name>.tmp-<pid>` starts with a dot, so directory scans can
tell it from real files.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def temporary_path(path: Path) -> Path:
    """Where `path` is written before it is moved into place."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_atomically(path: str | Path, write: Callable[[IO[Any]], object], mode: str = "wb") -> Path:
    """Call `write(handle)` on a temporary file next to `path`, then rename it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        with open(tmp, mode) as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_json_atomically(path: str | Path, data: Any) -> Path:
    """Write `data` as indented JSON (no NaN or infinity: they are not JSON), atomically."""
    def dump(handle: IO[Any]) -> None:
        json.dump(data, handle, indent=2, allow_nan=False)
        handle.write("\n")

    return write_atomically(path, dump, mode="w")
