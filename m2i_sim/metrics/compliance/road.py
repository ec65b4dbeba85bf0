"""Off-road against a drivable area: the area as one shapely geometry from lane centre lines, and
which footprints leave it by more than a tolerance."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import shapely

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.compliance.checks import check_points, check_tracks
from m2i_sim.metrics.compliance.overlap import footprints


def drivable_area(lane_centres_m: Sequence[np.ndarray], half_width_m: float | Sequence[float]) -> shapely.Geometry:
    """The drivable area as one shapely geometry: lane centre lines (N_i, 2) buffered by their half widths.

    `half_width_m` is one value for all lanes or one per lane. Line ends are cut flat (a dead end does
    not extend past its last point), bends are rounded. The result is prepared for fast predicates.
    Lanes meeting at an angle leave a thin wedge uncovered on the outside of the joint: keep the
    `off_road` tolerance above it, or pass connected lanes as one polyline.
    """
    if len(lane_centres_m) == 0:
        raise ScenarioError("lane_centres_m: expected at least one lane")
    widths = np.broadcast_to(np.asarray(half_width_m, dtype=float), (len(lane_centres_m),)) \
        if np.ndim(half_width_m) == 0 else np.asarray(half_width_m, dtype=float)
    if widths.shape != (len(lane_centres_m),):
        raise ScenarioError(f"half_width_m: expected one value or {len(lane_centres_m)}, got {widths.shape[0]}")
    if not (np.isfinite(widths).all() and (widths > 0).all()):
        raise ScenarioError(f"half_width_m: expected positive widths, got {widths}")
    lines = []
    for k, centre in enumerate(lane_centres_m):
        lines.append(shapely.linestrings(check_points(f"lane_centres_m[{k}]", centre)))
    area = shapely.union_all(shapely.buffer(np.array(lines, dtype=object), widths, cap_style="flat"))
    shapely.prepare(area)
    return area


def off_road(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
             valid: np.ndarray, area: shapely.Geometry, tolerance_m2: float = 0.5) -> np.ndarray:
    """Whether each footprint leaves the drivable `area` by more than `tolerance_m2` of its area.

    Shapes as `overlaps`; returns (A, T) bool, False at invalid steps. `area` is prepared in place
    (shapely caches an index on it; the geometry itself does not change).
    """
    xy, heading, length, width, valid, _ = check_tracks(xy_m, heading_rad, length_m, width_m, valid)
    if not isinstance(area, shapely.Geometry):
        raise ScenarioError(f"area: expected a shapely geometry, got {type(area).__name__}")
    if not (math.isfinite(tolerance_m2) and tolerance_m2 >= 0):
        raise ScenarioError(f"tolerance_m2: expected >= 0, got {tolerance_m2}")
    shapely.prepare(area)
    a, t = np.nonzero(valid)
    fps = footprints(xy[a, t, 0], xy[a, t, 1], heading[a, t], length[a], width[a])
    out = np.zeros(valid.shape, bool)
    partly_out = ~shapely.covers(area, fps)  # fully covered footprints are on the road
    outside_m2 = shapely.area(shapely.difference(fps[partly_out], area))
    out[a[partly_out], t[partly_out]] = outside_m2 > tolerance_m2
    return out
