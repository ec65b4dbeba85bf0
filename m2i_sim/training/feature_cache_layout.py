"""The feature cache's on-disk layout, what a cache holds (`CacheKey`), and its writer (`write_cache`).

Layout: one cache directory per (kind, split, relation both orders) under the cache root,
`<root>/<kind>-<split>[-both-orders]/`, holding

    cache.json       what the cache holds (see `CacheKey`), the sample count, each array's dtype,
                     shape and sha256 (format `m2i_sim.feature_cache`, version `FORMAT_VERSION`)
    <array>.bin      one raw C-order array per name in `LAYOUT` (np.memmap with the recorded
                     dtype and shape), rows = agent samples (a joint item is two rows, first, second)

Ragged data (vectors, vector masks, polyline owners: one row per polyline; goal candidates: one row
per goal; scenario ids: one byte per row) is concatenated over samples, with an `*_offsets` array of
length rows + 1, so that sample i owns `flat[offsets[i]:offsets[i + 1]]`. Rasters (0/1 uint8) are
bit-packed along their last axis (`np.packbits`, 8x smaller). Scalars keep their exact values: speeds
and frames as float64, indices as int64, `other` = -1 for None. `pair_features` has F columns when the
feature config has `relation_pair_features` (every sample then has an `other`), none otherwise;
`other_future_m` and `other_future_valid` have T_f rows per sample when it has `relation_other_future`
(zeros and False for a sample without an `other`), none otherwise.

`write_cache` appends the arrays chunk by chunk, hashing them as they are written, and writes
`cache.json` last; `feature_cache.py` builds a cache in a temporary directory and renames it into
place, `feature_cache_reader.py` opens and checks one.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import math
import os
import re
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
from tqdm import tqdm

from m2i_sim.atomic_write import write_json_atomically
from m2i_sim.arrays import check_array
from m2i_sim.errors import SpecError
from m2i_sim.features.batch import NUM_PAIR_FEATURES
from m2i_sim.features.builder import AgentSample
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.vectors import NUM_CHANNELS
from m2i_sim.scenario.types import NUM_FUTURE_STEPS
from m2i_sim.training.samples import check_kind

FORMAT_NAME = "m2i_sim.feature_cache"
FORMAT_VERSION = 2  # 2: other_future_m, other_future_valid
MANIFEST_NAME = "cache.json"
_HASH_BLOCK_BYTES = 1 << 24
NO_OTHER = -1  # `other` of a sample without one


class Rows(enum.Enum):
    """What an array's rows count: agent samples, samples + 1 (offsets), or ragged rows of all samples."""

    SAMPLE = enum.auto()
    OFFSETS = enum.auto()
    POLYLINE = enum.auto()
    GOAL = enum.auto()
    ID_BYTE = enum.auto()


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """One cached array: its dtype, what its rows count, and the shape of one row for a feature config."""

    name: str
    dtype: str
    rows: Rows
    row_shape: Callable[[FeatureConfig], tuple[int, ...]]


def _raster_bits_shape(config: FeatureConfig) -> tuple[int, ...]:
    return (config.raster_channels, config.raster_size_px, math.ceil(config.raster_size_px / 8))


def _pair_features_shape(config: FeatureConfig) -> tuple[int, ...]:
    return (NUM_PAIR_FEATURES if config.relation_pair_features else 0,)


def _other_future_shape(config: FeatureConfig) -> tuple[int, ...]:
    return (NUM_FUTURE_STEPS if config.relation_other_future else 0, 2)


def _other_valid_shape(config: FeatureConfig) -> tuple[int, ...]:
    return (NUM_FUTURE_STEPS if config.relation_other_future else 0,)


LAYOUT: tuple[ArraySpec, ...] = (
    ArraySpec("polyline_offsets", "int64", Rows.OFFSETS, lambda c: ()),
    ArraySpec("vectors", "float32", Rows.POLYLINE, lambda c: (c.max_vectors, NUM_CHANNELS)),
    ArraySpec("vector_mask", "bool", Rows.POLYLINE, lambda c: (c.max_vectors,)),
    ArraySpec("polyline_agent", "int64", Rows.POLYLINE, lambda c: ()),
    ArraySpec("goal_offsets", "int64", Rows.OFFSETS, lambda c: ()),
    ArraySpec("goals_m", "float32", Rows.GOAL, lambda c: (2,)),
    ArraySpec("raster_bits", "uint8", Rows.SAMPLE, _raster_bits_shape),
    ArraySpec("speed_mps", "float64", Rows.SAMPLE, lambda c: ()),
    ArraySpec("frame", "float64", Rows.SAMPLE, lambda c: (3,)),  # origin x, origin y, heading
    ArraySpec("future_m", "float32", Rows.SAMPLE, lambda c: (NUM_FUTURE_STEPS, 2)),
    ArraySpec("future_valid", "bool", Rows.SAMPLE, lambda c: (NUM_FUTURE_STEPS,)),
    ArraySpec("influencer_future_m", "float32", Rows.SAMPLE, lambda c: (NUM_FUTURE_STEPS, 2)),
    ArraySpec("has_influencer", "bool", Rows.SAMPLE, lambda c: ()),
    ArraySpec("goal_target", "int64", Rows.SAMPLE, lambda c: ()),
    ArraySpec("relation_label", "int64", Rows.SAMPLE, lambda c: ()),
    ArraySpec("agent", "int64", Rows.SAMPLE, lambda c: ()),
    ArraySpec("other", "int64", Rows.SAMPLE, lambda c: ()),
    ArraySpec("pair_features", "float32", Rows.SAMPLE, _pair_features_shape),
    ArraySpec("other_future_m", "float32", Rows.SAMPLE, _other_future_shape),
    ArraySpec("other_future_valid", "bool", Rows.SAMPLE, _other_valid_shape),
    ArraySpec("scenario_id_offsets", "int64", Rows.OFFSETS, lambda c: ()),
    ArraySpec("scenario_id_utf8", "uint8", Rows.ID_BYTE, lambda c: ()),
)
RAGGED = {Rows.POLYLINE: "polyline_offsets", Rows.GOAL: "goal_offsets", Rows.ID_BYTE: "scenario_id_offsets"}


@functools.cache
def features_source_sha256() -> str:
    """sha256 over the source files of `m2i_sim.features` (names and bytes): the code that makes samples."""
    from m2i_sim import features

    digest = hashlib.sha256()
    for path in sorted(Path(features.__file__).parent.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def file_sha256(path: Path) -> str:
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
        digest = file_sha256(Path(data_dir) / DATASET_MANIFEST)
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
    """`sample.<name>` if it is an ndarray of exactly `dtype` and `shape` (None: any length), as it is."""
    return check_array(f"{where}.{name}", getattr(sample, name), shape, dtype=dtype, exact_dtype=True,
                       require_ndarray=True, finite=False, error=SpecError)


def _encode(samples: Sequence[AgentSample], config: FeatureConfig, first_row: int) -> dict[str, np.ndarray]:
    """The rows that `samples` (agent-sample rows first_row, ...) add to each cached array; offsets are
    relative to this chunk's first ragged row (the writer shifts them)."""
    V, R, S = config.max_vectors, config.raster_channels, config.raster_size_px
    rows: dict[str, list[np.ndarray]] = {spec.name: [] for spec in LAYOUT}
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
        rows["other"].append(np.array([NO_OTHER if sample.other is None else sample.other], np.int64))
        rows["pair_features"].append(
            _checked(sample, where, "pair_features", "float32", (NUM_PAIR_FEATURES,))[None]
            if config.relation_pair_features else np.zeros((1, 0), np.float32))
        if config.relation_other_future and sample.other_future_m is not None:
            rows["other_future_m"].append(_checked(sample, where, "other_future_m", "float32",
                                                   (NUM_FUTURE_STEPS, 2))[None])
            rows["other_future_valid"].append(_checked(sample, where, "other_future_valid", "bool",
                                                       (NUM_FUTURE_STEPS,))[None])
        else:  # no target (off, or a sample without an other agent): the rows its spec gives, zeros and False
            rows["other_future_m"].append(np.zeros((1, *_other_future_shape(config)), np.float32))
            rows["other_future_valid"].append(np.zeros((1, *_other_valid_shape(config)), bool))
        rows["scenario_id_offsets"].append(np.array([len(identifier)], np.int64))
        rows["scenario_id_utf8"].append(identifier)
    out = {}
    for spec in LAYOUT:
        shape = (0, *spec.row_shape(config))
        out[spec.name] = (np.concatenate(rows[spec.name]).astype(spec.dtype, copy=False) if rows[spec.name]
                          else np.zeros(shape, spec.dtype))
        if spec.rows == Rows.OFFSETS:
            out[spec.name] = np.cumsum(out[spec.name])  # ends of each sample's ragged rows, chunk-relative
    return out


class _ArrayFile:
    """One array being written: raw C-order rows appended to a file, hashed as they go."""

    def __init__(self, path: Path, spec: ArraySpec, config: FeatureConfig) -> None:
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
    rows = next(r for r, name in RAGGED.items() if name == offsets_name)
    return next(spec.name for spec in LAYOUT if spec.rows == rows)


def write_cache(directory: Path, key: CacheKey, chunks: Iterator[tuple[list[Any], int]], *,
                progress: bool = True, total_scenes: int | None = None) -> dict[str, Any]:
    """Write the items of `chunks` ((items, scene count) pairs) as a cache of `key` into `directory`
    (a new, empty directory: the caller renames it into place); returns the manifest written."""
    started = time.perf_counter()
    config = key.feature_config
    files = {spec.name: _ArrayFile(directory / f"{spec.name}.bin", spec, config) for spec in LAYOUT}
    ends = {name: 0 for name in RAGGED.values()}  # ragged rows written so far, per offsets array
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
