"""The op's number type: inputs are read as the float32 tensors Waymo's op holds them in."""

from __future__ import annotations

import numpy as np


def f32(values: object) -> np.ndarray:
    """Values as the op's float32 tensors hold them, in float64 for the arithmetic."""
    return np.asarray(values, dtype=np.float32).astype(np.float64)
