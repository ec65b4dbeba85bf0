"""A memory-mapped feature cache: the training samples of one dataset split, built once, read from disk.

`cached_split_samples(data_dir, split, kind, config, cache_root)` returns a `CachedSamples` sequence that
`fit` reads in place of the list `load_split_samples` builds: `len`, integer indexing (numpy ints too)
and slicing, each item the same `AgentSample` (or `PairSample` for joint) the builder gives, every
array bitwise equal. Items are read from memory-mapped files on demand, so a run holds no more than
one batch of samples in memory whatever the number of scenes (the mapped pages are the kernel's page
cache, which it can drop).

The cache's layout, its key and its writer are in `feature_cache_layout.py`; opening and checking a
cache in `feature_cache_reader.py`; this module builds a cache or reuses one (the names the rest of
the project uses are importable from here).

Building: scenes are turned into samples chunk by chunk by the worker pool of `samples.py`
(`iter_sample_chunks`) and appended to the files of a temporary directory `.<name>.tmp-<pid>` next to
the cache, hashed as they are written; `cache.json` is written last and the directory is renamed into
place, so a cache directory that exists is complete. A builder holds an exclusive lock
(`.<name>.lock`, fcntl) while it builds: a second process asking for the same cache (another DDP
rank, another run) waits and then reuses it, and the builder that takes the lock removes temporary
directories a killed build left behind and builds from the start (an interrupted build is rebuilt,
not resumed).

A cache that does not match the request is an error, never rebuilt behind the caller's back (what is
checked: `feature_cache_reader.py`). Delete the directory to rebuild it.
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from m2i_sim.errors import SpecError
from m2i_sim.features.config import FeatureConfig
from m2i_sim.training.feature_cache_layout import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MANIFEST_NAME,
    CacheKey,
    features_source_sha256,
    write_cache,
)
from m2i_sim.training.feature_cache_reader import CachedSamples, open_cache
from m2i_sim.training.samples import iter_sample_chunks

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "MANIFEST_NAME", "CacheKey", "CachedSamples", "build_cache",
           "cached_split_samples", "features_source_sha256", "open_cache", "write_cache"]

def _temporary_directory(target: Path) -> Path:
    return target.with_name(f".{target.name}.tmp-{os.getpid()}")


def _remove_strays(target: Path) -> None:
    """Temporary directories of earlier, interrupted builds of `target` (call with the lock held)."""
    pattern = re.compile(rf"\.{re.escape(target.name)}\.tmp-\d+")
    for entry in target.parent.iterdir():
        if pattern.fullmatch(entry.name) and entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)


def _fsync_directory(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def build_cache(target: Path, key: CacheKey, chunks: Iterator[tuple[list[Any], int]], *, progress: bool = True,
                total_scenes: int | None = None) -> None:
    """Write the cache of `key` from `chunks` into a temporary directory and rename it onto `target`
    (which must not exist). The caller holds the lock (`cached_split_samples` does)."""
    tmp = _temporary_directory(target)
    tmp.mkdir()
    try:
        write_cache(tmp, key, chunks, progress=progress, total_scenes=total_scenes)
        _fsync_directory(tmp)
        os.rename(tmp, target)
        _fsync_directory(target.parent)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def cached_split_samples(data_dir: str | Path, split: str, kind: str, config: FeatureConfig,
                         cache_root: str | Path, *, workers: int = 1, progress: bool = True,
                         relation_both_orders: bool = False, verify: bool = True) -> CachedSamples:
    """The samples of `kind` of one split of the dataset `data_dir`, from the cache under `cache_root`:
    reused when it exists (a mismatch is an error: `feature_cache_reader`), else built first with
    `workers` processes. Every sample of the split is cached; slice the result for fewer."""
    from m2i_sim.scenario.dataset import iter_dataset, read_manifest

    key = CacheKey.for_dataset(data_dir, split, kind, config, relation_both_orders)
    root = Path(cache_root)
    if root.exists() and not root.is_dir():
        raise SpecError(f"feature_cache: {root} is not a directory")
    target = root / key.directory_name
    if not target.exists():
        root.mkdir(parents=True, exist_ok=True)
        with open(root / f".{key.directory_name}.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the process dies
            if not target.exists():  # nobody built it while we waited
                _remove_strays(target)
                manifest = read_manifest(data_dir)
                total = sum(r.num_scenes for r in manifest.shards if r.split == split)
                chunks = iter_sample_chunks(iter_dataset(Path(data_dir), split), kind, config, workers=workers,
                                            relation_both_orders=relation_both_orders)
                try:
                    build_cache(target, key, chunks, progress=progress, total_scenes=total)
                finally:
                    chunks.close()
    return open_cache(target, key, verify=verify)
