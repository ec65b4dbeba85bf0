"""The oracle driver on a real map: its world made from a WOMD scene's lane routes and logs.

`RealOracle.world(drivers)` builds what `policies.oracle.OracleTraffic` needs to drive `drivers` (scene
agent indices) through a real scene:

- members: the drivers, on their lane routes (`SceneContext.routes`), and every other agent that is in
  the scene at some step from "now" on and whose logged path comes within `MEMBER_RADIUS_M` of a
  driver's route, on its logged path (smoothed: `logged_path`). The others replay their logs, so their
  logged path is exactly where they will be; a member is perceived only at the steps its track is valid.
- conflict zones and car following: `scenario.synthetic.routes.tables_for` on the members' routes, only
  for the pairs with a driver (zones are where two vehicle bodies on the routes could touch, as on the
  synthetic layouts). A member that does not move (a path under `STILL_PATH_M`: a parked car, a waiting
  pedestrian) gets no conflict zone: it is an obstacle to follow, not a gap to accept.
- right of way (`RouteTables.priority`, which breaks mutual yields): 0 for a route that passes a stop sign
  (within `STOP_SIGN_RADIUS_M`) in the `PRIORITY_AHEAD_M` ahead of its agent, 1 otherwise.
- traffic signals (`SignalStops`): a driver stops at the stop point of each signal on its route
  (its lane ids, or within `SIGNAL_RADIUS_M` of a logged-path route) at the steps where the logged
  state is red or amber (WOMD's STOP and CAUTION states, arrows included), unless it can no longer stop
  comfortably. The signals replay their log, as the other agents do.
- driver parameters: the synthetic drivers' middle aggressiveness; the desired speed is the fastest the
  driver drove in its log (at least `MIN_DESIRED_SPEED_MPS` for its type, at most the routes' 30 m/s),
  the one parameter a log identifies well.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.policies.types import OracleWorld, SignalStops
from m2i_sim.scenario.synthetic.layouts import Maneuver, RouteSpec
from m2i_sim.scenario.synthetic.oracle import DriverParams
from m2i_sim.scenario.synthetic.routes import MAX_ROUTE_SPEED_MPS, Route, route_through, tables_for
from m2i_sim.scenario.types import RED_SIGNAL_STATES, AgentType, RoadMap, RoadType, Tracks, TrafficLights

MEMBER_RADIUS_M = 10.0
STILL_PATH_M = 2.0
STOP_SIGN_RADIUS_M = 5.0
PRIORITY_AHEAD_M = 100.0
SIGNAL_RADIUS_M = 2.0
MIN_DESIRED_SPEED_MPS = {AgentType.VEHICLE: 6.0, AgentType.CYCLIST: 3.0}  # other types: MIN_WALKING_SPEED_MPS
MIN_WALKING_SPEED_MPS = 0.5
LOG_SMOOTHING_STEPS = 5  # a logged path is smoothed over this many steps before it becomes a route

# The synthetic drivers' parameters near aggressiveness 0.5 (`DriverParams.sample`), copied by hand: its
# middle headway is 1.4 s, this one 1.3 s (deriving these from the sampler changes every real-scene oracle
# figure, which then have to be measured again).
MIDDLE_DRIVER = {"max_accel_mps2": 1.85, "comfort_decel_mps2": 2.4, "headway_s": 1.3, "min_gap_m": 2.5,
                 "critical_gap_s": 1.5, "reaction_steps": 2}


def logged_path(tracks: Tracks, agent: int, current_index: int) -> np.ndarray:
    """(n, 2) the agent's logged positions at its valid steps (smoothed), or a 1 m stub along its heading
    (at "now", else at its first valid step) for an agent that never moves."""
    valid = tracks.valid[agent]
    xy = np.stack([tracks.x_m[agent, valid], tracks.y_m[agent, valid]], axis=1).astype(np.float64)
    if len(xy) >= LOG_SMOOTHING_STEPS:
        kernel = np.ones(LOG_SMOOTHING_STEPS) / LOG_SMOOTHING_STEPS
        pad = LOG_SMOOTHING_STEPS // 2
        xy = np.stack([np.convolve(np.pad(xy[:, i], pad, mode="edge"), kernel, mode="valid") for i in (0, 1)], 1)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0.05])
    xy = xy[keep]
    if len(xy) >= 2 and np.linalg.norm(xy[-1] - xy[0]) >= 1.0:
        return xy
    step = current_index if valid[current_index] else int(np.argmax(valid))
    heading = float(tracks.heading_rad[agent, step])
    here = np.array([tracks.x_m[agent, step], tracks.y_m[agent, step]], np.float64)
    return np.stack([here, here + [np.cos(heading), np.sin(heading)]])


def _min_distance_m(points: np.ndarray, other: np.ndarray) -> float:
    """The smallest distance between two point sets ((n, 2), (m, 2))."""
    return float(np.sqrt(((points[:, None, :] - other[None, :, :]) ** 2).sum(-1).min()))


@dataclasses.dataclass(frozen=True, eq=False)
class RealOracle:
    """The oracle's worlds of one real scene (see the module docstring), made per set of drivers.

    Attributes:
      log:           the scene's agents over the whole log (the closed loop's agent order).
      routes:        each agent's route (`SceneContext.routes`; None for pedestrians and agents not valid now).
      names:         agent names, for errors.
      road:          the map (stop signs).
      route_lanes:   agent -> the map lane ids its route follows (lane routes only).
      traffic_lights: the scene's signals, or None.
      current_index: the step of "now".
    """

    log: Tracks
    routes: tuple[Route | None, ...]
    names: tuple[str, ...]
    road: RoadMap
    route_lanes: Mapping[int, tuple[int, ...]]
    traffic_lights: TrafficLights | None
    current_index: int
    _cache: dict[tuple[int, ...], OracleWorld] = dataclasses.field(default_factory=dict, repr=False)

    def world(self, drivers: tuple[int, ...]) -> OracleWorld:
        if drivers not in self._cache:
            self._cache[drivers] = self._build(drivers)
        return self._cache[drivers]

    def _build(self, drivers: tuple[int, ...]) -> OracleWorld:
        log, ci = self.log, self.current_index
        driver_routes = []
        for agent in drivers:
            route = self.routes[agent] if 0 <= agent < len(self.routes) else None
            if route is None:
                raise SpecError(f"policy: the oracle needs a route for {self.names[agent]}; this scene has none "
                                f"for it (agents not valid now have none)")
            driver_routes.append(route)
        reach = [route.xy_m for route in driver_routes]
        members, routes, tracked = list(drivers), list(driver_routes), [True] * len(drivers)
        for agent in range(log.num_agents):
            if agent in drivers or not log.valid[agent, ci:].any():
                continue
            path = logged_path(log, agent, ci)
            if min(_min_distance_m(path, points) for points in reach) > MEMBER_RADIUS_M:
                continue
            spec = RouteSpec(name=f"{self.names[agent]}-log", lanes=(), maneuver=Maneuver.STRAIGHT, origin="log")
            members.append(agent)
            routes.append(route_through(spec, path))
            tracked.append(False)
        still = tuple(m for m, route in enumerate(routes) if m >= len(drivers) and route.length_m < STILL_PATH_M)
        start_s = [float(route.project(np.array([log.x_m[a, ci], log.y_m[a, ci]]))[0]) if log.valid[a, ci] else 0.0
                   for a, route in zip(members, routes)]
        tables = tables_for(tuple(routes), self._priority(routes, start_s), drivers=tuple(range(len(drivers))),
                            still=still)
        index = np.array(members, np.int64)
        return OracleWorld(tables=tables, members=index, route_index=np.arange(len(members)),
                           length_m=log.length_m[index].astype(np.float64),
                           width_m=log.width_m[index].astype(np.float64),
                           driver=self._driver_params(index), tracked=np.array(tracked), always_present=False,
                           signals=self._signals(drivers, driver_routes))

    def _priority(self, routes: list[Route], start_s: list[float]) -> np.ndarray:
        signs = self.road.polylines_of_type(RoadType.STOP_SIGN)
        points = np.concatenate(signs) if signs else np.zeros((0, 2))
        priority = np.ones(len(routes), np.int64)
        if not len(points):
            return priority
        for m, (route, s0) in enumerate(zip(routes, start_s)):
            ahead = route.xy_m[int(s0):int(s0 + PRIORITY_AHEAD_M) + 1]
            if len(ahead) and _min_distance_m(ahead, points) <= STOP_SIGN_RADIUS_M:
                priority[m] = 0
        return priority

    def _driver_params(self, members: np.ndarray) -> DriverParams:
        log = self.log
        speed = np.hypot(log.vx_mps[members], log.vy_mps[members])  # (M, T)
        fastest = np.where(log.valid[members], speed, 0.0).max(axis=1)
        num = len(members)
        least = np.array([MIN_DESIRED_SPEED_MPS.get(int(t), MIN_WALKING_SPEED_MPS) for t in log.agent_type[members]])
        return DriverParams(desired_speed_mps=np.clip(fastest, least, MAX_ROUTE_SPEED_MPS),
                            **{name: np.full(num, value, np.int64 if name == "reaction_steps" else np.float64)
                               for name, value in MIDDLE_DRIVER.items()})

    def _signals(self, drivers: tuple[int, ...], routes: list[Route]) -> SignalStops | None:
        lights = self.traffic_lights
        if lights is None or not len(lights.lane_id):
            return None
        member, s_m, columns = [], [], []
        for m, (agent, route) in enumerate(zip(drivers, routes)):
            lanes = set(self.route_lanes.get(agent, ()))
            for k, (lane, point) in enumerate(zip(lights.lane_id.tolist(), lights.stop_point_m)):
                s, distance = route.project(np.asarray(point, np.float64))
                on_route = lane in lanes if lanes else float(distance) <= SIGNAL_RADIUS_M
                if on_route and float(distance) <= 2 * SIGNAL_RADIUS_M:
                    member.append(m)
                    s_m.append(float(s))
                    columns.append(k)
        if not member:
            return None
        red = np.isin(lights.state[:, columns], RED_SIGNAL_STATES)  # (T, K)
        return SignalStops(np.array(member, np.int64), np.array(s_m), red)
