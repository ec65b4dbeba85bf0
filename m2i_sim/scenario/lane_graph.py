"""The lane graph of a real map, and the route a logged vehicle drives through it.

`LaneGraph.from_road`: lane centres (polylines with fewer than two distinct points, or shorter than
`MIN_LANE_LENGTH_M`, are contracted: what enters them is joined to what leaves them) and their
successors. The successors come from the map's entry/exit lanes where it has them (`RoadMap.lane_successors`,
a Scenario proto's); a lane end the data leaves without a successor (a tf.Example carries none, converted
datasets often drop them) is joined by geometry: to every lane that starts within `CONNECT_GAP_M` of it
with a heading within `CONNECT_HEADING_RAD` of its own there.

`LaneGraph.route_of(xy_m, heading_rad)`: map matching of one vehicle. It starts on the lane that best
fits the vehicle's position and heading now (within `MATCH_RADIUS_M` and `MATCH_HEADING_RAD`; distance
plus `HEADING_WEIGHT_M` per radian of heading difference), then walks the successors: at a fork it takes
the branch that stays closest to the logged positions not yet covered, and where the log has nothing
left (or never had), the straightest one. It goes on until the route runs `ahead_m` past the vehicle or
reaches a dead end, and walks the predecessors back for `behind_m` the same way. A lane change in the
log is not followed (the route keeps the lane it started on where no fork leads to the new one).

`LaneGraph.branches(route, xy_m)`: the other ways a vehicle on `route` could go from where it is: the
route's lanes up to the one under the vehicle, then every lane sequence the successors allow within
`BRANCH_AHEAD_M` (the next junction or two), each run on by its straightest successors to as far as the
route reaches; at most `MAX_BRANCHES`, the given route first.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from m2i_sim.scenario.types import RoadMap, RoadType

MIN_LANE_LENGTH_M = 1.0  # highway-env's LinearSpline2D samples every 1 m and needs two samples
DUPLICATE_POINT_M = 1e-3  # consecutive vertices closer than this are one vertex
CONNECT_GAP_M = 1.5
CONNECT_HEADING_RAD = np.deg2rad(35.0)
MATCH_RADIUS_M = 3.5
MATCH_HEADING_RAD = np.deg2rad(60.0)
HEADING_WEIGHT_M = 2.0  # metres of distance one radian of heading difference is worth when matching
COVERED_M = 2.0  # a logged position this close to the route so far is explained by it
FORK_POINTS = 20  # how many uncovered logged positions judge a fork
BRANCH_AHEAD_M = 80.0  # `branches`: forks this far ahead of the vehicle are taken both ways
MAX_BRANCHES = 6
SAME_WAY_M = 1.5  # `branches`: a branch whose centre line lies this close to one found (on average) is dropped


def clean_lane(points: np.ndarray) -> np.ndarray | None:
    """The polyline without repeated consecutive vertices, or None when it is too short to drive."""
    pts = np.asarray(points, np.float64)
    if pts.shape[0] < 2:
        return None
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > DUPLICATE_POINT_M])
    pts = pts[keep]
    if pts.shape[0] < 2 or np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() < MIN_LANE_LENGTH_M:
        return None
    return pts


def _heading_at(points: np.ndarray, end: bool) -> float:
    d = points[-1] - points[-2] if end else points[1] - points[0]
    return float(np.arctan2(d[1], d[0]))


def _angle(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """|a - b| wrapped to [0, pi]."""
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)


def nearest_on_polyline(points: np.ndarray, polyline: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 2) points -> for each, its nearest segment k (N,), the fraction t along it (N,) and the
    distance (N,) to the (n, 2) polyline (the first of equally near segments)."""
    a, ab = polyline[:-1], np.diff(polyline, axis=0)  # (S, 2)
    rel = np.asarray(points, np.float64).reshape(-1, 2)[:, None, :] - a[None]  # (N, S, 2)
    t = np.clip((rel * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)  # (N, S)
    d = np.linalg.norm(rel - t[..., None] * ab, axis=-1)  # (N, S)
    k = d.argmin(axis=1)
    rows = np.arange(len(k))
    return k, t[rows, k], d[rows, k]


def distances_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(N,) distance of each point to the polyline."""
    return nearest_on_polyline(points, polyline)[2]


@dataclasses.dataclass(frozen=True, eq=False)
class LaneGraph:
    """Lanes and their connections.

    Attributes:
      lanes:        lane id -> (n, 2) centre line (cleaned), metres.
      successors:   lane id -> the lanes it leads into.
      predecessors: lane id -> the lanes that lead into it.
      inferred:     how many of the connections were joined by geometry (not in the map's data).
    """

    lanes: Mapping[int, np.ndarray]
    successors: Mapping[int, tuple[int, ...]]
    predecessors: Mapping[int, tuple[int, ...]]
    inferred: int

    @staticmethod
    def from_road(road: RoadMap, infer_connections: bool = True) -> LaneGraph:
        lanes: dict[int, np.ndarray] = {}
        contracted: set[int] = set()
        for i in np.flatnonzero(road.polyline_type == RoadType.LANE_CENTER):
            pts = clean_lane(road.polyline(int(i)))
            if pts is None:
                contracted.add(int(road.polyline_id[i]))
            else:
                lanes[int(road.polyline_id[i])] = pts
        given: dict[int, set[int]] = {}
        for src, dst in road.lane_successors.tolist():
            given.setdefault(int(src), set()).add(int(dst))
        successors: dict[int, set[int]] = {lane: set() for lane in lanes}
        for lane in lanes:  # follow the data's successors through contracted lanes
            frontier, seen = list(given.get(lane, ())), set()
            while frontier:
                nxt = frontier.pop()
                if nxt in seen:
                    continue
                seen.add(nxt)
                if nxt in lanes:
                    successors[lane].add(nxt)
                elif nxt in contracted:
                    frontier.extend(given.get(nxt, ()))
        inferred = 0
        if infer_connections and lanes:
            ids = list(lanes)
            starts = np.array([lanes[k][0] for k in ids])
            start_heading = np.array([_heading_at(lanes[k], end=False) for k in ids])
            has_predecessor = {dst for dsts in successors.values() for dst in dsts}
            for lane in ids:
                if successors[lane]:
                    continue  # the data says where it leads
                end, heading = lanes[lane][-1], _heading_at(lanes[lane], end=True)
                near = (np.linalg.norm(starts - end, axis=1) <= CONNECT_GAP_M) & \
                       (_angle(start_heading, heading) <= CONNECT_HEADING_RAD)
                for k in np.flatnonzero(near):
                    if ids[k] != lane and (not road.lane_successors.size or ids[k] not in has_predecessor):
                        successors[lane].add(ids[k])
                        inferred += 1
        predecessors: dict[int, set[int]] = {lane: set() for lane in lanes}
        for lane, dsts in successors.items():
            for dst in dsts:
                predecessors[dst].add(lane)
        return LaneGraph(lanes, {k: tuple(sorted(v)) for k, v in successors.items()},
                         {k: tuple(sorted(v)) for k, v in predecessors.items()}, inferred)

    def lane_under(self, xy_m: np.ndarray, heading_rad: float) -> int | None:
        """The lane that best fits a position and heading (see the module docstring), or None."""
        best, best_cost = None, np.inf
        for lane, pts in self.lanes.items():
            segment, _, distance = nearest_on_polyline(xy_m, pts)
            k, d = int(segment[0]), float(distance[0])
            if d > MATCH_RADIUS_M:
                continue
            step = pts[k + 1] - pts[k]
            turn = float(_angle(np.arctan2(step[1], step[0]), heading_rad))
            if turn > MATCH_HEADING_RAD:
                continue
            cost = d + HEADING_WEIGHT_M * turn
            if cost < best_cost:
                best, best_cost = lane, cost
        return best

    def route_of(self, xy_m: np.ndarray, heading_rad: float, future_xy_m: np.ndarray | None = None,
                 past_xy_m: np.ndarray | None = None, ahead_m: float = 150.0,
                 behind_m: float = 30.0) -> tuple[int, ...] | None:
        """The lane sequence a vehicle at `xy_m` heading `heading_rad` drives (see the module docstring);
        `future_xy_m` / `past_xy_m` ((n, 2), in time order) are its logged positions after / before now,
        which decide the forks. None where no lane fits it now."""
        start = self.lane_under(xy_m, heading_rad)
        if start is None:
            return None
        here = np.asarray(xy_m, np.float64)
        route = [start]
        remaining = self._remaining(start, here)
        along = remaining
        future = np.zeros((0, 2)) if future_xy_m is None else np.asarray(future_xy_m, np.float64).reshape(-1, 2)
        while along < ahead_m:
            nxt = self._choose(self.successors[route[-1]], route, future, forward=True)
            if nxt is None:
                break
            route.append(nxt)
            along += self._length(nxt)
        past = np.zeros((0, 2)) if past_xy_m is None else np.asarray(past_xy_m, np.float64).reshape(-1, 2)[::-1]
        back = self._length(start) - remaining
        while back < behind_m:
            prev = self._choose(self.predecessors[route[0]], route, past, forward=False)
            if prev is None:
                break
            route.insert(0, prev)
            back += self._length(prev)
        return tuple(route)

    def branches(self, route: tuple[int, ...], xy_m: np.ndarray, ahead_m: float = BRANCH_AHEAD_M,
                 max_branches: int = MAX_BRANCHES) -> tuple[tuple[int, ...], ...]:
        """The lane sequences a vehicle at `xy_m` on `route` could drive (see the module docstring): `route`
        first, then the others in the order a depth-first walk of the forks meets them (straightest branch
        first), none the same way as one before it (within `SAME_WAY_M` on average)."""
        here = np.asarray(xy_m, np.float64)
        now = int(np.argmin([float(distances_to_polyline(here[None], self.lanes[lane])[0]) for lane in route]))
        reach_m = self._remaining(route[now], here) + sum(self._length(lane) for lane in route[now + 1:])
        found: list[tuple[int, ...]] = [tuple(route)]

        def walk(lanes: list[int], along_m: float) -> None:
            if len(found) >= max_branches:
                return
            options = [o for o in self.successors[lanes[-1]] if o not in lanes]
            if along_m >= ahead_m or not options:
                if tuple(route[:len(lanes)]) == tuple(lanes):
                    return  # the way `route` itself goes
                while along_m < reach_m:  # run on by the straightest successor
                    nxt = self._choose(self.successors[lanes[-1]], lanes, np.zeros((0, 2)), forward=True)
                    if nxt is None:
                        break
                    lanes, along_m = lanes + [nxt], along_m + self._length(nxt)
                line = self.polyline(tuple(lanes))
                if all(float(distances_to_polyline(line, self.polyline(other)).mean()) > SAME_WAY_M for other in found):
                    found.append(tuple(lanes))  # (not a lane beside one found: the same way)
                return
            first = self._choose(tuple(options), lanes, np.zeros((0, 2)), forward=True)
            for option in [first] + [o for o in options if o != first]:
                walk(lanes + [option], along_m + self._length(option))

        walk(list(route[:now + 1]), self._remaining(route[now], here))
        return tuple(found[:max_branches])

    def polyline(self, route: tuple[int, ...]) -> np.ndarray:
        """(n, 2) the centre line of a lane sequence (shared end points once)."""
        parts = [self.lanes[route[0]]]
        for lane in route[1:]:
            pts = self.lanes[lane]
            parts.append(pts[1:] if np.linalg.norm(pts[0] - parts[-1][-1]) <= CONNECT_GAP_M else pts)
        return np.concatenate(parts)

    def _length(self, lane: int) -> float:
        return float(np.linalg.norm(np.diff(self.lanes[lane], axis=0), axis=1).sum())

    def _remaining(self, lane: int, xy_m: np.ndarray) -> float:
        """Arc length from the projection of `xy_m` on the lane to the lane's end."""
        pts = self.lanes[lane]
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        segment, fraction, _ = nearest_on_polyline(xy_m, pts)
        k, t = int(segment[0]), float(fraction[0])
        return float(seg[k] * (1.0 - t) + seg[k + 1:].sum())

    def _choose(self, options: tuple[int, ...], route: list[int], log_xy_m: np.ndarray,
                forward: bool) -> int | None:
        """The branch to take among `options`: the one closest to the logged positions the route does not
        cover yet, else the straightest. Lanes already on the route are not taken again (loops)."""
        options = tuple(o for o in options if o not in route)
        if not options:
            return None
        if len(options) == 1:
            return options[0]
        if len(log_xy_m):
            uncovered = log_xy_m[distances_to_polyline(log_xy_m, self.polyline(tuple(route))) > COVERED_M][:FORK_POINTS]
            if len(uncovered):
                costs = [float(distances_to_polyline(uncovered, self.lanes[o]).mean()) for o in options]
                return options[int(np.argmin(costs))]
        end = route[-1] if forward else route[0]
        heading = _heading_at(self.lanes[end], end=forward)
        turns = [float(_angle(_heading_at(self.lanes[o], end=not forward), heading)) +
                 float(_angle(_heading_at(self.lanes[o], end=forward), heading)) for o in options]
        return options[int(np.argmin(turns))]
