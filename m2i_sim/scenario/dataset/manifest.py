"""The manifest of a dataset directory: its plan, how it was generated, which shards are finished.

`manifest.json` is rewritten after every finished shard; it records each finished shard's sha256,
scene count and label / family counts (reading verifies the shards against them), and a summary
of the whole (`describe` says it in words).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from m2i_sim.atomic_write import write_atomically
from m2i_sim.errors import DatasetError, SpecError
from m2i_sim.scenario.dataset.codec import FORMAT_VERSION
from m2i_sim.scenario.dataset.plan import ShardRecord, SplitRange, check_splits, plan_shards
from m2i_sim.scenario.types import RelationLabel, Scenario

FORMAT_NAME = "m2i_sim.dataset"
MANIFEST_NAME = "manifest.json"
UNKNOWN_LABEL = "unknown"  # label-histogram key of scenes whose relation is None
LABEL_KEYS: tuple[str, ...] = tuple(label.name for label in RelationLabel) + (UNKNOWN_LABEL,)
STATUS_IN_PROGRESS = "in_progress"
STATUS_COMPLETE = "complete"


def sum_counts(counts: Sequence[Mapping[str, int]], keys: Sequence[str] = ()) -> dict[str, int]:
    """The counts added up: `keys` first (0 where absent), then the other keys by name."""
    total: collections.Counter[str] = collections.Counter({key: 0 for key in keys})
    for count in counts:
        total.update(count)
    ordered = list(keys) + sorted(set(total) - set(keys))
    return {key: int(total[key]) for key in ordered}


def _label_key(scene: Scenario) -> str:
    label = scene.relation_label
    return UNKNOWN_LABEL if label is None else label.name


def label_histogram_of(scenes: Sequence[Scenario]) -> dict[str, int]:
    """Scenes per `RelationLabel` name, plus "unknown" for relation None (every key listed)."""
    return sum_counts([collections.Counter(_label_key(s) for s in scenes)], LABEL_KEYS)


def family_counts_of(scenes: Sequence[Scenario]) -> dict[str, int]:
    """Scenes per `Scenario.family`, by name."""
    return sum_counts([collections.Counter(s.family for s in scenes)])


def json_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """`config` as plain JSON values (tuples become lists), so that it compares like the file."""
    if not isinstance(config, Mapping):
        raise SpecError(f"config: expected a mapping, got {type(config).__name__}")
    try:
        return json.loads(json.dumps(dict(config), allow_nan=False))
    except (TypeError, ValueError) as error:
        raise SpecError(f"config: must hold JSON values only ({error})") from error


@dataclasses.dataclass(frozen=True)
class Manifest:
    """What a dataset directory holds: the plan, the generation settings and (once done) a summary.

    Attributes:
      status:            "in_progress" while generating, "complete" when every shard is written.
      episodes, seed:    the dataset covers episode seeds [seed, seed + episodes).
      shard_size:        episodes per shard (shards are also cut at split boundaries).
      generator_version: version string of the scene generator.
      config:            the generator's config, as JSON values.
      splits:            (name, fraction) pairs, in seed order.
      split_ranges:      the seed range of each split.
      shards:            every planned shard, in seed order.
      format_version:    `FORMAT_VERSION` of the directory layout.

    The JSON file also holds a "summary" (counts per split, label and family), derived from the
    finished shards' records on writing and ignored on reading (the properties recompute it).
    The file is rewritten after every finished shard, so an interruption loses at most the
    shards in flight.
    """

    status: str
    episodes: int
    seed: int
    shard_size: int
    generator_version: str
    config: Mapping[str, Any]
    splits: tuple[tuple[str, float], ...]
    split_ranges: tuple[SplitRange, ...]
    shards: tuple[ShardRecord, ...]
    format_version: int = FORMAT_VERSION

    @property
    def complete(self) -> bool:
        return self.status == STATUS_COMPLETE

    @property
    def num_scenes(self) -> int:
        """Scenes in finished shards."""
        return sum(s.num_scenes for s in self.shards if s.done)

    @property
    def label_histogram(self) -> dict[str, int]:
        """Finished scenes per `RelationLabel` name, plus "unknown" for relation None."""
        return sum_counts([s.label_histogram for s in self.shards if s.done], LABEL_KEYS)

    @property
    def family_counts(self) -> dict[str, int]:
        """Finished scenes per `Scenario.family`, by name."""
        return sum_counts([s.family_counts for s in self.shards if s.done])

    def split_counts(self) -> dict[str, int]:
        """Finished scenes per split."""
        return {r.name: sum(s.num_scenes for s in self.shards if s.done and s.split == r.name)
                for r in self.split_ranges}

    def with_shard(self, record: ShardRecord) -> Manifest:
        shards = tuple(record if s.index == record.index else s for s in self.shards)
        return dataclasses.replace(self, shards=shards)

    def to_json(self) -> str:
        document = {
            "format": FORMAT_NAME,
            "format_version": self.format_version,
            "status": self.status,
            "generator_version": self.generator_version,
            "seed": self.seed,
            "episodes": self.episodes,
            "shard_size": self.shard_size,
            "splits": [[name, fraction] for name, fraction in self.splits],
            "config": self.config,
            "summary": {
                "num_scenes": self.num_scenes,
                "split_counts": self.split_counts(),
                "label_histogram": self.label_histogram,
                "family_counts": self.family_counts,
            },
            "split_ranges": [{"name": r.name, "first_seed": r.first_seed, "end_seed": r.end_seed,
                              "num_scenes": r.num_scenes} for r in self.split_ranges],
            "shards": [{"file": s.file, "split": s.split, "first_seed": s.first_seed, "end_seed": s.end_seed,
                        "num_scenes": s.num_scenes, "sha256": s.sha256,
                        "label_histogram": dict(s.label_histogram), "family_counts": dict(s.family_counts)}
                       for s in self.shards],
        }
        return json.dumps(document, indent=2) + "\n"

    @staticmethod
    def from_json(text: str, name: str) -> Manifest:
        """Parse and check a manifest; `name` (the file) appears in every error."""
        try:
            document = json.loads(text)
        except json.JSONDecodeError as error:
            raise DatasetError(f"{name}: malformed JSON ({error})") from error
        fields = _Fields(document, name)
        if fields.get("format", str) != FORMAT_NAME:
            raise DatasetError(f"{name}: format: not an m2i_sim dataset manifest (expected {FORMAT_NAME!r})")
        version = fields.get("format_version", int)
        if version != FORMAT_VERSION:
            raise DatasetError(f"{name}: format_version: this manifest is version {version}, "
                               f"this build reads version {FORMAT_VERSION}")
        status = fields.get("status", str)
        if status not in (STATUS_IN_PROGRESS, STATUS_COMPLETE):
            raise DatasetError(f"{name}: status: expected {STATUS_IN_PROGRESS!r} or {STATUS_COMPLETE!r}, got {status!r}")
        raw_splits = fields.get("splits", list)
        try:
            splits = check_splits(raw_splits)
            episodes, seed, shard_size = fields.get("episodes", int), fields.get("seed", int), fields.get("shard_size", int)
            split_ranges, plan = plan_shards(episodes, seed, shard_size, splits)
        except SpecError as error:
            raise DatasetError(f"{name}: {error}") from error
        raw_shards = fields.get("shards", list)
        if len(raw_shards) != len(plan):
            raise DatasetError(f"{name}: shards: {len(raw_shards)} entries, the plan has {len(plan)}")
        shards = [_parse_shard(raw, planned, f"{name}: shards[{k}]") for k, (raw, planned) in
                  enumerate(zip(raw_shards, plan))]
        manifest = Manifest(
            status=status, episodes=episodes, seed=seed, shard_size=shard_size,
            generator_version=fields.get("generator_version", str), config=fields.get("config", dict),
            splits=splits, split_ranges=split_ranges, shards=tuple(shards), format_version=version,
        )
        if status == STATUS_COMPLETE and not all(s.done for s in shards):
            missing = next(s.file for s in shards if not s.done)
            raise DatasetError(f"{name}: status is complete but {missing} has no sha256")
        return manifest


class _Fields:
    """Typed access to a JSON object's fields; errors name the file and the field."""

    def __init__(self, document: Any, name: str) -> None:
        if not isinstance(document, dict):
            raise DatasetError(f"{name}: expected a JSON object, got {type(document).__name__}")
        self.document, self.name = document, name

    def get(self, key: str, kind: type, *, optional: bool = False) -> Any:
        if key not in self.document:
            if optional:
                return None
            raise DatasetError(f"{self.name}: {key}: missing")
        value = self.document[key]
        if value is None and optional:
            return None
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise DatasetError(f"{self.name}: {key}: expected {kind.__name__}, got {type(value).__name__}")
        return value


def _parse_counts(value: Any, where: str) -> dict[str, int]:
    if not isinstance(value, dict) or not all(isinstance(k, str) and isinstance(v, int) and v >= 0
                                              for k, v in value.items()):
        raise DatasetError(f"{where}: expected an object of non-negative counts")
    return dict(value)


def _parse_shard(raw: Any, planned: ShardRecord, where: str) -> ShardRecord:
    fields = _Fields(raw, where)
    found = (fields.get("file", str), fields.get("split", str), fields.get("first_seed", int),
             fields.get("end_seed", int), fields.get("num_scenes", int))
    expected = (planned.file, planned.split, planned.first_seed, planned.end_seed, planned.num_scenes)
    if found != expected:
        raise DatasetError(f"{where}: (file, split, first_seed, end_seed, num_scenes) is {found}, "
                           f"the plan says {expected}")
    sha256 = fields.get("sha256", str, optional=True)
    if sha256 is None:
        return planned
    if not re.fullmatch(r"[0-9a-f]{64}", sha256):
        raise DatasetError(f"{where}.sha256: expected 64 hex digits, got {sha256!r}")
    labels = _parse_counts(fields.get("label_histogram", dict), f"{where}.label_histogram")
    families = _parse_counts(fields.get("family_counts", dict), f"{where}.family_counts")
    for what, counts in (("label_histogram", labels), ("family_counts", families)):
        if sum(counts.values()) != planned.num_scenes:
            raise DatasetError(f"{where}.{what}: counts sum to {sum(counts.values())}, "
                               f"the shard has {planned.num_scenes} scenes")
    return dataclasses.replace(planned, sha256=sha256, label_histogram=labels, family_counts=families)


def read_manifest(path: str | Path) -> Manifest:
    """The manifest of the dataset directory `path`."""
    manifest_path = Path(path) / MANIFEST_NAME
    if not manifest_path.is_file():
        raise DatasetError(f"{manifest_path}: missing: {path} is not a dataset directory")
    try:
        text = manifest_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise DatasetError(f"{manifest_path}: cannot read ({error})") from error
    return Manifest.from_json(text, str(manifest_path))


def write_manifest(directory: Path, manifest: Manifest) -> None:
    write_atomically(directory / MANIFEST_NAME, lambda handle: handle.write(manifest.to_json().encode("utf-8")))


def describe(manifest: Manifest) -> str:
    """A human-readable summary: counts, label mix, families, splits."""

    def mix(counts: Mapping[str, int]) -> str:
        total = sum(counts.values())
        return ", ".join(f"{key} {n} ({100.0 * n / total:.1f}%)" if total else f"{key} 0"
                         for key, n in counts.items())

    done = sum(s.done for s in manifest.shards)
    lines = [
        f"{manifest.num_scenes} of {manifest.episodes} scenes, seeds [{manifest.seed}, "
        f"{manifest.seed + manifest.episodes}), status {manifest.status}",
        f"generator {manifest.generator_version}, format version {manifest.format_version}, "
        f"{done} of {len(manifest.shards)} shards (shard size {manifest.shard_size})",
        "splits: " + "; ".join(f"{r.name} {r.num_scenes} [{r.first_seed}, {r.end_seed})"
                               for r in manifest.split_ranges),
        "labels: " + mix(manifest.label_histogram),
        "families: " + (mix(manifest.family_counts) or "none yet"),
    ]
    description = manifest.config.get("description")
    if isinstance(description, str) and description:
        lines.append(f"source: {description}")
    return "\n".join(lines)
