"""Waymo Open Motion Dataset files, read without TensorFlow or protobuf.

`iter_womd(path)` streams the scenes of one TFRecord file (plain or GZIP), of every file in a
directory, or of every file a glob pattern matches, turning each record into a `Scenario`.

Each record is classified on its own (`tf_example.looks_like_example`): a record laid out as a
tf.Example (first field 1, length-delimited, holding a map entry with a UTF-8 string key) goes to
`tf_example.decode_example`; anything else is decoded as a `Scenario` proto. A damaged or foreign
record raises `FormatError("<file>: record <k>: ...")`.

Modules: `crc32c` (checksums), `tfrecord` (framing), `wire` (protobuf wire format),
`scenario_proto` and `tf_example` (the two layouts), `scene_assembly` (rules they share).
"""

from __future__ import annotations

import glob
from collections.abc import Iterator
from pathlib import Path

from m2i_sim.errors import FormatError, ScenarioError
from m2i_sim.scenario.types import Scenario
from m2i_sim.scenario.womd.scenario_proto import decode_scenario
from m2i_sim.scenario.womd.tf_example import decode_example, looks_like_example
from m2i_sim.scenario.womd.tfrecord import iter_tfrecord, write_tfrecord
from m2i_sim.scenario.womd.wire import DecodeError

__all__ = ["decode_record", "iter_womd", "iter_tfrecord", "womd_files", "write_tfrecord"]

_GLOB_CHARS = frozenset("*?[")


def womd_files(path: Path) -> list[Path]:
    """The files `path` names: itself, the non-hidden regular files of a directory (sorted), or
    the files a glob pattern matches (sorted). Nothing found is a `FormatError`."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
    elif path.exists():
        files = [path]
    elif _GLOB_CHARS & set(str(path)):
        files = sorted(Path(p) for p in glob.glob(str(path)) if Path(p).is_file())
    else:
        raise FormatError(f"{path}: no such file or directory")
    if not files:
        raise FormatError(f"{path}: no WOMD files found there (an empty directory, or a glob that matches no file)")
    return files


def decode_record(payload: bytes, source: str) -> Scenario:
    """One record's `Scenario`, from a Scenario proto or a tf.Example (detected, see module doc).

    Raises `DecodeError` (malformed bytes) or `ScenarioError` (decoded values that do not make a
    valid scene); `iter_womd` turns both into `FormatError`.
    """
    if looks_like_example(payload):
        return decode_example(payload, source)
    return decode_scenario(payload, source)


def iter_womd(path: Path) -> Iterator[Scenario]:
    """Yield the scenes of a WOMD file, directory or glob (see `womd_files`), record by record."""
    for file in womd_files(Path(path)):
        source = f"womd/{file.name}"
        for index, payload in enumerate(iter_tfrecord(file)):
            try:
                scene = decode_record(payload, source)
            except (DecodeError, ScenarioError) as err:
                layout = "tf.Example" if looks_like_example(payload) else "Scenario proto"
                raise FormatError(f"{file}: record {index}: bad {layout}: {err}") from err
            yield scene
