"""Opening a feature cache: `open_cache` checks it and returns its items as `CachedSamples`.

A cache that does not match the request is an error, never rebuilt behind the caller's back: another
dataset (sha256 of its manifest.json), split, kind, feature config, `relation_both_orders`, or
feature code (sha256 of the `m2i_sim.features` sources, so that a cache cannot outlive the code that
built it) is a `DatasetError` naming cache.json and the field; a missing, truncated or modified array
file is a `DatasetError` naming the file (sizes and offsets are always checked on open, the sha256 of
every file too unless `verify=False`). Delete the directory to rebuild it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import operator
from collections.abc import Sequence
from pathlib import Path
from typing import Any, overload

import numpy as np

from m2i_sim.errors import DatasetError
from m2i_sim.features.builder import AgentSample
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.frame import AgentFrame
from m2i_sim.features.pair import PairSample
from m2i_sim.training.feature_cache_layout import (
    FORMAT_NAME,
    FORMAT_VERSION,
    LAYOUT,
    MANIFEST_NAME,
    NO_OTHER,
    RAGGED,
    ArraySpec,
    CacheKey,
    Rows,
    file_sha256,
)


@dataclasses.dataclass(frozen=True, eq=False)
class CachedSamples(Sequence[Any]):
    """The items of one cache, read from its memory-mapped arrays (their layout: `feature_cache_layout`).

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
            other=None if other == NO_OTHER else other,
            pair_features=np.array(a["pair_features"][row]) if config.relation_pair_features else None,
            other_future_m=np.array(a["other_future_m"][row]) if config.relation_other_future else None,
            other_future_valid=np.array(a["other_future_valid"][row]) if config.relation_other_future else None)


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


def _map_array(directory: Path, path: Path, spec: ArraySpec, entry: Any, rows: int, config: FeatureConfig,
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
    if verify and file_sha256(file) != entry.get("sha256"):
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
    unknown = sorted(set(entries) - {spec.name for spec in LAYOUT})
    if unknown:
        raise DatasetError(f"{path}: arrays.{unknown[0]}: not an array of format version {FORMAT_VERSION}")
    samples = items * key.samples_per_item
    arrays: dict[str, np.ndarray] = {}
    for spec in LAYOUT:  # offsets first: they give the ragged arrays' lengths
        if spec.rows in RAGGED:
            rows = int(arrays[RAGGED[spec.rows]][-1])
        else:
            rows = samples + (spec.rows == Rows.OFFSETS)
        arrays[spec.name] = _map_array(directory, path, spec, entries.get(spec.name), rows,
                                       key.feature_config, verify)
        if spec.rows == Rows.OFFSETS:
            counts = np.diff(arrays[spec.name])
            limit = {"polyline_offsets": key.feature_config.max_polylines,
                     "goal_offsets": key.feature_config.max_goals}.get(spec.name)
            if arrays[spec.name][0] != 0 or (counts < 0).any() or (limit is not None and (counts > limit).any()):
                raise DatasetError(f"{directory / entries[spec.name]['file']}: offsets do not start at 0, "
                                   f"decrease, or exceed the feature config's limit; delete {directory} to rebuild it")
    return CachedSamples(directory, key, arrays, range(items))
