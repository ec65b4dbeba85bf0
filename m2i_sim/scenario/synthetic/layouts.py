"""Road layouts of the synthetic families, built as highway-env road networks.

Each family is one fixed road: a highway-env `RoadNetwork` (lanes as `StraightLane`,
`CircularLane` and `PolyLaneFixedWidth`), the routes vehicles may drive on it (sequences of lane
indices), and the same road as a project `RoadMap` (lane centres and road edges) for scenes.
Coordinates are metres in a right-handed frame (x east, y north); traffic drives on the right.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, PolyLaneFixedWidth, StraightLane
from highway_env.road.road import RoadNetwork

from m2i_sim.scenario.types import RoadMap, RoadType

LANE_WIDTH_M = 4.0
LaneIndex = tuple[str, str, int]


class Family(enum.Enum):
    """Synthetic scene families."""

    INTERSECTION = "intersection"  # four-way: crossing paths, unprotected left turns
    ROUNDABOUT = "roundabout"  # single-lane roundabout entries against circulating traffic
    MERGE = "merge"  # on-ramp merging into the right lane of a two-lane road
    CUT_IN = "cut_in"  # three-lane highway: lane changes in front of a follower, braking leads
    ARTERIAL = "arterial"  # urban two-way road, 2 x 2 lanes of 3.5 m, a skewed T-junction (opt-in)
    SIGNALISED = "signalised"  # the intersection's roads under a two-phase fixed-time signal (opt-in)

    @staticmethod
    def parse(name: str) -> Family:
        from m2i_sim.errors import SpecError

        try:
            return Family(name)
        except ValueError:
            known = ", ".join(f.value for f in Family)
            raise SpecError(f"family: unknown family {name!r} (known: {known})") from None


class Maneuver(enum.Enum):
    STRAIGHT = "straight"
    LEFT = "left"
    RIGHT = "right"
    MERGE = "merge"
    LANE_CHANGE = "lane_change"


@dataclasses.dataclass(frozen=True)
class RouteSpec:
    """A drivable route: consecutive lanes of the network.

    `origin` names where it starts (an arm, ramp or lane) so that scene builders can pick
    conflicting pairs; `priority` is the right of way it holds at its conflicts (higher wins
    when two drivers would both yield).
    """

    name: str
    lanes: tuple[LaneIndex, ...]
    maneuver: Maneuver
    origin: str
    priority: int = 0


@dataclasses.dataclass(frozen=True, eq=False)
class RoadLayout:
    """One family's road: the highway-env network, its routes and the map for scenes."""

    family: Family
    network: RoadNetwork
    routes: tuple[RouteSpec, ...]
    road_map: RoadMap


def _unit(angle_rad: float) -> np.ndarray:
    return np.array([np.cos(angle_rad), np.sin(angle_rad)])


def _bezier(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray, handle: float,
            num_points: int = 40) -> list[tuple[float, float]]:
    """A cubic Bezier from p0 (leaving along d0) to p1 (arriving along d1), `handle` x chord long handles."""
    chord = float(np.linalg.norm(p1 - p0))
    c0, c1 = p0 + d0 * handle * chord, p1 - d1 * handle * chord
    t = np.linspace(0.0, 1.0, num_points)[:, None]
    pts = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1
    return [(float(x), float(y)) for x, y in pts]


def _arc(center: np.ndarray, radius_m: float, start_rad: float, end_rad: float, step_m: float = 1.0) -> np.ndarray:
    n = max(2, int(abs(end_rad - start_rad) * radius_m / step_m) + 1)
    phase = np.linspace(start_rad, end_rad, n)
    return center + radius_m * np.stack([np.cos(phase), np.sin(phase)], axis=-1)


def _sample_lane(lane: AbstractLane, step_m: float = 1.0) -> np.ndarray:
    length = float(lane.length)
    s = np.linspace(0.0, length, max(2, int(np.ceil(length / step_m)) + 1))
    return np.array([lane.position(float(si), 0.0) for si in s])


def _road_map(network: RoadNetwork, edges: list[np.ndarray]) -> RoadMap:
    """Lane centres (with successor links) and road edges as a project `RoadMap`."""
    lane_ids: dict[LaneIndex, int] = {}
    polylines, types = [], []
    for start, ends in network.graph.items():
        for end, lanes in ends.items():
            for i, lane in enumerate(lanes):
                lane_ids[(start, end, i)] = len(polylines)
                polylines.append(_sample_lane(lane))
                types.append(RoadType.LANE_CENTER)
    successors = [
        (lane_ids[(a, b, i)], lane_ids[(b, c, j)])
        for (a, b, i) in lane_ids
        for c, lanes in network.graph.get(b, {}).items()
        for j in range(len(lanes))
    ]
    polylines += edges
    types += [RoadType.ROAD_EDGE] * len(edges)
    return RoadMap.from_polylines(polylines, types, lane_successors=np.asarray(successors, np.int64))


def _intersection() -> RoadLayout:
    """Four arms, one lane each way; arm k points along angle k * 90 degrees."""
    inner_m, arm_in_m, arm_out_m = 12.0, 120.0, 200.0
    half = LANE_WIDTH_M / 2
    net = RoadNetwork()
    routes: list[RouteSpec] = []
    for k in range(4):
        u, n = _unit(k * np.pi / 2), _unit(k * np.pi / 2 + np.pi / 2)
        net.add_lane(f"o{k}", f"ir{k}", StraightLane(u * arm_in_m + n * half, u * inner_m + n * half))
        net.add_lane(f"il{k}", f"x{k}", StraightLane(u * inner_m - n * half, u * arm_out_m - n * half))
    for k in range(4):
        u_in = _unit(k * np.pi / 2)
        start, heading_in = u_in * inner_m + _unit(k * np.pi / 2 + np.pi / 2) * half, -u_in
        for turn, maneuver in ((2, Maneuver.STRAIGHT), (1, Maneuver.RIGHT), (3, Maneuver.LEFT)):
            j = (k + turn) % 4
            u_out = _unit(j * np.pi / 2)
            end = u_out * inner_m - _unit(j * np.pi / 2 + np.pi / 2) * half
            if maneuver is Maneuver.STRAIGHT:
                lane: AbstractLane = StraightLane(start, end)
            else:
                lane = PolyLaneFixedWidth(_bezier(start, heading_in, end, u_out, handle=0.39))
            net.add_lane(f"ir{k}", f"il{j}", lane)
            routes.append(RouteSpec(f"arm{k}-{maneuver.value}", ((f"o{k}", f"ir{k}", 0), (f"ir{k}", f"il{j}", 0),
                                                                   (f"il{j}", f"x{j}", 0)), maneuver, f"arm{k}",
                                    priority=0 if maneuver is Maneuver.LEFT else 1))
    edges = []
    for k in range(4):
        u, n = _unit(k * np.pi / 2), _unit(k * np.pi / 2 + np.pi / 2)
        for side in (1.0, -1.0):
            edges.append(np.stack([u * inner_m + side * n * LANE_WIDTH_M, u * arm_in_m + side * n * LANE_WIDTH_M]))
        corner = (u + n) * inner_m
        edges.append(_arc(corner, inner_m - LANE_WIDTH_M, k * np.pi / 2 + np.pi, k * np.pi / 2 + 1.5 * np.pi))
    return RoadLayout(Family.INTERSECTION, net, tuple(routes), _road_map(net, edges))


def _roundabout() -> RoadLayout:
    """A single-lane ring of radius 22 m (counter-clockwise) with four two-way arms."""
    ring_m, approach_m, arm_m, offset_rad = 22.0, 36.0, 150.0, np.deg2rad(28.0)
    half = LANE_WIDTH_M / 2
    net = RoadNetwork()
    arms = [k * np.pi / 2 for k in range(4)]
    # Ring nodes: each arm's exit point (before the arm) and entry point (after it), in phase order.
    ring_nodes = sorted([((a - offset_rad) % (2 * np.pi), f"rx{k}") for k, a in enumerate(arms)]
                        + [((a + offset_rad) % (2 * np.pi), f"re{k}") for k, a in enumerate(arms)])
    for i, (start, name) in enumerate(ring_nodes):
        end, next_name = ring_nodes[(i + 1) % len(ring_nodes)]
        if end <= start:
            end += 2 * np.pi
        net.add_lane(name, next_name, CircularLane([0.0, 0.0], ring_m, start, end, clockwise=True))
    for k, a in enumerate(arms):
        u, n = _unit(a), _unit(a + np.pi / 2)
        net.add_lane(f"o{k}", f"a{k}", StraightLane(u * arm_m + n * half, u * approach_m + n * half))
        entry_phase = a + offset_rad
        net.add_lane(f"a{k}", f"re{k}", PolyLaneFixedWidth(_bezier(
            u * approach_m + n * half, -u, ring_m * _unit(entry_phase), _unit(entry_phase + np.pi / 2), handle=0.45)))
        exit_phase = a - offset_rad
        net.add_lane(f"rx{k}", f"d{k}", PolyLaneFixedWidth(_bezier(
            ring_m * _unit(exit_phase), _unit(exit_phase + np.pi / 2), u * approach_m - n * half, u, handle=0.45)))
        net.add_lane(f"d{k}", f"x{k}", StraightLane(u * approach_m - n * half, u * arm_m - n * half))
    routes = []
    for k in range(4):
        for quarter in (1, 2, 3):
            j = (k + quarter) % 4
            lanes: list[LaneIndex] = [(f"o{k}", f"a{k}", 0), (f"a{k}", f"re{k}", 0)]
            node = f"re{k}"
            while node != f"rx{j}":
                nxt = next(iter(net.graph[node]))
                lanes.append((node, nxt, 0))
                node = nxt
            lanes += [(f"rx{j}", f"d{j}", 0), (f"d{j}", f"x{j}", 0)]
            maneuver = {1: Maneuver.RIGHT, 2: Maneuver.STRAIGHT, 3: Maneuver.LEFT}[quarter]
            routes.append(RouteSpec(f"arm{k}-exit{j}", tuple(lanes), maneuver, f"arm{k}"))
    edges = [_arc(np.zeros(2), ring_m - LANE_WIDTH_M / 2 - 1.0, 0.0, 2 * np.pi)]
    for a in arms:
        u, n = _unit(a), _unit(a + np.pi / 2)
        for side in (1.0, -1.0):
            edges.append(np.stack([u * approach_m + side * n * LANE_WIDTH_M, u * arm_m + side * n * LANE_WIDTH_M]))
    return RoadLayout(Family.ROUNDABOUT, net, tuple(routes), _road_map(net, edges))


def _merge() -> RoadLayout:
    """Two lanes eastbound (y = 0 left, y = -4 right) and an on-ramp joining the right lane at x = 0."""
    start_m, merge_m, end_m = -200.0, 0.0, 260.0
    net = RoadNetwork()
    for lane, y in ((0, 0.0), (1, -LANE_WIDTH_M)):
        net.add_lane("a", "b", StraightLane([start_m, y], [merge_m, y]))
        net.add_lane("b", "c", StraightLane([merge_m, y], [end_m, y]))
    ramp_y, ramp_bend_m = -3 * LANE_WIDTH_M, -70.0
    net.add_lane("r", "k", StraightLane([start_m + 30.0, ramp_y], [ramp_bend_m, ramp_y]))
    net.add_lane("k", "b", PolyLaneFixedWidth(_bezier(np.array([ramp_bend_m, ramp_y]), np.array([1.0, 0.0]),
                                                      np.array([merge_m, -LANE_WIDTH_M]), np.array([1.0, 0.0]),
                                                      handle=0.4)))
    # The ramp lane joins lane index 1 of ("b", "c"); highway-env indexes lanes per road.
    routes = (
        RouteSpec("main-left", (("a", "b", 0), ("b", "c", 0)), Maneuver.STRAIGHT, "main-left", priority=1),
        RouteSpec("main-right", (("a", "b", 1), ("b", "c", 1)), Maneuver.STRAIGHT, "main-right", priority=1),
        RouteSpec("ramp", (("r", "k", 0), ("k", "b", 0), ("b", "c", 1)), Maneuver.MERGE, "ramp", priority=0),
    )
    edges = [np.array([[start_m, LANE_WIDTH_M / 2], [end_m, LANE_WIDTH_M / 2]]),
             np.array([[merge_m, -1.5 * LANE_WIDTH_M], [end_m, -1.5 * LANE_WIDTH_M]]),
             np.array([[start_m, -1.5 * LANE_WIDTH_M], [ramp_bend_m, -1.5 * LANE_WIDTH_M]])]
    return RoadLayout(Family.MERGE, net, routes, _road_map(net, edges))


def _cut_in() -> RoadLayout:
    """Three eastbound lanes (y = 0, 4, 8) cut into 40 m pieces, with lane-change lanes between neighbours."""
    piece_m, num_pieces = 40.0, 12
    lanes_y = (0.0, LANE_WIDTH_M, 2 * LANE_WIDTH_M)
    net = RoadNetwork()
    for p in range(num_pieces):
        for y in lanes_y:
            net.add_lane(f"n{p}", f"n{p + 1}", StraightLane([p * piece_m, y], [(p + 1) * piece_m, y]))
    change_pieces = (2, 3, 4)  # a lane change happens over piece 2, 3 or 4 (x = 80..200 m)
    change_index: dict[tuple[int, int, int], int] = {}
    for p in change_pieces:
        for src, dst in ((0, 1), (1, 0), (1, 2), (2, 1)):
            x0, x1 = p * piece_m, (p + 1) * piece_m
            t = np.linspace(0.0, 1.0, 41)
            blend = 0.5 - 0.5 * np.cos(np.pi * t)
            pts = [(float(x0 + (x1 - x0) * ti), float(lanes_y[src] + (lanes_y[dst] - lanes_y[src]) * bi))
                   for ti, bi in zip(t, blend)]
            change_index[(p, src, dst)] = len(net.graph[f"n{p}"][f"n{p + 1}"])
            net.add_lane(f"n{p}", f"n{p + 1}", PolyLaneFixedWidth(pts))
    routes = [RouteSpec(f"lane{lane}", tuple((f"n{p}", f"n{p + 1}", lane) for p in range(num_pieces)),
                        Maneuver.STRAIGHT, f"lane{lane}", priority=1) for lane in range(3)]
    for (p, src, dst), index in change_index.items():
        lanes = tuple((f"n{q}", f"n{q + 1}", src if q < p else (index if q == p else dst)) for q in range(num_pieces))
        routes.append(RouteSpec(f"lane{src}-to-{dst}-at{p}", lanes, Maneuver.LANE_CHANGE, f"lane{src}", priority=0))
    end_m = num_pieces * piece_m
    edges = [np.array([[0.0, -LANE_WIDTH_M / 2], [end_m, -LANE_WIDTH_M / 2]]),
             np.array([[0.0, 2.5 * LANE_WIDTH_M], [end_m, 2.5 * LANE_WIDTH_M]])]
    return RoadLayout(Family.CUT_IN, net, tuple(routes), _road_map(net, edges))


def _arterial() -> RoadLayout:
    """A straight urban arterial along x, two lanes each way (3.5 m, narrower than the other families'), with
    a side street joining from the south at x = 0, skewed 15 degrees off square (a T-junction, no signals).

    Eastbound lanes lie south of the centre line (y = -1.75 inner, -5.25 outer), westbound north of it.
    The arterial is split at x = +-150, +-110 (lane changes over those 40 m) and +-10 m (the junction box).
    """
    width, end_m, junction_m, side_m, near_m = 3.5, 220.0, 10.0, 150.0, 8.0
    change_from_m, change_to_m = 110.0, 150.0  # |x| of the lane-change pieces (upstream of the junction)
    net = RoadNetwork()
    east_x = (-end_m, -change_to_m, -change_from_m, -junction_m, junction_m, end_m)
    east_nodes, west_nodes = ("ea", "e1", "e2", "eb", "ec", "ed"), ("wa", "w1", "w2", "wb", "wc", "wd")
    east_y, west_y = (-width / 2, -1.5 * width), (width / 2, 1.5 * width)  # lane 0 inner, lane 1 outer
    for p in range(len(east_x) - 1):
        for lane in range(2):
            net.add_lane(east_nodes[p], east_nodes[p + 1],
                         StraightLane([east_x[p], east_y[lane]], [east_x[p + 1], east_y[lane]], width=width))
            net.add_lane(west_nodes[p], west_nodes[p + 1],
                         StraightLane([-east_x[p], west_y[lane]], [-east_x[p + 1], west_y[lane]], width=width))
    changes: dict[tuple[str, int], int] = {}  # (direction, source lane) -> index of its lane-change lane
    t = np.linspace(0.0, 1.0, 41)
    blend = 0.5 - 0.5 * np.cos(np.pi * t)
    for direction, nodes, ys, sign in (("east", east_nodes, east_y, 1.0), ("west", west_nodes, west_y, -1.0)):
        x0, x1 = -sign * change_to_m, -sign * change_from_m
        for src in range(2):
            y0, y1 = ys[src], ys[1 - src]
            pts = [(float(x0 + (x1 - x0) * ti), float(y0 + (y1 - y0) * bi)) for ti, bi in zip(t, blend)]
            changes[(direction, src)] = len(net.graph[nodes[1]][nodes[2]])
            net.add_lane(nodes[1], nodes[2], PolyLaneFixedWidth(pts, width=width))
    # The side street: its axis leaves the arterial's south edge at (0, -2 * width) along `away`.
    away = _unit(np.deg2rad(-75.0))
    side_n = _unit(np.deg2rad(15.0))  # to the right of a car driving in towards the arterial
    mouth = np.array([0.0, -2 * width])
    inbound_near, outbound_near = mouth + away * near_m + side_n * width / 2, mouth + away * near_m - side_n * width / 2
    net.add_lane("sa", "sb", StraightLane(inbound_near + away * side_m, inbound_near, width=width))
    net.add_lane("sc", "sd", StraightLane(outbound_near, outbound_near + away * side_m, width=width))
    east_x_in, west_x_in = -junction_m, junction_m
    turns = {  # (from node, to node): (start, heading in, end, heading out)
        ("sb", "ec"): (inbound_near, -away, np.array([junction_m, east_y[1]]), _unit(0.0)),  # side street right
        ("sb", "wc"): (inbound_near, -away, np.array([-junction_m, west_y[0]]), _unit(np.pi)),  # side street left
        ("eb", "sc"): (np.array([east_x_in, east_y[1]]), _unit(0.0), outbound_near, away),  # arterial right turn
        ("wb", "sc"): (np.array([west_x_in, west_y[0]]), _unit(np.pi), outbound_near, away),  # arterial left turn
    }
    for (a, b), (p0, d0, p1, d1) in turns.items():
        net.add_lane(a, b, PolyLaneFixedWidth(_bezier(p0, d0, p1, d1, handle=0.4), width=width))

    def along(nodes: tuple[str, ...], lanes: tuple[int, ...]) -> tuple[LaneIndex, ...]:
        return tuple((nodes[p], nodes[p + 1], lane) for p, lane in enumerate(lanes))

    routes: list[RouteSpec] = []
    for direction, nodes in (("east", east_nodes), ("west", west_nodes)):
        for lane, name in ((0, "inner"), (1, "outer")):
            routes.append(RouteSpec(f"{direction}-{name}", along(nodes, (lane,) * 5), Maneuver.STRAIGHT,
                                    f"{direction}-{name}", priority=1))
            other = ("inner", "outer")[1 - lane]
            routes.append(RouteSpec(f"{direction}-{name}-to-{other}",
                                    along(nodes, (lane, changes[(direction, lane)], 1 - lane, 1 - lane, 1 - lane)),
                                    Maneuver.LANE_CHANGE, f"{direction}-{name}", priority=0))
    routes.append(RouteSpec("east-outer-right", along(east_nodes[:4], (1, 1, 1)) + (("eb", "sc", 0), ("sc", "sd", 0)),
                            Maneuver.RIGHT, "east-outer", priority=1))
    routes.append(RouteSpec("west-inner-left", along(west_nodes[:4], (0, 0, 0)) + (("wb", "sc", 0), ("sc", "sd", 0)),
                            Maneuver.LEFT, "west-inner", priority=0))
    routes.append(RouteSpec("side-right", (("sa", "sb", 0), ("sb", "ec", 0), ("ec", "ed", 1)), Maneuver.RIGHT,
                            "side", priority=0))
    routes.append(RouteSpec("side-left", (("sa", "sb", 0), ("sb", "wc", 0), ("wc", "wd", 0)), Maneuver.LEFT,
                            "side", priority=0))
    mouth_west, mouth_east = mouth - side_n * width, mouth + side_n * width
    edges = [np.array([[-end_m, 2 * width], [end_m, 2 * width]]),  # north kerb (no junction on that side)
             np.array([[-end_m, -2 * width], [mouth_west[0] - 6.0, -2 * width]]),
             np.array([[mouth_east[0] + 6.0, -2 * width], [end_m, -2 * width]]),
             np.stack([mouth_west + away * 6.0, mouth_west + away * (near_m + side_m)]),
             np.stack([mouth_east + away * 6.0, mouth_east + away * (near_m + side_m)])]
    return RoadLayout(Family.ARTERIAL, net, tuple(routes), _road_map(net, edges))


def _signalised() -> RoadLayout:
    """The intersection's roads, run by traffic signals (`scenario.synthetic.signals`)."""
    return dataclasses.replace(_intersection(), family=Family.SIGNALISED)


_BUILDERS = {
    Family.INTERSECTION: _intersection,
    Family.ROUNDABOUT: _roundabout,
    Family.MERGE: _merge,
    Family.CUT_IN: _cut_in,
    Family.ARTERIAL: _arterial,
    Family.SIGNALISED: _signalised,
}


@functools.cache
def layout_for(family: Family) -> RoadLayout:
    """The (immutable, memoised) road layout of a family."""
    return _BUILDERS[family]()
