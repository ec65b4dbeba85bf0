"""Where an agent is along its route: arc length from a position, found near where it was last.

Routes of the synthetic families can pass close to themselves (a roundabout loop), so a nearest
point over the whole route is ambiguous; searching a window around the last arc length is not.
"""

from __future__ import annotations

import numpy as np

from m2i_sim.scenario.synthetic.routes import ROUTE_STEP_M, Route

BACK_WINDOW_M = 6.0
AHEAD_WINDOW_M = 12.0


class RouteProgress:
    """Tracks one agent's arc length along a route.

    `update(x, y)` projects a position onto the route's segments within a window around the last
    arc length and returns (s_m, lateral_m): the arc length and the signed lateral offset (left > 0).
    """

    def __init__(self, route: Route, s0_m: float) -> None:
        self.route = route
        self.s_m = float(s0_m)

    def project(self, x_m: float, y_m: float) -> tuple[float, float]:
        xy = self.route.xy_m
        lo = max(int((self.s_m - BACK_WINDOW_M) / ROUTE_STEP_M), 0)
        hi = min(int((self.s_m + AHEAD_WINDOW_M) / ROUTE_STEP_M) + 2, len(xy))
        if hi - lo < 2:
            lo = max(hi - 2, 0)
        a, b = xy[lo:hi - 1], xy[lo + 1:hi]  # (K, 2) segments
        seg = b - a
        seg_len2 = np.maximum((seg**2).sum(axis=1), 1e-12)
        p = np.array([x_m, y_m])
        u = np.clip(((p - a) * seg).sum(axis=1) / seg_len2, 0.0, 1.0)
        foot = a + u[:, None] * seg
        d2 = ((p - foot) ** 2).sum(axis=1)
        k = int(np.argmin(d2))
        s = (lo + k + u[k]) * ROUTE_STEP_M
        cross = seg[k, 0] * (p[1] - a[k, 1]) - seg[k, 1] * (p[0] - a[k, 0])
        return float(s), float(np.sign(cross) * np.sqrt(d2[k]))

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

    def lane_at(self, s_m: float) -> tuple[str, str, int]:
        k = min(int(np.searchsorted(self.ends_m, s_m, side="right")), len(self.lanes) - 1)
        return self.lanes[k]
