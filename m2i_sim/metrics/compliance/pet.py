"""Post-encroachment time (PET) of two agents in their conflict area, and who passed first.

Times are sampled steps, so PET is a multiple of `dt_s`, and pet_s <= 0 exactly when both agents
were inside the conflict area at one common step.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import shapely

from m2i_sim.errors import ScenarioError
from m2i_sim.json_values import dataclass_json
from m2i_sim.metrics.compliance.checks import check_dt, check_points, check_size, check_valid, masked_floats
from m2i_sim.metrics.compliance.overlap import footprints
from m2i_sim.scenario.geometry import Boxes

# Intersection areas at or below this are numerical slivers, not occupancy.
_SLIVER_AREA_M2 = 1e-9


@dataclasses.dataclass(frozen=True)
class PetResult:
    """Post-encroachment time of a pair of agents (a, b) in their conflict area.

    first: who entered the conflict area first, 0 = a, 1 = b, -1 = nobody (no conflict area, or
        neither agent reached it).
    pet_s: entry of the second agent minus the last exit of the first; <= 0 when both were inside at
        one common step (an encroachment, typically a collision); inf when the second agent never
        reached the area within its valid steps; nan when `first` is -1.
    entry_a_s, exit_a_s, entry_b_s, exit_b_s: time of each agent's first and last step inside the
        area (nan for an agent that never was).
    conflict_area_m2: area of the conflict region (0 when none).
    """

    first: int
    pet_s: float
    entry_a_s: float
    exit_a_s: float
    entry_b_s: float
    exit_b_s: float
    conflict_area_m2: float

    @property
    def encroachment(self) -> bool:
        """Both agents were inside the conflict area at a common step."""
        return bool(self.pet_s <= 0)

    def as_dict(self) -> dict[str, object]:
        """JSON-ready fields (inf / nan -> None)."""
        return dataclass_json(self)


def _swept_area(footprints_valid: np.ndarray, path_xy_m: np.ndarray | None, width_m: float,
                name: str) -> shapely.Geometry:
    """Union of an agent's footprints, and of its path's corridor (its width, flat ends) when given."""
    parts = list(footprints_valid)
    if path_xy_m is not None:
        path = check_points(name, path_xy_m)
        parts.append(shapely.buffer(shapely.linestrings(path), width_m / 2, cap_style="flat"))
    return shapely.union_all(np.array(parts, dtype=object)) if parts else shapely.Polygon()


def post_encroachment(a: Boxes, valid_a: np.ndarray, b: Boxes, valid_b: np.ndarray, dt_s: float, *,
                      path_a_xy_m: np.ndarray | None = None, path_b_xy_m: np.ndarray | None = None,
                      min_conflict_area_m2: float = 0.01) -> PetResult:
    """Post-encroachment time (PET) of agents a and b over T steps.

    Each agent's `Boxes`: center_m (T, 2) metres, heading_rad (T,), length_m and width_m one positive
    number of metres each; valid_a, valid_b (T,) bool (entries at invalid steps are never read). A bad
    argument is named as xy_a_m, heading_a_rad, length_a_m, width_a_m, valid_a (and _b likewise).

    The conflict area is the intersection of the two swept areas, each the union of the agent's
    footprints over its valid steps; with `path_*_xy_m` (n, 2), the corridor of that intended path
    (the agent's width, flat ends) is added to its swept area, so that an agent which stops short of
    the crossing still has one. An intersection smaller than `min_conflict_area_m2` is no conflict.
    An agent is inside the area at a valid step where its footprint overlaps it with positive area.

    Who is `first`: the agent whose first inside step is earlier; on a tie, the one whose last
    inside step is earlier; on a full tie, a. PET = (first inside step of the second) - (last inside
    step of the first), times dt_s. Edge cases:
    - no conflict area, or neither agent inside it (only possible with paths): first = -1, pet nan;
    - only one agent inside (only possible with paths: the other never got there within its valid
      steps, e.g. it yielded by stopping): first = that agent, pet inf;
    - an agent still inside at its last valid step counts as leaving at that step.
    Without paths both agents always reach a non-empty conflict area (each swept area covers it).
    With sampled steps the continuous-time PET lies in (pet_s - 2 dt_s, pet_s].
    """
    dt_s = check_dt("dt_s", dt_s)
    if not (math.isfinite(min_conflict_area_m2) and min_conflict_area_m2 >= 0):
        raise ScenarioError(f"min_conflict_area_m2: expected >= 0, got {min_conflict_area_m2}")
    agents = []
    for tag, boxes, valid, path in (("a", a, valid_a, path_a_xy_m), ("b", b, valid_b, path_b_xy_m)):
        dims: dict[str, int] = {}
        mask = check_valid(f"valid_{tag}", valid, ("T",), dims)
        xy = masked_floats(f"xy_{tag}_m", boxes.center_m, ("T", 2), dims, mask)
        heading = masked_floats(f"heading_{tag}_rad", boxes.heading_rad, ("T",), dims, mask)
        size = (check_size(f"length_{tag}_m", boxes.length_m), check_size(f"width_{tag}_m", boxes.width_m))
        steps = np.flatnonzero(mask)  # (V,)
        fps = footprints(xy[steps, 0], xy[steps, 1], heading[steps], size[0], size[1])  # (V,)
        agents.append((steps, fps, _swept_area(fps, path, size[1], f"path_{tag}_xy_m")))

    conflict = shapely.intersection(agents[0][2], agents[1][2])
    area = float(shapely.area(conflict))
    nan = float("nan")
    if area < min_conflict_area_m2 or area == 0:
        return PetResult(-1, nan, nan, nan, nan, nan, 0.0)
    shapely.prepare(conflict)
    spans = []  # (first, last) inside step of each agent, or None
    for steps, fps, _ in agents:
        touching = shapely.intersects(conflict, fps)
        inside = touching.copy()
        inside[touching] = shapely.area(shapely.intersection(fps[touching], conflict)) > _SLIVER_AREA_M2
        inside_steps = steps[inside]
        spans.append((int(inside_steps[0]), int(inside_steps[-1])) if len(inside_steps) else None)

    def times(span: tuple[int, int] | None) -> tuple[float, float]:
        return (span[0] * dt_s, span[1] * dt_s) if span else (nan, nan)

    entry_a, exit_a = times(spans[0])
    entry_b, exit_b = times(spans[1])
    if spans[0] is None and spans[1] is None:
        first, pet = -1, nan
    elif spans[0] is None or spans[1] is None:
        first, pet = (1 if spans[0] is None else 0), float("inf")
    else:
        first = 0 if spans[0] <= spans[1] else 1  # by entry step, then exit step; full tie: a
        second = 1 - first
        pet = (spans[second][0] - spans[first][1]) * dt_s
    return PetResult(first, pet, entry_a, exit_a, entry_b, exit_b, area)
