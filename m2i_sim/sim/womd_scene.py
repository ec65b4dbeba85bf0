"""Real scenes: a WOMD `Scenario` -> a closed-loop `SimScene` on a highway-env road built from its map.

The road (`build_road`, `road_network`): one `PolyLaneFixedWidth` per lane-centre polyline, of width
`LANE_WIDTH_M` (the WOMD map gives lane boundaries, not widths, and the reader keeps neither, so
every lane is 4 m wide). A lane with id L runs from node "L:start" to node "L:end"; the map's
`lane_successors` (L -> M) glue "L:end" and "M:start" into one node, named after the smallest
(lane id, start/end) of the nodes glued together. Polylines highway-env cannot build (fewer than two
distinct points, or shorter than `lane_graph.MIN_LANE_LENGTH_M`: its splines sample every metre) are skipped;
a skipped lane still joins its predecessors to its successors (a zero-length connector), so
connectivity survives it.

The scene (`scene_from_womd`):
- history: every agent's 11 logged steps up to "now" (`current_index`), `log`: the full tracks;
- the interacting pair: the influencer follows its logged future (or a perturbed copy, via
  `SimScene.with_plan`), the reactor is driven by `reactor_policy` (m2i by default). Who is the
  influencer: the scene's relation if known, else the project's labeler (`label_pair`, the M2I
  closest-approach heuristic) on the logged future, else (NONE) the first of `interacting`;
- the influencer's plan: its logged states at the valid steps from "now" on. Across a gap in its
  log the plan interpolates linearly between the last state before and the first after; after its
  last valid step it stands where the log last saw it (that is how a `Plan` ends);
- every other agent replays its log (`PolicyKind.LOG`); the rollout marks it valid exactly at its
  logged valid steps, so agents appear, disappear and skip gaps as in the log. Agents with fewer
  than two valid steps in the whole log cannot be replayed and are left out of the scene;
- routes (`logged_routes`): every vehicle and cyclist valid "now" gets the route its log follows: the
  lane sequence `scenario.lane_graph.LaneGraph.route_of` matches to its logged path when the logged
  positions lie within `LANE_ROUTE_FIT_M` of it on average, else its logged path itself (smoothed);
  pedestrians and other agents valid now get their logged path. Either runs on straight along its last
  heading to `ROUTE_AHEAD_M` past "now", and is a highway-env lane of its own. So `idm`, the oracle and
  the learned reactors (which keep the model's progress and take the path from the route) run on every
  agent valid now; agents not valid now have none. Names "<type>-<track id>" (e.g. "vehicle-625");
- the oracle (`sim.womd_oracle.RealOracle`, the scene context's `oracle`): any routed agent can be driven
  by the oracle driver, which perceives the others on their logged paths, yields at the conflict zones
  between its route and their paths, stops at red lights, and gives way on stop-sign approaches;
- reactive traffic (`traffic`): IDM or the oracle drives every moving vehicle and cyclist but the pair;
- the reactor's candidate routes (`branch_routes`, the scene context's `route_candidates`): its own and
  the other branches of the lane graph from its lane now, among which a learned reactor picks the one its
  model's modes follow (`policies.learned.RouteChoice`).

The drivable area of such a scene (for the off-road check) is `studies.drivable_area.womd_drivable_area`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from highway_env.road.lane import PolyLaneFixedWidth
from highway_env.road.road import RoadNetwork

from m2i_sim.errors import SpecError
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.types import SceneContext
from m2i_sim.scenario.lane_graph import LaneGraph, distances_to_polyline, nearest_on_polyline
from m2i_sim.scenario.lane_graph import clean_lane as clean_polyline
from m2i_sim.scenario.relation_labels import label_pair
from m2i_sim.scenario.synthetic.layouts import Maneuver, RouteSpec
from m2i_sim.scenario.synthetic.routes import Route, route_through
from m2i_sim.scenario.types import (
    AGENT_FIELDS,
    STATE_FIELDS,
    AgentType,
    Relation,
    RoadMap,
    RoadType,
    Scenario,
    Tracks,
)
from m2i_sim.scenario.womd import iter_womd
from m2i_sim.sim.scene import REACTOR_POLICIES, PolicyKind, SimScene
from m2i_sim.sim.womd_oracle import RealOracle, logged_path

LANE_WIDTH_M = 4.0
DEFAULT_HORIZON_S = 8.0
ROUTE_AHEAD_M = 250.0  # a route runs at least this far past where its agent is now (8 s at 30 m/s, and more)
ROUTE_BEHIND_M = 30.0  # ... and starts this far behind, where the lanes allow
LANE_ROUTE_FIT_M = 1.5  # a matched lane sequence is the route when the log lies this close to it on average
ROUTED_TYPES = (AgentType.VEHICLE, AgentType.CYCLIST)
TURN_RAD = np.deg2rad(45.0)  # a route whose heading turns more than this is a left / right turn
TRAFFIC_POLICIES = (PolicyKind.LOG, PolicyKind.IDM, PolicyKind.ORACLE)
TRAFFIC_MOVES_M = 2.0  # reactive traffic drives the agents whose log moves at least this far

LaneIndex = tuple[str, str, int]


# ----------------------------------------------------------------------------------------------
# The road network


@dataclasses.dataclass(frozen=True, eq=False)
class WomdRoad:
    """A WOMD map as a highway-env road.

    Attributes:
      network:    the highway-env `RoadNetwork`.
      lane_index: map lane id -> highway-env lane index (from node, to node, position), built lanes only.
      skipped:    lane ids whose polylines were degenerate (left out of the network).
    """

    network: RoadNetwork
    lane_index: Mapping[int, LaneIndex]
    skipped: tuple[int, ...]


class _Nodes:
    """Union-find over lane ends (lane id, 0 = start / 1 = end)."""

    def __init__(self) -> None:
        self.parent: dict[tuple[int, int], tuple[int, int]] = {}

    def find(self, key: tuple[int, int]) -> tuple[int, int]:
        root = key
        while self.parent.get(root, root) != root:
            root = self.parent[root]
        while key != root:  # path compression
            self.parent[key], key = root, self.parent.get(key, key)
        return root

    def union(self, a: tuple[int, int], b: tuple[int, int]) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:  # the smaller key names the node
            lo, hi = min(ra, rb), max(ra, rb)
            self.parent[hi] = lo

    def name(self, key: tuple[int, int]) -> str:
        lane, side = self.find(key)
        return f"{lane}:{'end' if side else 'start'}"


class RouteLane(PolyLaneFixedWidth):
    """A route's centre line as a highway-env lane, whose Frenet coordinates come from the nearest point of
    the centre line.

    highway-env's polyline lane walks its 1 m samples back from the end and takes the first one the
    position lies ahead of: right on a lane that never turns back, far off on an urban route that turns
    through 90 degrees or more, where a late sample can lie "behind" a position near the start (a car at
    the start of a 330 m route was put at 419 m, 83 m to the side, and IDM steered it off the road)."""

    def __init__(self, points_m: np.ndarray, width_m: float) -> None:
        super().__init__([(float(x), float(y)) for x, y in points_m], width=width_m)
        self._points_m = np.asarray(points_m, np.float64)  # (n, 2)
        steps = np.diff(self._points_m, axis=0)
        self._seg_m = np.linalg.norm(steps, axis=1)  # (n - 1,)
        self._unit = steps / self._seg_m[:, None]
        self._s_start_m = np.concatenate([[0.0], np.cumsum(self._seg_m)[:-1]])

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        p = np.asarray(position, np.float64)[:2]
        segment, fraction, _ = nearest_on_polyline(p, self._points_m)
        k = int(segment[0])
        rel = p - self._points_m[k]
        along = float(rel @ self._unit[k])
        past_end = (k == 0 and along < 0.0) or (k == len(self._seg_m) - 1 and along > self._seg_m[k])
        on_m = along if past_end else float(fraction[0]) * self._seg_m[k]  # straight on past either end
        lon = self._s_start_m[k] + on_m
        lat = self._unit[k, 0] * rel[1] - self._unit[k, 1] * rel[0]  # left of the lane > 0
        return float(lon), float(lat)


class WomdRoadNetwork(RoadNetwork):
    """A `RoadNetwork` whose closest-lane search is one numpy pass over every lane segment.

    highway-env searches lane by lane in Python (every vehicle does it once when it is created:
    ~10 ms per vehicle on a real map of ~200 lanes, seconds for a scene of 250 agents). The criterion
    is the same in spirit: distance to the lane plus the absolute heading difference (radians) to it
    there, lowest wins. Add lanes with `add_polyline_lane`, then call `freeze()`.
    """

    def __init__(self) -> None:
        super().__init__()
        self._points: dict[LaneIndex, np.ndarray] = {}
        self._lane_indices: list[LaneIndex] = []
        self._seg_lane: np.ndarray | None = None

    def add_polyline_lane(self, start: str, end: str, points_m: np.ndarray, width_m: float) -> LaneIndex:
        """A `PolyLaneFixedWidth` through (n, 2) distinct points from node `start` to node `end`."""
        self.add_lane(start, end, PolyLaneFixedWidth([(float(x), float(y)) for x, y in points_m], width=width_m))
        index = (start, end, len(self.graph[start][end]) - 1)
        self._points[index] = np.asarray(points_m, np.float64)
        self._seg_lane = None  # freeze() again
        return index

    def add_route_lane(self, name: str, points_m: np.ndarray, width_m: float) -> LaneIndex:
        """A lane along a route's (n, 2) centre line, from node "<name>:start" to "<name>:end", for the
        vehicle that drives it; it joins no other lane and the closest-lane search leaves it out."""
        pts = clean_polyline(points_m)
        if pts is None:
            raise SpecError(f"route {name}: its centre line is too short to drive")
        start, end = f"{name}:start", f"{name}:end"
        self.add_lane(start, end, RouteLane(pts, width_m))
        return (start, end, len(self.graph[start][end]) - 1)

    def freeze(self) -> None:
        """Gather the lanes' segments for `get_closest_lane_index`."""
        starts, ends, owners = [], [], []
        self._lane_indices = []
        for index, pts in self._points.items():
            starts.append(pts[:-1])
            ends.append(pts[1:])
            owners.append(np.full(len(pts) - 1, len(self._lane_indices)))
            self._lane_indices.append(index)
        self._seg_start = np.concatenate(starts) if starts else np.zeros((0, 2))
        seg = (np.concatenate(ends) if ends else np.zeros((0, 2))) - self._seg_start
        self._seg_length = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
        self._seg_dir = seg / self._seg_length[:, None]
        self._seg_heading = np.arctan2(seg[:, 1], seg[:, 0])
        self._seg_lane = np.concatenate(owners) if owners else np.zeros(0, np.int64)

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        if self._seg_lane is None or not len(self._seg_lane):
            return super().get_closest_lane_index(position, heading)
        rel = np.asarray(position, np.float64)[None, :] - self._seg_start  # (N, 2)
        along = np.clip((rel * self._seg_dir).sum(axis=1), 0.0, self._seg_length)
        cost = np.linalg.norm(rel - along[:, None] * self._seg_dir, axis=1)  # (N,) distance to each segment
        if heading is not None:
            cost = cost + np.abs((float(heading) - self._seg_heading + np.pi) % (2 * np.pi) - np.pi)
        return self._lane_indices[int(self._seg_lane[int(np.argmin(cost))])]


def build_road(road: RoadMap, lane_width_m: float = LANE_WIDTH_M) -> WomdRoad:
    """The highway-env road of a map's lane centres (see the module docstring)."""
    lanes = np.flatnonzero(road.polyline_type == RoadType.LANE_CENTER)
    lane_ids = {int(road.polyline_id[i]) for i in lanes}
    polylines: dict[int, np.ndarray] = {}
    skipped: list[int] = []
    for i in lanes:
        pts = clean_polyline(road.polyline(int(i)))
        if pts is None:
            skipped.append(int(road.polyline_id[i]))
        else:
            polylines[int(road.polyline_id[i])] = pts
    nodes = _Nodes()
    for lane in skipped:  # a degenerate lane joins what enters it to what leaves it
        nodes.union((lane, 0), (lane, 1))
    for src, dst in road.lane_successors.tolist():
        if src in lane_ids and dst in lane_ids:
            nodes.union((int(src), 1), (int(dst), 0))
    network = WomdRoadNetwork()
    index: dict[int, LaneIndex] = {}
    for lane, pts in polylines.items():
        index[lane] = network.add_polyline_lane(nodes.name((lane, 0)), nodes.name((lane, 1)), pts, lane_width_m)
    network.freeze()
    return WomdRoad(network, index, tuple(skipped))


def road_network(road: RoadMap, lane_width_m: float = LANE_WIDTH_M) -> RoadNetwork:
    """The highway-env `RoadNetwork` of a map's lane centres (`build_road(road).network`)."""
    return build_road(road, lane_width_m).network


# ----------------------------------------------------------------------------------------------
# The scene


def agent_name(agent_type: int, track_id: int) -> str:
    """'<type>-<track id>', e.g. 'vehicle-625'."""
    try:
        kind = AgentType(int(agent_type)).name.lower()
    except ValueError:
        kind = "agent"
    return f"{kind}-{int(track_id)}"


def _index_of(tracks: Tracks, track_id: int, field: str, pair: tuple[int, int]) -> int:
    hits = np.flatnonzero(tracks.track_id == int(track_id))
    if not len(hits):
        raise SpecError(f"{field}: no track with id {track_id} in the scene (the interacting pair is "
                        f"{int(tracks.track_id[pair[0]])}, {int(tracks.track_id[pair[1]])})")
    return int(hits[0])


def _default_pair(scenario: Scenario) -> tuple[int, int]:
    """(influencer, reactor) of the interacting pair: the scene's relation, else the labeler, else the first."""
    first, second = (int(i) for i in scenario.interacting)
    relation = scenario.relation
    if relation is None or relation.is_none:
        relation = label_pair(scenario.tracks, first, second, scenario.current_index)
    if relation.is_none:
        return first, second
    return relation.influencer, relation.reactor


def _pair(scenario: Scenario, influencer: int | None, reactor: int | None) -> tuple[int, int]:
    """(influencer, reactor) as scenario agent indices, from optional track ids."""
    tracks = scenario.tracks
    pair = (int(scenario.interacting[0]), int(scenario.interacting[1]))
    if influencer is None and reactor is None:
        return _default_pair(scenario)
    inf = None if influencer is None else _index_of(tracks, influencer, "influencer", pair)
    rea = None if reactor is None else _index_of(tracks, reactor, "reactor", pair)
    if inf is None or rea is None:
        given, field, other_field = (rea, "reactor", "influencer") if inf is None else (inf, "influencer", "reactor")
        if given not in pair:
            raise SpecError(f"{other_field}: needed when the {field} (track {int(tracks.track_id[given])}) is not one "
                            f"of the interacting pair ({int(tracks.track_id[pair[0]])}, "
                            f"{int(tracks.track_id[pair[1]])})")
        other = pair[1] if given == pair[0] else pair[0]
        inf, rea = (other, given) if inf is None else (given, other)
    if inf == rea:
        raise SpecError(f"reactor: the influencer and the reactor are both track {int(tracks.track_id[inf])}")
    return inf, rea


def _logged_plan(tracks: Tracks, agent: int, current_index: int, dt_s: float) -> Plan:
    """The agent's logged states at its valid steps from "now" on, scene time (0 = now)."""
    steps = np.flatnonzero(tracks.valid[agent, current_index:]) + current_index
    if len(steps) < 2:
        raise SpecError(f"influencer: track {int(tracks.track_id[agent])} has {len(steps)} valid step(s) from now "
                        f"on; its logged plan needs two")
    return Plan((steps - current_index) * dt_s, tracks.x_m[agent, steps], tracks.y_m[agent, steps],
                np.unwrap(tracks.heading_rad[agent, steps].astype(np.float64)),
                np.hypot(tracks.vx_mps[agent, steps], tracks.vy_mps[agent, steps]))


def _subset(tracks: Tracks, keep: np.ndarray, steps: slice = slice(None)) -> Tracks:
    """The agents `keep` at the steps `steps` (a new, validated `Tracks`)."""
    return Tracks(**{name: getattr(tracks, name)[keep][:, steps] for name in STATE_FIELDS},
                  **{name: getattr(tracks, name)[keep] for name in AGENT_FIELDS})


def _extended(points: np.ndarray, start: np.ndarray, ahead_m: float) -> np.ndarray:
    """The polyline, run on straight along its last heading until it ends `ahead_m` past its point nearest
    to `start` (measured along it)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.argmin(np.linalg.norm(points - start, axis=1)))
    missing = ahead_m - (s[-1] - s[k])
    if missing <= 0:
        return points
    direction = points[-1] - points[-2]
    direction = direction / max(float(np.linalg.norm(direction)), 1e-9)
    return np.concatenate([points, points[-1] + missing * direction[None]])


def _maneuver(points: np.ndarray) -> Maneuver:
    d = np.diff(points, axis=0)
    turn = float(np.sum(np.angle(np.exp(1j * np.diff(np.arctan2(d[:, 1], d[:, 0]))))))
    return Maneuver.LEFT if turn > TURN_RAD else Maneuver.RIGHT if turn < -TURN_RAD else Maneuver.STRAIGHT


def _moves_m(tracks: Tracks, agent: int) -> float:
    """How far the agent's logged position ever gets from its first valid one."""
    valid = tracks.valid[agent]
    xy = np.stack([tracks.x_m[agent, valid], tracks.y_m[agent, valid]], axis=1).astype(np.float64)
    return float(np.linalg.norm(xy - xy[0], axis=1).max()) if len(xy) else 0.0


def logged_routes(tracks: Tracks, road: WomdRoad, graph: LaneGraph,
                  current_index: int) -> tuple[tuple[Route | None, ...], dict[int, tuple[int, ...]]]:
    """Each agent's route (see the module docstring): for vehicles and cyclists the matched lanes, else
    their logged path; for the other agents their logged path; None for agents not valid now. Each route
    is one highway-env lane of its own (`WomdRoadNetwork.add_route_lane`), so highway-env's IDM steers
    along the route itself. Also returns, for each lane route, the map lane ids it follows."""
    ci = current_index
    routes: list[Route | None] = []
    map_lanes: dict[int, tuple[int, ...]] = {}
    for agent in range(tracks.num_agents):
        if not tracks.valid[agent, ci]:
            routes.append(None)
            continue
        here = np.array([tracks.x_m[agent, ci], tracks.y_m[agent, ci]], np.float64)
        heading = float(tracks.heading_rad[agent, ci])
        future = np.stack([tracks.x_m[agent, ci:], tracks.y_m[agent, ci:]], axis=1)[tracks.valid[agent, ci:]]
        past = np.stack([tracks.x_m[agent, :ci], tracks.y_m[agent, :ci]], axis=1)[tracks.valid[agent, :ci]]
        lanes = (graph.route_of(here, heading, future, past, ahead_m=ROUTE_AHEAD_M, behind_m=ROUTE_BEHIND_M)
                 if tracks.agent_type[agent] in ROUTED_TYPES else None)
        points = graph.polyline(lanes) if lanes else None
        if points is None or float(distances_to_polyline(future, points).mean()) > LANE_ROUTE_FIT_M:
            points, origin = logged_path(tracks, agent, ci), "log"
        else:
            origin, map_lanes[agent] = "lanes", tuple(lanes)
        routes.append(_route_lane(road, tracks, agent, points, here, origin))
    return tuple(routes), map_lanes


def _route_lane(road: WomdRoad, tracks: Tracks, agent: int, points: np.ndarray, here: np.ndarray, origin: str,
                label: str | None = None) -> Route:
    """The route along (n, 2) `points`, run on straight to `ROUTE_AHEAD_M` past `here`, named
    "<agent name>-<label, else origin>", and the highway-env lane of its own it drives on."""
    points = _extended(points, here, ROUTE_AHEAD_M)
    name = f"{agent_name(tracks.agent_type[agent], tracks.track_id[agent])}-{label or origin}"
    lane = road.network.add_route_lane(name, points, LANE_WIDTH_M)
    return route_through(RouteSpec(name=name, lanes=(lane,), maneuver=_maneuver(points), origin=origin), points)


def branch_routes(tracks: Tracks, road: WomdRoad, graph: LaneGraph, current_index: int, agent: int,
                  route: Route, lanes: tuple[int, ...] | None) -> tuple[Route, ...]:
    """The routes `agent` could take from where it is now: its own `route` first, then the other branches
    of the lane graph from its lane (`LaneGraph.branches`), each run on straight to `ROUTE_AHEAD_M` and a
    highway-env lane of its own. Only `route` where it follows its logged path (`lanes` is None)."""
    if lanes is None:
        return (route,)
    ci = current_index
    here = np.array([tracks.x_m[agent, ci], tracks.y_m[agent, ci]], np.float64)
    others = graph.branches(lanes, here)[1:]
    return (route, *(_route_lane(road, tracks, agent, graph.polyline(branch), here, "branch", f"branch{k}")
                     for k, branch in enumerate(others, start=1)))


def scene_from_womd(scenario: Scenario, *, influencer: int | None = None, reactor: int | None = None,
                    horizon_s: float = DEFAULT_HORIZON_S, reactor_policy: PolicyKind = PolicyKind.M2I,
                    traffic: PolicyKind = PolicyKind.LOG, name: str | None = None,
                    source: str | None = None) -> SimScene:
    """A closed-loop scene from a real (WOMD) scenario (see the module docstring).

    `influencer` / `reactor` are track ids (default: the interacting pair, ordered by its relation);
    giving one of the pair picks the other as its partner. Both must be valid "now". `horizon_s`
    may not run past the log. `traffic` drives the other agents: LOG replays them all; IDM or ORACLE
    drives every vehicle and cyclist with a route that moves at least `TRAFFIC_MOVES_M` in its log (the
    others, parked cars and pedestrians among them, replay theirs). Errors are `SpecError`s naming the
    argument.
    """
    if not isinstance(reactor_policy, PolicyKind) or reactor_policy not in REACTOR_POLICIES + (PolicyKind.LOG,):
        raise SpecError(f"reactor_policy: expected a reactor PolicyKind, got {reactor_policy!r}")
    if not isinstance(traffic, PolicyKind) or traffic not in TRAFFIC_POLICIES:
        raise SpecError(f"traffic: expected one of {', '.join(k.value for k in TRAFFIC_POLICIES)}, got {traffic!r}")
    tracks, ci, dt = scenario.tracks, int(scenario.current_index), float(scenario.dt_s)
    if not (isinstance(horizon_s, int | float) and np.isfinite(horizon_s) and horizon_s > 0):
        raise SpecError(f"horizon_s: expected a positive number of seconds, got {horizon_s!r}")
    horizon_steps = round(float(horizon_s) / dt)
    logged_steps = tracks.num_steps - 1 - ci
    if horizon_steps < 1 or horizon_steps > logged_steps:
        raise SpecError(f"horizon_s: expected 0 < horizon_s <= {logged_steps * dt:.1f} s (the log after now), "
                        f"got {horizon_s}")
    inf, rea = _pair(scenario, influencer, reactor)
    for field, agent in (("influencer", inf), ("reactor", rea)):
        if not tracks.valid[agent, ci]:
            raise SpecError(f"{field}: track {int(tracks.track_id[agent])} is not valid now (step {ci})")
    plan = _logged_plan(tracks, inf, ci, dt)

    keep = np.flatnonzero(tracks.valid.sum(axis=1) >= 2)  # replayable agents (the pair is among them)
    where = {int(a): k for k, a in enumerate(keep)}
    log = _subset(tracks, keep)
    history = _subset(tracks, keep, slice(0, ci + 1))
    num = len(keep)
    policies = [PolicyKind.LOG] * num
    policies[where[rea]] = reactor_policy
    names = tuple(agent_name(t, i) for t, i in zip(log.agent_type, log.track_id))
    road = build_road(scenario.road)
    graph = LaneGraph.from_road(scenario.road)
    routes, route_lanes = logged_routes(log, road, graph, ci)
    reactor_routes = branch_routes(log, road, graph, ci, where[rea], routes[where[rea]], route_lanes.get(where[rea]))
    if traffic is not PolicyKind.LOG:
        for agent, route in enumerate(routes):
            if (route is not None and log.agent_type[agent] in ROUTED_TYPES and agent not in (where[inf], where[rea])
                    and _moves_m(log, agent) >= TRAFFIC_MOVES_M):
                policies[agent] = traffic
    oracle = RealOracle(log, routes, names, scenario.road, route_lanes, scenario.traffic_lights, ci)
    context = SceneContext(road=scenario.road, length_m=log.length_m.astype(np.float32),
                           width_m=log.width_m.astype(np.float32), agent_type=log.agent_type.copy(),
                           routes=routes, dt_s=dt, current_index=ci, synthetic=None, oracle=oracle,
                           route_candidates={where[rea]: reactor_routes}, traffic_lights=scenario.traffic_lights)
    return SimScene(name=name or scenario.scenario_id, context=context,
                    network=road.network, history=history,
                    influencer=where[inf], reactor=where[rea], influencer_plan=plan,
                    relations=(Relation(where[inf], where[rea]),), policies=tuple(policies), names=names,
                    horizon_steps=horizon_steps, log=log,
                    source=source or f"{scenario.source}#{scenario.scenario_id}")


def womd_scenario_ids(path: str | Path) -> list[str]:
    """The scenario ids of a WOMD file (or directory / glob), in file order."""
    return [scenario.scenario_id for scenario in iter_womd(Path(path))]


def womd_scenario(path: str | Path, scenario_id: str) -> Scenario:
    """The scenario `scenario_id` of a WOMD file (or directory / glob, see `load_womd`).

    A missing id is a `SpecError` on `scenario_id` listing the ids found; a damaged file is the
    reader's `FormatError` (naming the file and record).
    """
    found = []
    for scenario in iter_womd(Path(path)):
        if scenario.scenario_id == scenario_id:
            return scenario
        found.append(scenario.scenario_id)
    raise SpecError(f"scenario_id: no scenario {scenario_id!r} in {path} (found: {', '.join(found) or 'none'})")
