"""A memory-mapped feature cache: the training samples of one dataset split, built once, read from disk.

`cached_split_samples(data_dir, split, kind, config, cache_root)` returns a `CachedSamples` sequence that
`fit` reads in place of the list `load_split_samples` builds: `len`, integer indexing (numpy ints too)
and slicing, each item the same `AgentSample` (or `PairSample` for joint) the builder gives, every
array bitwise equal. Items are read from memory-mapped files on demand, so a run holds no more than
one batch of samples in memory whatever the number of scenes (the mapped pages are the kernel's page
cache, which it can drop).

Layout: one cache directory per (kind, split, relation both orders) under the cache root,
`<root>/<kind>-<split>[-both-orders]/`, holding

    cache.json       what the cache holds (see `CacheKey`), the sample count, each array's dtype,
                     shape and sha256 (format `m2i_sim.feature_cache`, version `FORMAT_VERSION`)
    <array>.bin      one raw C-order array per name in `_LAYOUT` (np.memmap with the recorded
                     dtype and shape), rows = agent samples (a joint item is two rows, first, second)

Ragged data (vectors, vector masks, polyline owners: one row per polyline; goal candidates: one row
per goal; scenario ids: one byte per row) is concatenated over samples, with an `*_offsets` array of
length rows + 1, so that sample i owns `flat[offsets[i]:offsets[i + 1]]`. Rasters (0/1 uint8) are
bit-packed along their last axis (`np.packbits`, 8x smaller). Scalars keep their exact values: speeds
and frames as float64, indices as int64, `other` = -1 for None. `pair_features` has F columns when the
feature config has `relation_pair_features` (every sample then has an `other`), none otherwise.

Building: scenes are turned into samples chunk by chunk by the worker pool of `samples.py`
(`iter_sample_chunks`) and appended to the files of a temporary directory `.<name>.tmp-<pid>` next to
the cache, hashed as they are written; `cache.json` is written last and the directory is renamed into
place, so a cache directory that exists is complete. A builder holds an exclusive lock
(`.<name>.lock`, fcntl) while it builds: a second process asking for the same cache (another DDP
rank, another run) waits and then reuses it, and the builder that takes the lock removes temporary
directories a killed build left behind and builds from the start (an interrupted build is rebuilt,
not resumed).

A cache that does not match the request is an error, never rebuilt behind the caller's back: another
dataset (sha256 of its manifest.json), split, kind, feature config, `relation_both_orders`, or
feature code (sha256 of the `m2i_sim.features` sources, so that a cache cannot outlive the code that
built it) is a `DatasetError` naming cache.json and the field; a missing, truncated or modified array
file is a `DatasetError` naming the file (sizes and offsets are always checked on open, the sha256 of
every file too unless `verify=False`). Delete the directory to rebuild it.
"""

from __future__ import annotations

import dataclasses
import enum
import fcntl
import functools
import hashlib
import json
import math
import operator
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, overload

import numpy as np
from tqdm import tqdm

from m2i_sim.atomic_write import write_json_atomically
from m2i_sim.errors import DatasetError, SpecError
from m2i_sim.features.batch import NUM_PAIR_FEATURES
from m2i_sim.features.builder import AgentSample
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.frame import AgentFrame
from m2i_sim.features.pair import PairSample
from m2i_sim.features.vectors import NUM_CHANNELS
from m2i_sim.scenario.types import NUM_FUTURE_STEPS
from m2i_sim.training.samples import check_kind, iter_sample_chunks

FORMAT_NAME = "m2i_sim.feature_cache"
FORMAT_VERSION = 1
MANIFEST_NAME = "cache.json"
_HASH_BLOCK_BYTES = 1 << 24
_NO_OTHER = -1  # `other` of a sample without one


class _Rows(enum.Enum):
    """What an array's rows count: agent samples, samples + 1 (offsets), or ragged rows of all samples."""

    SAMPLE = enum.auto()
    OFFSETS = enum.auto()
    POLYLINE = enum.auto()
    GOAL = enum.auto()
    ID_BYTE = enum.auto()


@dataclasses.dataclass(frozen=True)
class _ArraySpec:
    """One cached array: its dtype, what its rows count, and the shape of one row for a feature config."""

    name: str
    dtype: str
    rows: _Rows
    row_shape: Callable[[FeatureConfig], tuple[int, ...]]


def _raster_bits_shape(config: FeatureConfig) -> tuple[int, ...]:
    return (config.raster_channels, config.raster_size_px, math.ceil(config.raster_size_px / 8))


def _pair_features_shape(config: FeatureConfig) -> tuple[int, ...]:
    return (NUM_PAIR_FEATURES if config.relation_pair_features else 0,)


_LAYOUT: tuple[_ArraySpec, ...] = (
    _ArraySpec("polyline_offsets", "int64", _Rows.OFFSETS, lambda c: ()),
    _ArraySpec("vectors", "float32", _Rows.POLYLINE, lambda c: (c.max_vectors, NUM_CHANNELS)),
    _ArraySpec("vector_mask", "bool", _Rows.POLYLINE, lambda c: (c.max_vectors,)),
    _ArraySpec("polyline_agent", "int64", _Rows.POLYLINE, lambda c: ()),
    _ArraySpec("goal_offsets", "int64", _Rows.OFFSETS, lambda c: ()),
    _ArraySpec("goals_m", "float32", _Rows.GOAL, lambda c: (2,)),
    _ArraySpec("raster_bits", "uint8", _Rows.SAMPLE, _raster_bits_shape),
    _ArraySpec("speed_mps", "float64", _Rows.SAMPLE, lambda c: ()),
    _ArraySpec("frame", "float64", _Rows.SAMPLE, lambda c: (3,)),  # origin x, origin y, heading
    _ArraySpec("future_m", "float32", _Rows.SAMPLE, lambda c: (NUM_FUTURE_STEPS, 2)),
    _ArraySpec("future_valid", "bool", _Rows.SAMPLE, lambda c: (NUM_FUTURE_STEPS,)),
    _ArraySpec("influencer_future_m", "float32", _Rows.SAMPLE, lambda c: (NUM_FUTURE_STEPS, 2)),
    _ArraySpec("has_influencer", "bool", _Rows.SAMPLE, lambda c: ()),
    _ArraySpec("goal_target", "int64", _Rows.SAMPLE, lambda c: ()),
    _ArraySpec("relation_label", "int64", _Rows.SAMPLE, lambda c: ()),
    _ArraySpec("agent", "int64", _Rows.SAMPLE, lambda c: ()),
    _ArraySpec("other", "int64", _Rows.SAMPLE, lambda c: ()),
    _ArraySpec("pair_features", "float32", _Rows.SAMPLE, _pair_features_shape),
    _ArraySpec("scenario_id_offsets", "int64", _Rows.OFFSETS, lambda c: ()),
    _ArraySpec("scenario_id_utf8", "uint8", _Rows.ID_BYTE, lambda c: ()),
)
_RAGGED = {_Rows.POLYLINE: "polyline_offsets", _Rows.GOAL: "goal_offsets", _Rows.ID_BYTE: "scenario_id_offsets"}


@functools.cache
def features_source_sha256() -> str:
    """sha256 over the source files of `m2i_sim.features` (names and bytes): the code that makes samples."""
    from m2i_sim import features

    digest = hashlib.sha256()
    for path in sorted(Path(features.__file__).parent.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(_HASH_BLOCK_BYTES):
            digest.update(block)
    return digest.hexdigest()


@dataclasses.dataclass(frozen=True)
class CacheKey:
    """What one cache holds: the samples of `kind` of one split of one dataset, for one feature config.

    Fields:
      dataset_manifest_sha256: sha256 of the dataset's manifest.json (it records every shard's sha256,
        so it names the dataset's content).
      split: the dataset split ("train", "val", ...).
      kind: relation, marginal, conditional or joint.
      feature_config: the sizes the samples were built with.
      relation_both_orders: relation kind: each pair in both orders.
      features_source_sha256: `features_source_sha256()` of the code that built them.
    """

    dataset_manifest_sha256: str
    split: str
    kind: str
    feature_config: FeatureConfig
    relation_both_orders: bool = False
    features_source_sha256: str = dataclasses.field(default_factory=features_source_sha256)

    def __post_init__(self) -> None:
        check_kind(self.kind)
        if self.relation_both_orders and self.kind != "relation":
            raise SpecError(f"relation_both_orders: only for the relation kind, not {self.kind}")
        if not re.fullmatch(r"[A-Za-z0-9_]+", self.split):
            raise SpecError(f"split: expected a split name (letters, digits, _), got {self.split!r}")

    @staticmethod
    def for_dataset(data_dir: str | Path, split: str, kind: str, feature_config: FeatureConfig,
                    relation_both_orders: bool = False) -> CacheKey:
        from m2i_sim.scenario.dataset import MANIFEST_NAME as DATASET_MANIFEST, read_manifest

        read_manifest(data_dir)  # a clear error when data_dir is no dataset
        digest = _file_sha256(Path(data_dir) / DATASET_MANIFEST)
        return CacheKey(digest, split, check_kind(kind), feature_config, relation_both_orders)

    @property
    def directory_name(self) -> str:
        return f"{self.kind}-{self.split}" + ("-both-orders" if self.relation_both_orders else "")

    @property
    def samples_per_item(self) -> int:
        """Agent-sample rows per item: 2 for joint (first, second), else 1."""
        return 2 if self.kind == "joint" else 1

    def identity(self) -> dict[str, Any]:
        """The fields a cache must match, flat (`feature_config.<name>`), as plain JSON values."""
        values: dict[str, Any] = {"kind": self.kind, "split": self.split,
                                  "relation_both_orders": self.relation_both_orders,
                                  "dataset_manifest_sha256": self.dataset_manifest_sha256}
        values.update({f"feature_config.{k}": v for k, v in dataclasses.asdict(self.feature_config).items()})
        values["features_source_sha256"] = self.features_source_sha256
        return values


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def _checked(sample: AgentSample, where: str, name: str, dtype: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """`sample.<name>` if it is an ndarray of exactly `dtype` and `shape` (None: any length)."""
    value = getattr(sample, name)
    ok = (isinstance(value, np.ndarray) and value.dtype == np.dtype(dtype) and value.ndim == len(shape)
          and all(want is None or have == want for have, want in zip(value.shape, shape)))
    if not ok:
        raise SpecError(f"{where}.{name}: expected a {dtype} array of shape {shape} (None: any), got "
                        f"{getattr(value, 'dtype', type(value).__name__)} {getattr(value, 'shape', '')}")
    return value


def _encode(samples: Sequence[AgentSample], config: FeatureConfig, first_row: int) -> dict[str, np.ndarray]:
    """The rows that `samples` (agent-sample rows first_row, ...) add to each cached array; offsets are
    relative to this chunk's first ragged row (the writer shifts them)."""
    V, R, S = config.max_vectors, config.raster_channels, config.raster_size_px
    rows: dict[str, list[np.ndarray]] = {spec.name: [] for spec in _LAYOUT}
    for i, sample in enumerate(samples):
        where = f"samples[{first_row + i}]"
        if not isinstance(sample, AgentSample):
            raise SpecError(f"{where}: expected an AgentSample, got {type(sample).__name__}")
        vectors = _checked(sample, where, "vectors", "float32", (None, V, NUM_CHANNELS))
        count = len(vectors)
        if count > config.max_polylines:
            raise SpecError(f"{where}.vectors: {count} polylines, the feature config allows {config.max_polylines}")
        raster = _checked(sample, where, "raster", "uint8", (R, S, S))
        if raster.size and raster.max() > 1:
            raise SpecError(f"{where}.raster: expected only 0 and 1 (it is bit-packed), got {int(raster.max())}")
        goals = _checked(sample, where, "goals_m", "float32", (None, 2))
        if len(goals) > config.max_goals:
            raise SpecError(f"{where}.goals_m: {len(goals)} goals, the feature config allows {config.max_goals}")
        identifier = np.frombuffer(str(sample.scenario_id).encode("utf-8"), np.uint8)
        rows["vectors"].append(vectors)
        rows["vector_mask"].append(_checked(sample, where, "vector_mask", "bool", (count, V)))
        rows["polyline_agent"].append(_checked(sample, where, "polyline_agent", "int64", (count,)))
        rows["polyline_offsets"].append(np.array([count], np.int64))
        rows["goals_m"].append(goals)
        rows["goal_offsets"].append(np.array([len(goals)], np.int64))
        rows["raster_bits"].append(np.packbits(raster, axis=-1)[None])
        rows["speed_mps"].append(np.array([sample.speed_mps], np.float64))
        frame = sample.frame
        rows["frame"].append(np.array([[*frame.origin_xy_m, frame.heading_rad]], np.float64))
        for name, dtype, shape in (("future_m", "float32", (NUM_FUTURE_STEPS, 2)),
                                   ("future_valid", "bool", (NUM_FUTURE_STEPS,)),
                                   ("influencer_future_m", "float32", (NUM_FUTURE_STEPS, 2))):
            rows[name].append(_checked(sample, where, name, dtype, shape)[None])
        rows["has_influencer"].append(np.array([sample.has_influencer], bool))
        for name in ("goal_target", "relation_label", "agent"):
            rows[name].append(np.array([getattr(sample, name)], np.int64))
        rows["other"].append(np.array([_NO_OTHER if sample.other is None else sample.other], np.int64))
        rows["pair_features"].append(
            _checked(sample, where, "pair_features", "float32", (NUM_PAIR_FEATURES,))[None]
            if config.relation_pair_features else np.zeros((1, 0), np.float32))
        rows["scenario_id_offsets"].append(np.array([len(identifier)], np.int64))
        rows["scenario_id_utf8"].append(identifier)
    out = {}
    for spec in _LAYOUT:
        shape = (0, *spec.row_shape(config))
        out[spec.name] = (np.concatenate(rows[spec.name]).astype(spec.dtype, copy=False) if rows[spec.name]
                          else np.zeros(shape, spec.dtype))
        if spec.rows == _Rows.OFFSETS:
            out[spec.name] = np.cumsum(out[spec.name])  # ends of each sample's ragged rows, chunk-relative
    return out


class _ArrayFile:
    """One array being written: raw C-order rows appended to a file, hashed as they go."""

    def __init__(self, path: Path, spec: _ArraySpec, config: FeatureConfig) -> None:
        self.path, self.spec = path, spec
        self.row_shape = tuple(spec.row_shape(config))
        self.rows = 0
        self.digest = hashlib.sha256()
        self.handle: IO[bytes] = open(path, "wb")

    def append(self, rows: np.ndarray) -> None:
        data = np.ascontiguousarray(rows, self.spec.dtype)
        assert data.shape[1:] == self.row_shape, (self.spec.name, data.shape, self.row_shape)
        buffer = data.tobytes()
        self.handle.write(buffer)
        self.digest.update(buffer)
        self.rows += len(data)

    def close(self) -> dict[str, Any]:
        """fsync and close; the manifest entry of this array."""
        self.handle.flush()
        os.fsync(self.handle.fileno())
        self.handle.close()
        return {"file": self.path.name, "dtype": self.spec.dtype, "shape": [self.rows, *self.row_shape],
                "sha256": self.digest.hexdigest()}


def _flatten(items: Sequence[Any], kind: str) -> list[AgentSample]:
    if kind != "joint":
        return list(items)
    return [sample for pair in items for sample in (pair.first, pair.second)]


def _ragged_of(offsets_name: str) -> str:
    """The flat array whose rows `offsets_name` counts (any one of them: they share their rows)."""
    rows = next(r for r, name in _RAGGED.items() if name == offsets_name)
    return next(spec.name for spec in _LAYOUT if spec.rows == rows)


def write_cache(directory: Path, key: CacheKey, chunks: Iterator[tuple[list[Any], int]], *,
                progress: bool = True, total_scenes: int | None = None) -> dict[str, Any]:
    """Write the items of `chunks` ((items, scene count) pairs) as a cache of `key` into `directory`
    (a new, empty directory: the caller renames it into place); returns the manifest written."""
    started = time.perf_counter()
    config = key.feature_config
    files = {spec.name: _ArrayFile(directory / f"{spec.name}.bin", spec, config) for spec in _LAYOUT}
    ends = {name: 0 for name in _RAGGED.values()}  # ragged rows written so far, per offsets array
    for name in ends:
        files[name].append(np.zeros(1, np.int64))
    bar = tqdm(total=total_scenes, desc=f"{key.kind} {key.split} samples -> cache", unit="scene",
               disable=not progress, leave=False)
    items = scenes = 0
    try:
        for built, count in chunks:
            samples = _flatten(built, key.kind)
            encoded = _encode(samples, config, files["agent"].rows)
            for name, rows in encoded.items():
                files[name].append(rows + ends[name] if name in ends else rows)
            for name in ends:
                ends[name] = files[_ragged_of(name)].rows
            items += len(built)
            scenes += count
            bar.update(count)
            bar.set_postfix(samples=items)
    finally:
        bar.close()
        entries = {name: file.close() for name, file in files.items()}
    manifest = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **key.identity(),
                "num_scenes": scenes, "num_items": items, "samples_per_item": key.samples_per_item,
                "build_seconds": round(time.perf_counter() - started, 3), "arrays": entries}
    write_json_atomically(directory / MANIFEST_NAME, manifest)
    return manifest


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class CachedSamples(Sequence[Any]):
    """The items of one cache, read from its memory-mapped arrays (see the module docstring).

    `samples[i]` builds item i from the files (copies: the arrays are writeable and independent of
    the mapping); `samples[a:b]` is a `CachedSamples` over those items, sharing the mapping.
    """

    directory: Path
    key: CacheKey
    arrays: dict[str, np.ndarray]
    indices: range

    def __len__(self) -> int:
        return len(self.indices)

    @overload
    def __getitem__(self, index: int) -> Any: ...

    @overload
    def __getitem__(self, index: slice) -> CachedSamples: ...

    def __getitem__(self, index: int | slice) -> Any:
        if isinstance(index, slice):
            return dataclasses.replace(self, indices=self.indices[index])
        item = self.indices[operator.index(index)]  # IndexError when out of range
        if self.key.samples_per_item == 2:
            return PairSample(self.agent_sample(2 * item), self.agent_sample(2 * item + 1))
        return self.agent_sample(item)

    def agent_sample(self, row: int) -> AgentSample:
        """Agent-sample row `row` of the cache (item row // 2 of a joint cache)."""
        a, config = self.arrays, self.key.feature_config
        p0, p1 = (int(v) for v in a["polyline_offsets"][row:row + 2])
        g0, g1 = (int(v) for v in a["goal_offsets"][row:row + 2])
        s0, s1 = (int(v) for v in a["scenario_id_offsets"][row:row + 2])
        x_m, y_m, heading_rad = (float(v) for v in a["frame"][row])
        other = int(a["other"][row])
        return AgentSample(
            vectors=np.array(a["vectors"][p0:p1]), vector_mask=np.array(a["vector_mask"][p0:p1]),
            polyline_agent=np.array(a["polyline_agent"][p0:p1]),
            raster=np.unpackbits(a["raster_bits"][row], axis=-1, count=config.raster_size_px),
            goals_m=np.array(a["goals_m"][g0:g1]), speed_mps=float(a["speed_mps"][row]),
            future_m=np.array(a["future_m"][row]), future_valid=np.array(a["future_valid"][row]),
            goal_target=int(a["goal_target"][row]), relation_label=int(a["relation_label"][row]),
            influencer_future_m=np.array(a["influencer_future_m"][row]),
            has_influencer=bool(a["has_influencer"][row]), frame=AgentFrame((x_m, y_m), heading_rad),
            scenario_id=bytes(a["scenario_id_utf8"][s0:s1]).decode("utf-8"), agent=int(a["agent"][row]),
            other=None if other == _NO_OTHER else other,
            pair_features=np.array(a["pair_features"][row]) if config.relation_pair_features else None)


def _read_manifest(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise DatasetError(f"{path}: missing: {path.parent} is not a feature cache (delete it to rebuild)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path}: not a readable feature-cache manifest ({error})") from error
    if not isinstance(manifest, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(manifest).__name__}")
    return manifest


def _check_identity(path: Path, manifest: dict[str, Any], key: CacheKey) -> None:
    if manifest.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path}: format: expected {FORMAT_NAME!r}, got {manifest.get('format')!r}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: format_version: {manifest.get('format_version')!r}, this code reads "
                           f"{FORMAT_VERSION}; delete {path.parent} to rebuild it")
    for field, wanted in key.identity().items():
        if field not in manifest:
            raise DatasetError(f"{path}: {field}: missing")
        if manifest[field] != wanted or type(manifest[field]) is not type(wanted):
            raise DatasetError(f"{path}: {field}: the cache holds {manifest[field]!r}, this run needs {wanted!r}; "
                               f"delete {path.parent} to rebuild it, or use another cache directory")


def _field(path: Path, data: dict[str, Any], name: str, kind: type) -> Any:
    value = data.get(name)
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise DatasetError(f"{path}: {name}: expected a {kind.__name__}, got {value!r}")
    return value


def _map_array(directory: Path, path: Path, spec: _ArraySpec, entry: Any, rows: int, config: FeatureConfig,
               verify: bool) -> np.ndarray:
    where = f"{path}: arrays.{spec.name}"
    if not isinstance(entry, dict):
        raise DatasetError(f"{where}: missing")
    shape = (rows, *spec.row_shape(config))
    if entry.get("dtype") != spec.dtype or entry.get("shape") != list(shape) or entry.get("file") != f"{spec.name}.bin":
        raise DatasetError(f"{where}: expected {spec.dtype} {list(shape)} in {spec.name}.bin, the manifest says "
                           f"{entry.get('dtype')!r} {entry.get('shape')!r} in {entry.get('file')!r}")
    file = directory / entry["file"]
    size = file.stat().st_size if file.is_file() else None
    expected = math.prod(shape) * np.dtype(spec.dtype).itemsize
    if size != expected:
        raise DatasetError(f"{file}: {'missing' if size is None else f'{size} bytes'}, expected {expected} "
                           f"(truncated or modified); delete {directory} to rebuild it")
    if verify and _file_sha256(file) != entry.get("sha256"):
        raise DatasetError(f"{file}: sha256 does not match arrays.{spec.name}.sha256 in {path} (modified); "
                           f"delete {directory} to rebuild it")
    if expected == 0:
        return np.zeros(shape, spec.dtype)
    # a plain read-only ndarray over the mapping (it keeps the mmap alive): indexing an np.memmap costs
    # ~7 us more per access in Python, a sixth of an item's read time
    return np.asarray(np.memmap(file, dtype=spec.dtype, mode="r", shape=shape))


def open_cache(directory: str | Path, key: CacheKey, *, verify: bool = True) -> CachedSamples:
    """The complete cache in `directory`, after checking that it holds `key`'s samples (see the module
    docstring for the checks; `verify` also compares every file's sha256, which reads it all once)."""
    directory = Path(directory)
    path = directory / MANIFEST_NAME
    manifest = _read_manifest(path)
    _check_identity(path, manifest, key)
    items = _field(path, manifest, "num_items", int)
    if _field(path, manifest, "samples_per_item", int) != key.samples_per_item or items < 0:
        raise DatasetError(f"{path}: samples_per_item / num_items: {manifest['samples_per_item']!r} / {items!r} "
                           f"do not fit the {key.kind} kind")
    entries = _field(path, manifest, "arrays", dict)
    unknown = sorted(set(entries) - {spec.name for spec in _LAYOUT})
    if unknown:
        raise DatasetError(f"{path}: arrays.{unknown[0]}: not an array of format version {FORMAT_VERSION}")
    samples = items * key.samples_per_item
    arrays: dict[str, np.ndarray] = {}
    for spec in _LAYOUT:  # offsets first: they give the ragged arrays' lengths
        if spec.rows in _RAGGED:
            rows = int(arrays[_RAGGED[spec.rows]][-1])
        else:
            rows = samples + (spec.rows == _Rows.OFFSETS)
        arrays[spec.name] = _map_array(directory, path, spec, entries.get(spec.name), rows,
                                       key.feature_config, verify)
        if spec.rows == _Rows.OFFSETS:
            counts = np.diff(arrays[spec.name])
            limit = {"polyline_offsets": key.feature_config.max_polylines,
                     "goal_offsets": key.feature_config.max_goals}.get(spec.name)
            if arrays[spec.name][0] != 0 or (counts < 0).any() or (limit is not None and (counts > limit).any()):
                raise DatasetError(f"{directory / entries[spec.name]['file']}: offsets do not start at 0, "
                                   f"decrease, or exceed the feature config's limit; delete {directory} to rebuild it")
    return CachedSamples(directory, key, arrays, range(items))


# ---------------------------------------------------------------------------------------------
# Build or reuse
# ---------------------------------------------------------------------------------------------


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
    reused when it exists (a mismatch is an error, see the module docstring), else built first with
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
