"""Plain JSON values from the numbers the project computes: numpy scalars become Python ones, and
inf / nan become None (JSON has neither), inside dicts, lists and tuples too."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np


def json_value(value: Any) -> Any:
    """`value` with numpy bools, ints and floats as Python ones, non-finite floats as None, dicts
    (keys kept) and lists / tuples (as lists) converted entry by entry; anything else as it is."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_value(v) for v in value]
    return value


def dataclass_json(obj: object) -> dict[str, object]:
    """The fields of a dataclass instance of plain numbers as a JSON-ready dict (inf / nan -> None)."""
    return {f.name: json_value(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
