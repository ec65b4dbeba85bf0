"""Routes sampled along highway-env lanes, and the conflict tables between every pair of routes.

A `Route` is a lane sequence resampled every `ROUTE_STEP_M` metres of arc length, with
heading, curvature and the speed a comfortable driver can take there. `RouteTables` holds, for
every ordered pair of a family's routes, where one route's samples project onto the other
(for car following) and the conflict zones where two vehicles on them could touch (for gap
acceptance). Both are computed once per family.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import cv2
import numpy as np

from m2i_sim.scenario.geometry import Boxes, FloatPolyline, boxes_overlap
from m2i_sim.scenario.synthetic.layouts import Family, RoadLayout, RouteSpec, layout_for

ROUTE_STEP_M = 1.0
MAX_LATERAL_ACCEL_MPS2 = 2.5  # comfortable cornering; sets the curve speed caps
CAP_DECEL_MPS2 = 2.0  # drivers slow down for curves ahead at most this hard
MAX_ROUTE_SPEED_MPS = 30.0
ZONE_BODY_LENGTH_M, ZONE_BODY_WIDTH_M = 5.6, 2.4  # a box a little larger than any synthetic vehicle
MERGE_POINT_DISTANCE_M = 1.0  # centre lines closer than this: the routes have merged
MIN_SHARED_LENGTH_M = 10.0  # routes within MERGE_POINT_DISTANCE_M for this long share a lane: a merge
MAX_ZONES = 4
MINOR_TURN_MARGIN_RAD = 0.05  # a merging side must bend this much more than the other to be the minor one
PAIR_REACH_MARGIN_M = 5.0  # `tables_for` with drivers: routes whose boxes are farther apart than a body's reach
#                            plus this never meet


class ZoneKind(enum.IntEnum):
    NONE = 0
    CROSSING = 1  # paths cross: one clears the zone before the other enters
    MERGE = 2  # paths join: one passes the merge point first, the other follows it


@dataclasses.dataclass(frozen=True, eq=False)
class Route:
    """A route resampled at `ROUTE_STEP_M`.

    Attributes:
      spec:          the lanes it follows.
      xy_m:          (n, 2) centre-line points; point k is at arc length k * ROUTE_STEP_M.
      heading_rad:   (n,) tangent direction.
      curvature_1pm: (n,) signed curvature.
      speed_cap_mps: (n,) the highest speed at which a driver can still slow down comfortably
                     for every curve ahead.
    """

    spec: RouteSpec
    xy_m: np.ndarray
    heading_rad: np.ndarray
    curvature_1pm: np.ndarray
    speed_cap_mps: np.ndarray

    @property
    def length_m(self) -> float:
        return (len(self.xy_m) - 1) * ROUTE_STEP_M

    @functools.cached_property
    def polyline(self) -> FloatPolyline:
        """The centre line and its segments as Python floats (made on first use; `RouteProgress`)."""
        return FloatPolyline.of(self.xy_m[:, 0], self.xy_m[:, 1])

    def pose_at(self, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position and heading at arc lengths `s_m` (any shape), linearly interpolated."""
        # (the ndarray method: np.clip's Python wrapper costs more than the clip on a dozen samples)
        u = (np.asarray(s_m) / ROUTE_STEP_M).clip(0.0, len(self.xy_m) - 1.000001)
        k = u.astype(np.int64)
        w = u - k
        x, y, rest = self.xy_m[:, 0], self.xy_m[:, 1], 1 - w
        heading = self.heading_rad[k] + w * self._heading_step_rad[k]
        return x[k] * rest + x[k + 1] * w, y[k] * rest + y[k + 1] * w, heading

    @functools.cached_property
    def _heading_step_rad(self) -> np.ndarray:
        """(n - 1,) the heading change from each sample to the next, wrapped to (-pi, pi]."""
        return np.angle(np.exp(1j * np.diff(self.heading_rad)))

    def speed_cap_at(self, s_m: np.ndarray) -> np.ndarray:
        k = np.clip((np.asarray(s_m) / ROUTE_STEP_M).astype(np.int64), 0, len(self.xy_m) - 1)
        return self.speed_cap_mps[k]

    def project(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length of the nearest route point and distance to it, for points (..., 2)."""
        p = np.asarray(xy_m, dtype=np.float64)
        dx, dy = p[..., 0, None] - self.xy_m[:, 0], p[..., 1, None] - self.xy_m[:, 1]  # (..., n)
        d = np.sqrt(dx * dx + dy * dy)  # (np.linalg.norm's arithmetic, without its overhead)
        k = d.argmin(axis=-1)
        return k * ROUTE_STEP_M, np.take_along_axis(d, k[..., None], axis=-1)[..., 0]


def _resample(points: np.ndarray, step_m: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    s_new = np.arange(0.0, s[-1] + 1e-9, step_m)
    return np.stack([np.interp(s_new, s, points[:, 0]), np.interp(s_new, s, points[:, 1])], axis=-1)


def build_route(layout: RoadLayout, spec: RouteSpec) -> Route:
    """Sample a route's lanes densely, resample uniformly and derive heading, curvature, speed caps."""
    dense = []
    for index in spec.lanes:
        lane = layout.network.get_lane(index)
        s = np.linspace(0.0, float(lane.length), max(2, int(np.ceil(lane.length / 0.25)) + 1))
        dense.append(np.array([lane.position(float(si), 0.0) for si in s]))
    return route_through(spec, np.concatenate(dense, axis=0))


def route_through(spec: RouteSpec, points_m: np.ndarray) -> Route:
    """The route along a centre line given as (n, 2) points (any spacing): resampled every `ROUTE_STEP_M`,
    with heading, curvature and speed caps."""
    xy = _resample(np.asarray(points_m, np.float64), ROUTE_STEP_M)
    tangent = np.gradient(xy, axis=0)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    curvature = np.convolve(np.gradient(heading) / ROUTE_STEP_M, np.ones(3) / 3, mode="same")[:len(xy)]  # (n,)
    limit = np.minimum(np.sqrt(MAX_LATERAL_ACCEL_MPS2 / np.maximum(np.abs(curvature), 1e-6)), MAX_ROUTE_SPEED_MPS)
    cap = limit.copy()
    for k in range(len(cap) - 2, -1, -1):  # backward pass: brake comfortably for what comes
        cap[k] = min(cap[k], np.sqrt(cap[k + 1] ** 2 + 2 * CAP_DECEL_MPS2 * ROUTE_STEP_M))
    return Route(spec, xy, heading, curvature, cap)


@dataclasses.dataclass(frozen=True, eq=False)
class RouteTables:
    """Pairwise tables over a family's R routes, n = the longest route's sample count.

    Attributes:
      routes:       the R routes.
      num_samples:  (R,) samples per route.
      proj_index:   (R, R, n) int, proj_index[a, b, k]: nearest sample of route a to sample k of route b.
      proj_dist_m:  (R, R, n) float, the distance between them.
      zone_kind:    (R, R, Z) int, `ZoneKind` of each conflict zone of route a against route b;
                    zone z of (a, b) is zone z of (b, a) seen from the other side.
      zone_a_m:     (R, R, Z, 2) float, arc lengths on route a where zone z starts and ends (for a
                    merge: where it starts and where the centre lines have merged).
      zone_b_m:     (R, R, Z, 2) float, the same on route b.
      zone_a_minor: (R, R, Z) bool, at a merge: route a is the side that bends into the other's lane
                    (ramp, lane change, roundabout entry) and has to find a gap; False on the main side
                    and where both bend alike.
      priority:     (R,) int, right of way of each route.
      heading_rad:  (R, n) float, each route's heading per sample (padded with the last value).
      speed_cap_mps:(R, n) float, each route's speed cap per sample (padded with the last value).
    """

    routes: tuple[Route, ...]
    num_samples: np.ndarray
    proj_index: np.ndarray
    proj_dist_m: np.ndarray
    zone_kind: np.ndarray
    zone_a_m: np.ndarray
    zone_b_m: np.ndarray
    zone_a_minor: np.ndarray
    priority: np.ndarray
    heading_rad: np.ndarray
    speed_cap_mps: np.ndarray

    def route_index(self, name: str) -> int:
        for i, route in enumerate(self.routes):
            if route.spec.name == name:
                return i
        raise KeyError(name)


def _zones(route_a: Route, route_b: Route, dist: np.ndarray) -> list[tuple[ZoneKind, float, float, float, float]]:
    """Conflict zones of two routes from their (n_a, n_b) distance matrix."""
    # Where two vehicles of (slightly more than) the largest size would overlap, one at a's sample
    # k_a and one at b's sample k_b: a zone is where bodies, not just centre lines, can meet.
    reach_m = float(np.hypot(ZONE_BODY_LENGTH_M, ZONE_BODY_WIDTH_M))
    rows, cols = np.nonzero(dist < reach_m)
    overlap = boxes_overlap(Boxes(route_a.xy_m[rows], route_a.heading_rad[rows], ZONE_BODY_LENGTH_M, ZONE_BODY_WIDTH_M),
                            Boxes(route_b.xy_m[cols], route_b.heading_rad[cols], ZONE_BODY_LENGTH_M, ZONE_BODY_WIDTH_M))
    mask = np.zeros(dist.shape, np.uint8)
    mask[rows[overlap], cols[overlap]] = 1
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    zones = []
    for label in range(1, count):
        col, row, width, height = (int(v) for v in stats[label, :4])
        if row == 0 and col == 0:
            continue  # the routes start together: plain car following, no gap to accept
        rows, cols = np.nonzero(labels == label)
        first = np.argmin(rows * 100000 + cols)
        a_in, b_in = rows[first], cols[first]
        a_out, b_out = row + height - 1, col + width - 1
        merged = np.nonzero(dist[rows, cols] < MERGE_POINT_DISTANCE_M)[0]
        kind = ZoneKind.CROSSING
        if len(np.unique(rows[merged])) * ROUTE_STEP_M >= MIN_SHARED_LENGTH_M:
            kind = ZoneKind.MERGE  # the routes share a stretch of lane: the zone ends where they join
            a_out, b_out = rows[merged].min(), cols[merged].min()
        zones.append((kind, a_in * ROUTE_STEP_M, a_out * ROUTE_STEP_M, b_in * ROUTE_STEP_M, b_out * ROUTE_STEP_M))
    zones.sort(key=lambda z: z[1])
    return zones[:MAX_ZONES]


def _turn_rad(route: Route, start_m: float, end_m: float) -> float:
    """How much a route bends over [start_m - 20 m, end_m]: large for the side that merges in."""
    k0 = int(max(start_m - 20.0, 0.0) / ROUTE_STEP_M)
    k1 = max(int(end_m / ROUTE_STEP_M), k0 + 1)
    return float(np.abs(np.diff(route.heading_rad[k0:k1 + 1])).sum())


@functools.cache
def route_tables(family: Family) -> RouteTables:
    """The (memoised) routes and pairwise conflict tables of a family."""
    layout = layout_for(family)
    routes = tuple(build_route(layout, spec) for spec in layout.routes)
    return tables_for(routes, np.array([r.spec.priority for r in routes]))


def tables_for(routes: tuple[Route, ...], priority: np.ndarray, drivers: tuple[int, ...] | None = None,
               still: tuple[int, ...] = ()) -> RouteTables:
    """The pairwise tables of any routes, with (R,) right of way `priority`.

    With `drivers` (route indices) only the pairs a driver takes part in are computed, and of those only
    pairs whose bounding boxes come within reach of each other: the others keep "no relation" (projection
    distance inf, no zones). That is all the oracle reads when only the drivers' decisions are used (a real
    scene: the other agents replay their logs). Without it every pair is computed (the synthetic families).
    Routes in `still` (of agents that do not move) get no conflict zones: they are obstacles to follow.
    """
    num = len(routes)
    n_max = max(len(r.xy_m) for r in routes)
    proj_index = np.zeros((num, num, n_max), np.int32)
    proj_dist = np.full((num, num, n_max), np.inf, np.float32)
    zone_kind = np.zeros((num, num, MAX_ZONES), np.int8)
    zone_a = np.zeros((num, num, MAX_ZONES, 2))
    zone_b = np.zeros((num, num, MAX_ZONES, 2))
    zone_minor = np.zeros((num, num, MAX_ZONES), bool)
    driving = None if drivers is None else set(drivers)
    low = np.array([r.xy_m.min(axis=0) for r in routes])  # (R, 2) bounding boxes
    high = np.array([r.xy_m.max(axis=0) for r in routes])
    reach_m = float(np.hypot(ZONE_BODY_LENGTH_M, ZONE_BODY_WIDTH_M)) + PAIR_REACH_MARGIN_M
    for a, route_a in enumerate(routes):
        for b, route_b in enumerate(routes):
            if driving is not None and (a not in driving and b not in driving or
                                        (np.maximum(low[a], low[b]) - np.minimum(high[a], high[b]) > reach_m).any()):
                continue
            dist = np.linalg.norm(route_a.xy_m[:, None, :] - route_b.xy_m[None, :, :], axis=-1)  # (n_a, n_b)
            nearest = dist.argmin(axis=0)
            proj_index[a, b, : len(nearest)] = nearest
            proj_dist[a, b, : len(nearest)] = dist[nearest, np.arange(len(nearest))]
            if a >= b or a in still or b in still:
                continue  # zones are found once per unordered pair; (b, a) holds the same zones swapped
            for z, (kind, a_in, a_out, b_in, b_out) in enumerate(_zones(route_a, route_b, dist)):
                zone_kind[a, b, z] = zone_kind[b, a, z] = kind
                zone_a[a, b, z] = zone_b[b, a, z] = (a_in, a_out)
                zone_b[a, b, z] = zone_a[b, a, z] = (b_in, b_out)
                if kind == ZoneKind.MERGE:
                    turn_a = _turn_rad(route_a, a_in, a_out)
                    turn_b = _turn_rad(route_b, b_in, b_out)
                    zone_minor[a, b, z] = turn_a > turn_b + MINOR_TURN_MARGIN_RAD
                    zone_minor[b, a, z] = turn_b > turn_a + MINOR_TURN_MARGIN_RAD
    return RouteTables(
        routes=routes,
        num_samples=np.array([len(r.xy_m) for r in routes]),
        proj_index=proj_index,
        proj_dist_m=proj_dist,
        zone_kind=zone_kind,
        zone_a_m=zone_a,
        zone_b_m=zone_b,
        zone_a_minor=zone_minor,
        priority=np.asarray(priority, np.int64),
        heading_rad=np.stack([np.pad(r.heading_rad, (0, n_max - len(r.xy_m)), mode="edge") for r in routes]),
        speed_cap_mps=np.stack([np.pad(r.speed_cap_mps, (0, n_max - len(r.xy_m)), mode="edge") for r in routes]),
    )
