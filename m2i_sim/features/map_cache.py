"""The per-map cache: agent-independent work on a `RoadMap`, done once per map and reused.

Every sample of a scene and every replan of a closed loop on that map needs the same map-frame
arrays (lane centres resampled into goal-candidate points, road polylines cut into short vectors);
only their transform into the agent frame changes. They are kept here, per map object:

- keyed on the map OBJECT (`RoadMap` compares by identity, `eq=False`): two maps never share an entry,
  even with equal contents, and nothing is keyed on `id()`, which Python reuses after a map is freed;
- held in a `weakref.WeakKeyDictionary`: an entry lives exactly as long as its map, so a closed loop over
  many scenes does not grow the cache, and a new map never sees an old map's arrays;
- entries are read-only arrays (`freeze`): no caller can change what the next caller gets.
Maps are immutable after construction (frozen dataclasses whose arrays nobody writes), which is what makes
caching derived arrays sound. This is the only cache the feature builder keeps.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable
from typing import TypeVar

import numpy as np

from m2i_sim.scenario.types import RoadMap

T = TypeVar("T")

_PER_MAP: weakref.WeakKeyDictionary[RoadMap, dict[Hashable, object]] = weakref.WeakKeyDictionary()


def cached(road: RoadMap, key: Hashable, compute: Callable[[], T]) -> T:
    """`compute()` the first time (road, key) is asked for, the stored result afterwards."""
    per_map = _PER_MAP.get(road)
    if per_map is None:
        per_map = _PER_MAP[road] = {}
    if key not in per_map:
        per_map[key] = compute()
    return per_map[key]  # type: ignore[return-value]


def cached_keys(road: RoadMap) -> list[Hashable]:
    """What is stored for `road` (for tests and debugging)."""
    return list(_PER_MAP.get(road, {}))


def num_cached_maps() -> int:
    """How many live maps have entries (for tests and debugging)."""
    return len(_PER_MAP)


def freeze(array: np.ndarray) -> np.ndarray:
    """Mark a cached array read-only and return it."""
    array.flags.writeable = False
    return array
