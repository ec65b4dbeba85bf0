"""Input checks of the compliance metrics: every public function checks its arguments, and a
`ScenarioError` names the one that is wrong (tracks' arrays, sizes, times, agent indices).

Tracks are checked together (`check_tracks`): `valid` (A, T) fixes A and T, the other arrays must
match it, and their entries at invalid steps may hold anything (NaN included): they come back as 0.
"""

from __future__ import annotations

import math

import numpy as np

from m2i_sim.arrays import Dim, check_array
from m2i_sim.errors import ScenarioError


def check_valid(name: str, value: object, shape: tuple[str, ...], dims: dict[str, int] | None = None) -> np.ndarray:
    """A bool mask of `shape` (named sizes, bound in `dims`)."""
    return check_array(name, value, shape, kinds="b", dims=dims, error=ScenarioError)


def masked_floats(name: str, value: object, shape: tuple[Dim, ...], dims: dict[str, int],
                  mask: np.ndarray | None = None) -> np.ndarray:
    """A float array of `shape`, finite where `mask` (covering its leading axes) is True.

    Returns a copy with the entries outside `mask` set to 0.
    """
    arr = check_array(name, value, shape, dtype=float, dims=dims, finite=True if mask is None else mask,
                      error=ScenarioError)
    if mask is None:
        mask = np.ones(arr.shape, bool)
    full_mask = np.broadcast_to(mask.reshape(mask.shape + (1,) * (arr.ndim - mask.ndim)), arr.shape)
    return np.where(full_mask, arr, 0.0)


def check_points(name: str, value: object, min_points: int = 2) -> np.ndarray:
    """A finite (n, 2) float array of at least `min_points` points (a polyline)."""
    points = masked_floats(name, value, ("n", 2), {})
    if points.shape[0] < min_points:
        raise ScenarioError(f"{name}: expected (n, 2) with n >= {min_points}, got shape {np.shape(value)}")
    return points


def check_size(name: str, value: object) -> float:
    """One positive finite length in metres."""
    try:
        size = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{name}: expected a number of metres, got {value!r}") from exc
    if not (math.isfinite(size) and size > 0):
        raise ScenarioError(f"{name}: expected a positive size, got {value!r}")
    return size


def check_dt(name: str, value: float) -> float:
    """One positive finite number of seconds (not a bool)."""
    if isinstance(value, bool) or not (isinstance(value, (int, float, np.floating, np.integer))
                                       and math.isfinite(value) and value > 0):
        raise ScenarioError(f"{name}: expected a positive number of seconds, got {value!r}")
    return float(value)


CheckedArrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]


def check_tracks(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
                 valid: np.ndarray, velocity_mps: np.ndarray | None = None) -> CheckedArrays:
    """The tracks of one rollout, checked: valid (A, T), xy_m (A, T, 2), heading_rad (A, T), sizes (A,)
    (positive for agents valid at some step), velocity_mps (A, T, 2) when given.

    Returns (xy_m, heading_rad, length_m, width_m, valid, velocity_mps or None), new arrays whose
    entries at invalid steps are 0 (never NaN) and whose sizes of agents never valid are 1.0."""
    dims: dict[str, int] = {}
    valid = check_valid("valid", valid, ("A", "T"), dims)
    xy = masked_floats("xy_m", xy_m, ("A", "T", 2), dims, valid)
    heading = masked_floats("heading_rad", heading_rad, ("A", "T"), dims, valid)
    seen = valid.any(axis=1)  # (A,) agents valid at some step need a size
    sizes = []
    for name, value in (("length_m", length_m), ("width_m", width_m)):
        size = masked_floats(name, value, ("A",), dims, seen)
        if (size[seen] <= 0).any():
            raise ScenarioError(f"{name}: expected positive sizes, got {size[seen].min()}")
        sizes.append(np.where(seen, size, 1.0))
    velocity = None
    if velocity_mps is not None:
        velocity = masked_floats("velocity_mps", velocity_mps, ("A", "T", 2), dims, valid)
    return xy, heading, sizes[0], sizes[1], valid, velocity


def check_index(name: str, value: int, n: int) -> int:
    """An agent index in [0, n) (an int, not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value < n:
        raise ScenarioError(f"{name}: expected an agent index in [0, {n}), got {value!r}")
    return int(value)
