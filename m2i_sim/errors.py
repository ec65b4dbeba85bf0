"""The project's error types: one small hierarchy, each naming what is wrong.

Catch `M2ISimError` to handle any failure the toolkit reports on purpose; anything else
escaping the library is a bug.
"""

from __future__ import annotations

from typing import NoReturn


class M2ISimError(Exception):
    """Base class of every error the toolkit raises on purpose."""


def fail(field: str, why: str, *, error: type[M2ISimError]) -> NoReturn:
    """Raise `error` in the project's message form, the field first: "Scenario.dt_s: must be ...".

    Each layer passes its own error class (`ScenarioError` for scenes and predictions, `SpecError` for
    configs), as `m2i_sim.arrays.check_array` takes it.
    """
    raise error(f"{field}: {why}")


class ScenarioError(M2ISimError, ValueError):
    """A scene, track array or road map is malformed; the message names the field."""


class SpecError(M2ISimError, ValueError):
    """A configuration or scenario spec is invalid; the message names the field and why."""


class FormatError(M2ISimError, ValueError):
    """A file on disk is damaged or not what it claims to be; the message names file and record."""


class DatasetError(FormatError):
    """A dataset directory is inconsistent: damaged shard, foreign file, mismatched manifest."""


class CheckpointError(M2ISimError, ValueError):
    """A model checkpoint is damaged, of another format version, or built for another config."""


class ViewerError(M2ISimError):
    """The viewer cannot start here: no display, a port already taken, no rerun binary."""
