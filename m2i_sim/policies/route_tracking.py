"""Where an agent is along its route: arc length from a position, found near where it was last.

Routes of the synthetic families can pass close to themselves (a roundabout loop), so a nearest
point over the whole route is ambiguous; searching a window around the last arc length is not.
"""

from __future__ import annotations

import bisect

import numpy as np

from m2i_sim.scenario.synthetic.routes import ROUTE_STEP_M, Route

BACK_WINDOW_M = 6.0
AHEAD_WINDOW_M = 12.0


class RouteProgress:
    """Tracks one agent's arc length along a route.

    `update(x, y)` projects a position onto the route's segments within a window around the last
    arc length and returns (s_m, lateral_m): the arc length and the signed lateral offset (left > 0).
    The window holds about twenty segments: the projection is scalar arithmetic on the route's
    points as Python floats (every simulated vehicle calls it every step; numpy calls on arrays this
    small cost more than the arithmetic).
    """

    def __init__(self, route: Route, s0_m: float) -> None:
        self.route = route
        self.s_m = float(s0_m)

    def project(self, x_m: float, y_m: float) -> tuple[float, float]:
        line = self.route.polyline
        lo = max(int((self.s_m - BACK_WINDOW_M) / ROUTE_STEP_M), 0)
        hi = min(int((self.s_m + AHEAD_WINDOW_M) / ROUTE_STEP_M) + 2, len(line.x_m))
        if hi - lo < 2:
            lo = max(hi - 2, 0)
        k, u, distance = line.nearest(x_m, y_m, lo, hi - 1)
        cross = line.seg_x_m[k] * (y_m - line.y_m[k]) - line.seg_y_m[k] * (x_m - line.x_m[k])
        lateral = distance if cross > 0.0 else -distance if cross < 0.0 else cross * distance  # np.sign(cross) * d
        return (k + u) * ROUTE_STEP_M, lateral

    def update(self, x_m: float, y_m: float) -> tuple[float, float]:
        s, lateral = self.project(x_m, y_m)
        self.s_m = s
        return s, lateral


class RouteLanes:
    """Which highway-env lane of a route an arc length lies on (cumulative lane lengths)."""

    def __init__(self, route: Route, network) -> None:
        self.lanes = route.spec.lanes
        lengths = np.array([float(network.get_lane(index).length) for index in self.lanes])
        # The route was resampled from the concatenated lanes: scale the lane ends to its length.
        ends = np.cumsum(lengths)
        self.ends_m = ends * (route.length_m / ends[-1])
        self._ends_m: list[float] = self.ends_m.tolist()

    def lane_at(self, s_m: float) -> tuple[str, str, int]:
        k = min(bisect.bisect_right(self._ends_m, s_m), len(self.lanes) - 1)
        return self.lanes[k]
