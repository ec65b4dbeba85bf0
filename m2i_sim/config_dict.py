"""Configs from plain dicts (what checkpoints and manifests store), with errors naming the field."""

from __future__ import annotations

import dataclasses
from collections.abc import Collection
from typing import Any

from m2i_sim.errors import SpecError


def dataclass_kwargs(cls: type, data: Any, required: Collection[str]) -> dict[str, Any]:
    """`data` as constructor kwargs of dataclass `cls`.

    An unknown field, or a missing one among `required`, is a `SpecError` naming it.
    """
    if not isinstance(data, dict):
        raise SpecError(f"{cls.__name__}: expected a dict, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise SpecError(f"{cls.__name__}.{unknown[0]}: unknown field")
    missing = [n for n in names if n in required and n not in data]
    if missing:
        raise SpecError(f"{cls.__name__}.{missing[0]}: missing field")
    return dict(data)


def fields_without_default(cls: type) -> list[str]:
    """The fields of dataclass `cls` that a dict must provide for the constructor to work."""
    return [f.name for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
