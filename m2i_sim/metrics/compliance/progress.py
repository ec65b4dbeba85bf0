"""Route progress: how far an agent moved along a route polyline."""

from __future__ import annotations

import numpy as np
import shapely

from m2i_sim.metrics.compliance.checks import check_points, check_valid, masked_floats


def progress_m(xy_m: np.ndarray, valid: np.ndarray, route_xy_m: np.ndarray) -> float:
    """Arc length along a route polyline from the first to the last valid position, both projected.

    Args: xy_m (T, 2), valid (T,), route_xy_m (n, 2) with n >= 2. Positions project onto the nearest
    point of the polyline's segments (clamped at its ends). Signed: negative when the agent moved back
    along the route. NaN without any valid step.
    """
    dims: dict[str, int] = {}
    valid = check_valid("valid", valid, ("T",), dims)
    xy = masked_floats("xy_m", xy_m, ("T", 2), dims, valid)
    route = check_points("route_xy_m", route_xy_m)
    steps = np.flatnonzero(valid)
    if len(steps) == 0:
        return float("nan")
    s = shapely.line_locate_point(shapely.linestrings(route), shapely.points(xy[[steps[0], steps[-1]]]))
    return float(s[1] - s[0])
