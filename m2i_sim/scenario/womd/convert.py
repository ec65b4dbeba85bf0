"""WOMD files -> the project's dataset format (shards + manifest), with relation labels.

`convert_womd(inputs, out_dir)` streams every record of the inputs (TFRecord files, plain or
GZIP, of Scenario protos or tf.Examples; directories; glob patterns: see `womd_files`), in the
order given, and writes the kept scenes with `DatasetWriter`:

- each record is decoded by the project's readers (`decode_record`); its interacting pair is the
  readers' `Scenario.interacting`: the two `objects_of_interest` agents when the record lists
  exactly two, otherwise the readers' fallback (the first two `tracks_to_predict`, else the sdc
  and the agent nearest to it now; see `scene_assembly.interacting_pair`);
- its relation is labelled by `relation_labels.label_pair` on that pair over the future steps
  (> current_index), whichever rule picked the pair; `Scenario.relation` is never None here;
- a scene is *interactive* when its record's objects_of_interest holds exactly two distinct
  agents and those are its interacting pair; `interactive_only` keeps only those (a record
  whose objects_of_interest does not list two agents is then skipped without being decoded:
  its CRCs are checked, its content is not);
- a scene whose scenario id was already kept in this conversion is skipped as a duplicate
  (unless `keep_duplicates`); scenes without an id are never duplicates.

Skip reasons (manifest config "skipped"): `not_interactive`, `duplicate_scenario_id`. A damaged
record is not skipped: the conversion stops with `FormatError("<file>: record <k>: ...")` and
leaves no output (the dataset is staged next to `out_dir` and moved there only when complete).
There is no resume: the shard plan depends on how many scenes are kept, known only at the end;
split a large conversion into several output directories instead.

The manifest's config records where the scenes came from: every input file (path, size, sha256,
records, kept, skipped per reason, layouts), the totals, the options and the rules above. All
scenes lie in one split (`split`, default "test", what `m2i-sim evaluate` reads; "train" to train
on them), the other default split names listed empty (`dataset.single_split`).

With `workers > 1`, records are decoded and labelled in that many processes (spawn), in order;
the output is byte-identical to `workers=1`.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import dataclasses
import functools
import hashlib
import multiprocessing
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from m2i_sim.errors import FormatError, ScenarioError, SpecError
from m2i_sim.scenario.dataset import DEFAULT_WRITE_SPLIT, DatasetWriter, Manifest
from m2i_sim.scenario.relation_labels import label_pair
from m2i_sim.scenario.types import Scenario
from m2i_sim.scenario.womd import decode_record, wire, womd_files
from m2i_sim.scenario.womd.tf_example import looks_like_example
from m2i_sim.scenario.womd.tfrecord import GZIP_MAGIC, iter_tfrecord
from m2i_sim.scenario.womd.wire import DecodeError

__all__ = ["CONVERTER_VERSION", "DEFAULT_SHARD_SIZE", "SKIP_DUPLICATE", "SKIP_NOT_INTERACTIVE", "ConvertedRecord",
           "InputSummary", "convert_record", "convert_womd", "objects_of_interest_ids"]

CONVERTER_VERSION = "m2i_sim.womd_convert/1"
DEFAULT_SHARD_SIZE = 64  # WOMD scenes are ~0.5-2 MB in memory; the writer holds one shard of them
SKIP_NOT_INTERACTIVE = "not_interactive"
SKIP_DUPLICATE = "duplicate_scenario_id"
SKIP_REASONS = (SKIP_NOT_INTERACTIVE, SKIP_DUPLICATE)
LAYOUT_SCENARIO, LAYOUT_EXAMPLE = "scenario_proto", "tf_example"
_SCENARIO_INTEREST_FIELD = 4  # Scenario.objects_of_interest: repeated int32 track ids
_HASH_CHUNK_BYTES = 1 << 20
_INTERACTING_RULE = ("objects_of_interest when it holds exactly two agents, else the first two "
                     "tracks_to_predict, else the sdc and its nearest agent (scene_assembly.interacting_pair)")
_RELATION_RULE = "relation_labels.label_pair on the interacting pair over the steps after current_index"


# ---------------------------------------------------------------------------------------------
# One record
# ---------------------------------------------------------------------------------------------


def _unique(values: Sequence[int]) -> tuple[int, ...]:
    return tuple(dict.fromkeys(int(v) for v in values))


def _scenario_interest(payload: bytes) -> tuple[int, ...]:
    ids: list[int] = []
    for field, wire_type, a, b in wire.scan(payload, 0, len(payload)):
        if field != _SCENARIO_INTEREST_FIELD:
            continue
        if wire_type == wire.VARINT:
            ids.append(wire.as_int32(a))
        elif wire_type == wire.LEN:
            ids.extend(wire.as_int32(int(v)) for v in wire.packed_varints(payload, a, b).tolist())
        else:
            raise DecodeError(f"Scenario field {_SCENARIO_INTEREST_FIELD} (objects_of_interest): "
                              f"unexpected wire type {wire_type}")
    return _unique(ids)


def _numbers(buf: bytes, start: int, stop: int) -> np.ndarray:
    """(n,) float64 values of a serialized tf.Example `Feature` holding a float_list or int64_list."""
    parts: list[np.ndarray] = []
    for kind, wire_type, a, b in wire.scan(buf, start, stop):
        if kind not in (2, 3) or wire_type != wire.LEN:
            continue
        parts = []  # a oneof: the last wins
        for field, value_wire, va, vb in wire.scan(buf, a, b):
            if field != 1:
                continue
            if value_wire == wire.LEN:
                packed = wire.packed_fixed(buf, va, vb, "<f4") if kind == 2 else wire.packed_varints(buf, va, vb)
                parts.append(packed.astype(np.float64))
            elif kind == 2 and value_wire == wire.I32:
                parts.append(np.array([wire.float_at(buf, va)]))
            elif kind == 3 and value_wire == wire.VARINT:
                parts.append(np.array([wire.as_int64(va)], np.float64))
            else:
                raise DecodeError(f"tf.Example feature list: unexpected wire type {value_wire}")
    return np.concatenate(parts) if parts else np.zeros(0)


def _example_numbers(buf: bytes, keys: frozenset[bytes]) -> dict[bytes, np.ndarray]:
    """The numeric features `keys` of a serialized tf.Example; only their keys' bytes are compared
    for the other entries (much cheaper than `tf_example.decode_features`)."""
    found: dict[bytes, np.ndarray] = {}
    for field, wire_type, a, b in wire.scan(buf, 0, len(buf)):
        if field != 1 or wire_type != wire.LEN:
            continue
        for entry, entry_wire, ea, eb in wire.scan(buf, a, b):
            if entry != 1 or entry_wire != wire.LEN:
                continue
            key_field, key_wire, pos = wire.read_tag(buf, ea, eb)
            if (key_field, key_wire) != (1, wire.LEN):
                continue
            key_start, key_stop = wire.read_span(buf, pos, eb)
            key = bytes(buf[key_start:key_stop])
            if key in keys:
                for inner, inner_wire, ia, ib in wire.scan(buf, key_stop, eb):
                    if inner == 2 and inner_wire == wire.LEN:
                        found[key] = _numbers(buf, ia, ib)
    return found


_EXAMPLE_INTEREST, _EXAMPLE_ID = b"state/objects_of_interest", b"state/id"


def _example_interest(payload: bytes) -> tuple[int, ...]:
    features = _example_numbers(payload, frozenset((_EXAMPLE_INTEREST, _EXAMPLE_ID)))
    flags, slot_ids = features.get(_EXAMPLE_INTEREST), features.get(_EXAMPLE_ID)
    if flags is None or flags.size == 0:
        return ()
    slots = np.flatnonzero(flags > 0)
    if slot_ids is not None and slot_ids.size == flags.size:
        ids = np.round(np.nan_to_num(slot_ids[slots], nan=-1.0)).astype(np.int64)
    else:
        ids = np.full(slots.size, -1, np.int64)
    return _unique(np.where(ids > -1, ids, -(slots + 1)).tolist())  # the reader's id of a slot without one


def objects_of_interest_ids(payload: bytes) -> tuple[int, ...]:
    """The distinct track ids a WOMD record lists as objects of interest, in order of appearance.

    Scenario proto: field 4 (`objects_of_interest`, track ids). tf.Example: `state/id` of the slots
    whose `state/objects_of_interest` flag is > 0 (-(slot + 1) for a slot without an id, as the
    reader names it). Malformed bytes: `DecodeError`.
    """
    return _example_interest(payload) if looks_like_example(payload) else _scenario_interest(payload)


def is_interactive(scene: Scenario, interest_ids: Sequence[int]) -> bool:
    """Whether `interest_ids` names exactly two agents and they are `scene.interacting`."""
    pair_ids = set(scene.tracks.track_id[scene.interacting].tolist())
    return len(set(interest_ids)) == 2 and set(interest_ids) == pair_ids


def with_relation_label(scene: Scenario) -> Scenario:
    """`scene` with `relation` = `label_pair` of its interacting pair (see the module docstring)."""
    first, second = (int(i) for i in scene.interacting)
    relation = label_pair(scene.tracks, first, second, int(scene.current_index))
    return dataclasses.replace(scene, relation=relation)


@dataclasses.dataclass(frozen=True, eq=False)
class ConvertedRecord:
    """One record, decoded and labelled (or only classified).

    Attributes:
      scene:       the `Scenario`, relation labelled; None when the record was not decoded because
                   it cannot be interactive (see `convert_record`).
      layout:      "scenario_proto" or "tf_example".
      interactive: objects_of_interest names exactly the interacting pair (see `is_interactive`).
    """

    scene: Scenario | None
    layout: str
    interactive: bool


def convert_record(payload: bytes, file: str, index: int, *, interactive_only: bool = False) -> ConvertedRecord:
    """Decode record `index` of `file` and label its relation; `FormatError` naming both if damaged.

    With `interactive_only`, a record whose objects_of_interest does not list exactly two agents is
    only classified, not decoded (its CRCs were checked when it was read; its content is not).
    """
    layout = LAYOUT_EXAMPLE if looks_like_example(payload) else LAYOUT_SCENARIO
    try:
        interest = objects_of_interest_ids(payload)
        if interactive_only and len(interest) != 2:
            return ConvertedRecord(None, layout, False)
        scene = decode_record(payload, f"womd/{Path(file).name}")
        labelled = with_relation_label(scene)
    except (DecodeError, ScenarioError) as error:
        shown = "tf.Example" if layout == LAYOUT_EXAMPLE else "Scenario proto"
        raise FormatError(f"{file}: record {index}: bad {shown}: {error}") from error
    return ConvertedRecord(labelled, layout, is_interactive(labelled, interest))


# ---------------------------------------------------------------------------------------------
# Inputs and the record stream
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class InputSummary:
    """What one input file gave.

    Attributes:
      path:        the file, as found from the inputs.
      size_bytes:  its size on disk.
      sha256:      hex digest of its bytes on disk (compressed bytes for a GZIP file).
      compressed:  whether it is GZIP'd.
      records:     TFRecord records read.
      kept:        scenes written.
      skipped:     skipped scenes per reason (`SKIP_REASONS`).
      layouts:     records per layout ("scenario_proto", "tf_example").
      interactive: kept scenes that are interactive (objects_of_interest pair).
    """

    path: str
    size_bytes: int
    sha256: str
    compressed: bool
    records: int
    kept: int
    skipped: Mapping[str, int]
    layouts: Mapping[str, int]
    interactive: int

    def as_json(self) -> dict[str, Any]:
        return {"path": self.path, "name": Path(self.path).name, "size_bytes": self.size_bytes,
                "sha256": self.sha256, "compressed": self.compressed, "records": self.records, "kept": self.kept,
                "skipped": dict(self.skipped), "layouts": dict(self.layouts), "interactive": self.interactive}


def _sha256_and_size(path: Path) -> tuple[str, int, bool]:
    digest = hashlib.sha256()
    size = 0
    try:
        with open(path, "rb") as handle:
            head = handle.read(len(GZIP_MAGIC))
            digest.update(head)
            size += len(head)
            while chunk := handle.read(_HASH_CHUNK_BYTES):
                digest.update(chunk)
                size += len(chunk)
    except OSError as error:
        raise FormatError(f"{path}: cannot read ({error.strerror or error})") from error
    return digest.hexdigest(), size, head == GZIP_MAGIC


def input_files(inputs: Sequence[str | Path]) -> list[Path]:
    """Every file the inputs name (`womd_files` of each, in order), each file once."""
    if isinstance(inputs, str | Path) or not inputs:
        raise SpecError(f"inputs: expected a non-empty list of files, directories or globs, got {inputs!r}")
    files: dict[Path, Path] = {}
    for item in inputs:
        for file in womd_files(Path(item)):
            files.setdefault(file.resolve(), file)
    return list(files.values())


def _records(files: Sequence[Path]) -> Iterator[tuple[int, int, bytes]]:
    """(file number, record index, payload) of every record of `files`, in order."""
    for number, file in enumerate(files):
        for index, payload in enumerate(iter_tfrecord(file)):
            yield number, index, payload


def _converted(files: Sequence[Path], workers: int,
               interactive_only: bool) -> Iterator[tuple[int, ConvertedRecord]]:
    """(file number, `ConvertedRecord`) of every record, in order; decoded in `workers` processes."""
    convert = functools.partial(convert_record, interactive_only=interactive_only)
    if workers == 1:
        for number, index, payload in _records(files):
            yield number, convert(payload, str(files[number]), index)
        return
    context = multiprocessing.get_context("spawn")
    pool = concurrent.futures.ProcessPoolExecutor(workers, mp_context=context)
    pending: collections.deque[tuple[int, concurrent.futures.Future[ConvertedRecord]]] = collections.deque()
    try:
        for number, index, payload in _records(files):
            pending.append((number, pool.submit(convert, payload, str(files[number]), index)))
            if len(pending) >= 2 * workers:
                number, future = pending.popleft()
                yield number, future.result()
        while pending:
            number, future = pending.popleft()
            yield number, future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


# ---------------------------------------------------------------------------------------------
# The conversion
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Tally:
    """Counts of one input file while it is being read (local to one conversion)."""

    records: int = 0
    kept: int = 0
    interactive: int = 0
    skipped: collections.Counter[str] = dataclasses.field(default_factory=collections.Counter)
    layouts: collections.Counter[str] = dataclasses.field(default_factory=collections.Counter)


def _skip_reason(record: ConvertedRecord, seen_ids: set[str], interactive_only: bool,
                 keep_duplicates: bool) -> str | None:
    if record.scene is None or (interactive_only and not record.interactive):
        return SKIP_NOT_INTERACTIVE
    scenario_id = record.scene.scenario_id
    if not keep_duplicates and scenario_id and scenario_id in seen_ids:
        return SKIP_DUPLICATE
    return None


def _provenance(summaries: Sequence[InputSummary], *, interactive_only: bool, keep_duplicates: bool,
                split: str) -> dict[str, Any]:
    skipped = {reason: sum(s.skipped.get(reason, 0) for s in summaries) for reason in SKIP_REASONS}
    records, kept = sum(s.records for s in summaries), sum(s.kept for s in summaries)
    interactive = sum(s.interactive for s in summaries)
    shown = ", ".join(f"{n} {reason}" for reason, n in skipped.items() if n) or "none"
    return {
        "source": "womd",
        "description": (f"WOMD, {len(summaries)} input file(s), {records} records: {kept} scenes kept "
                        f"({interactive} interactive), skipped: {shown}; split {split}"),
        "converter_version": CONVERTER_VERSION,
        "options": {"interactive_only": interactive_only, "keep_duplicates": keep_duplicates, "split": split},
        "interacting_rule": _INTERACTING_RULE,
        "relation_rule": _RELATION_RULE,
        "num_inputs": len(summaries),
        "num_records": records,
        "num_scenes": kept,
        "num_interactive": interactive,
        "num_skipped": sum(skipped.values()),
        "skipped": skipped,
        "inputs": [s.as_json() for s in summaries],
    }


def convert_womd(inputs: Sequence[str | Path], out_dir: str | Path, *, interactive_only: bool = False,
                 shard_size: int = DEFAULT_SHARD_SIZE, split: str = DEFAULT_WRITE_SPLIT, keep_duplicates: bool = False,
                 workers: int = 1, progress: bool = True) -> Manifest:
    """Convert WOMD files into a new dataset directory (see the module docstring for the rules).

    Args:
      inputs: TFRecord files (plain or GZIP; Scenario protos or tf.Examples), directories, globs.
      out_dir: the dataset directory; must be absent or empty.
      interactive_only: keep only scenes whose objects_of_interest holds exactly two agents.
      shard_size: scenes per shard.
      split: the split holding every scene ("test": what `evaluate` reads; "train" to train on it).
      keep_duplicates: keep scenes whose scenario id was already kept.
      workers: processes decoding records (1: this process).
      progress: a tqdm bar over records, on stderr.
    Returns:
      the complete `Manifest`. A damaged record: `FormatError` naming file and record; no scene
      kept: `SpecError`; either way `out_dir` is left as it was.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SpecError(f"workers: must be an integer >= 1, got {workers!r}")
    out_dir = Path(out_dir)
    files = input_files(inputs)
    tallies = [_Tally() for _ in files]
    seen_ids: set[str] = set()
    with DatasetWriter(out_dir, shard_size=shard_size, split=split) as writer, \
            tqdm(unit="record", desc=f"convert {out_dir.name}", disable=not progress) as bar, \
            contextlib.closing(_converted(files, workers, interactive_only)) as stream:
        hashes = [_sha256_and_size(file) for file in files]
        for number, record in stream:
            tally, scene = tallies[number], record.scene
            tally.records += 1
            tally.layouts[record.layout] += 1
            reason = _skip_reason(record, seen_ids, interactive_only, keep_duplicates)
            if reason is not None or scene is None:
                tally.skipped[reason or SKIP_NOT_INTERACTIVE] += 1
            else:
                writer.add(scene)
                seen_ids.add(scene.scenario_id)
                tally.kept += 1
                tally.interactive += int(record.interactive)
            bar.update(1)
            bar.set_postfix(file=f"{number + 1}/{len(files)}", kept=writer.num_scenes, refresh=False)
        summaries = [
            InputSummary(path=str(file), size_bytes=size, sha256=sha256, compressed=compressed,
                         records=t.records, kept=t.kept, skipped={r: t.skipped[r] for r in SKIP_REASONS},
                         layouts={k: t.layouts[k] for k in (LAYOUT_SCENARIO, LAYOUT_EXAMPLE)},
                         interactive=t.interactive)
            for file, (sha256, size, compressed), t in zip(files, hashes, tallies)]
        config = _provenance(summaries, interactive_only=interactive_only, keep_duplicates=keep_duplicates,
                             split=split)
        if writer.num_scenes == 0:
            raise SpecError(f"{out_dir}: no scenes to write: {config['description']}")
        return writer.finish(config=config, generator_version=CONVERTER_VERSION)
