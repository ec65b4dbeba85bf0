"""The `idm` policy: highway-env's own IDM vehicle, following the agent's route.

highway-env's `IDMVehicle` decides its acceleration (IDM on the vehicle ahead in its lane) and its
steering (lane-centre pursuit) by itself inside `road.act()`, so this policy does not hand the
simulator a plan to track: it makes the vehicle (`make_vehicle`), and `act` only reports what the
vehicle intends (its route ahead at its current speed) for tables and recordings. It does not see
crossing traffic: that blindness is what the baseline is there to show.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.road import Road
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from m2i_sim.errors import SpecError
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.route_tracking import RouteLanes, RouteProgress
from m2i_sim.policies.types import Observation, PolicyOutput, SceneContext
from m2i_sim.scenario.synthetic.routes import Route

LANE_SWITCH_AHEAD_M = 1.0  # target the route's next lane this far before the current one ends
STEERING_SPEED_FLOOR_MPS = 2.0  # RouteIDMVehicle.steering_control divides by at least this speed
INTENT_HORIZON_S = 3.0


def bicycle_step(vehicle: Vehicle, dt: float) -> None:
    """highway-env's `Vehicle.step` (its kinematic bicycle model) for a vehicle that is not crashed and
    has no pending impact: the same arithmetic in the same order on Python floats (highway-env 1.12),
    without numpy's scalar calls and the velocity array it makes each step, which cost more than the
    model. Its tan / atan / sin / cos are `math`'s (the C library's), highway-env's are numpy's: where
    numpy runs SIMD kernels (AVX-512) they differ in the last bit for a fraction of a percent of inputs,
    so the state is bitwise highway-env's when both use the same functions, and otherwise equal to
    rounding (1e-12 relative a step; tests/test_loop_speed.py checks both)."""
    vehicle.clip_actions()
    beta = math.atan(1 / 2 * math.tan(vehicle.action["steering"]))
    speed, course = vehicle.speed, vehicle.heading + beta
    position = vehicle.position
    position[0] += speed * math.cos(course) * dt
    position[1] += speed * math.sin(course) * dt
    vehicle.heading += speed * math.sin(beta) / (vehicle.LENGTH / 2) * dt
    vehicle.speed += vehicle.action["acceleration"] * dt
    vehicle.on_state_update()


class RouteIDMVehicle(IDMVehicle):
    """highway-env's IDM vehicle on a fixed route, with cheap lane bookkeeping.

    Stock highway-env finds a vehicle's lane by searching every lane of the network each step
    (~1-2 ms on our roads); this one reads it off its route. Lane changes (MOBIL) are off: the
    route says which lanes it drives. Its `step` is `bicycle_step` (highway-env's arithmetic, see there).
    """

    def __init__(self, road: Road, position: np.ndarray, heading: float, speed: float, route: Route,
                 lanes: RouteLanes, target_speed_mps: float, dt_s: float) -> None:
        self.progress = RouteProgress(route, float(route.project(np.asarray(position, float))[0]))
        self.route_lanes = lanes
        self.dt_s = dt_s
        lane = lanes.lane_at(self.progress.s_m)
        super().__init__(road, position, heading, speed, target_lane_index=lane, target_speed=target_speed_mps,
                         route=None, enable_lane_change=False, timer=0.0)

    def follow_road(self) -> None:
        self.target_lane_index = self.route_lanes.lane_at(self.progress.s_m + LANE_SWITCH_AHEAD_M)

    def on_state_update(self) -> None:
        if not hasattr(self, "progress"):  # during the base constructor
            return
        self.progress.update(float(self.position[0]), float(self.position[1]))
        self.lane_index = self.route_lanes.lane_at(self.progress.s_m)
        self.lane = self.road.network.get_lane(self.lane_index)

    def steering_control(self, target_lane_index: tuple[str, str, int]) -> float:
        """highway-env's lane keeping (lateral offset -> heading reference -> heading rate -> steering
        angle), with the speed it divides by held at `STEERING_SPEED_FLOOR_MPS` or more. At walking pace
        the stock controller asks for slip angles that move the car sideways by more than its lateral
        error, which then flips sign every step (0.1 m zig-zags, 12 m/s^2 sideways, at 1 m/s)."""
        lane = self.road.network.get_lane(target_lane_index)
        s_m, lateral_m = lane.local_coordinates(self.position)
        speed = max(float(self.speed), STEERING_SPEED_FLOOR_MPS)
        to_lane = np.arcsin(np.clip(-self.KP_LATERAL * lateral_m / speed, -1.0, 1.0))
        heading_ref = lane.heading_at(s_m + self.speed * self.TAU_PURSUIT) + np.clip(to_lane, -np.pi / 4, np.pi / 4)
        rate = self.KP_HEADING * wrap_to_pi(heading_ref - self.heading)  # (highway-env's arithmetic above the floor)
        slip = np.arcsin(np.clip(self.LENGTH / 2 / speed * rate, -1.0, 1.0))
        return float(np.clip(np.arctan(2 * np.tan(slip)), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))

    def act(self, action: dict | str | None = None) -> None:
        """`IDMVehicle.act`, braking no harder than to a stop within the step: highway-env's IDM would
        go on braking into reverse (its vehicles' speeds go down to -40 m/s)."""
        super().act(action)
        if self.action:
            self.action["acceleration"] = max(self.action["acceleration"], -self.speed / self.dt_s)

    def step(self, dt: float) -> None:
        """`IDMVehicle.step`: the decision timer, then the bicycle model."""
        if self.crashed or self.impact is not None:  # never with collisions off; highway-env's own handling
            super().step(dt)
            return
        self.timer += dt
        bicycle_step(self, dt)


class IdmPolicy:
    """highway-env IDM along the agent's route (`target_speed_mps`: the IDM's desired speed;
    None: the agent's speed at the start)."""

    name = "idm"
    follows_exactly = False
    replan_every_steps = 5

    def __init__(self, target_speed_mps: float | None = None) -> None:
        self.target_speed_mps = target_speed_mps
        self.agent = -1
        self.route: Route | None = None

    def reset(self, context: SceneContext, agent: int) -> None:
        route = context.routes[agent]
        if route is None:
            raise SpecError(f"policy: idm needs a route for agent {agent}; this scene has none for it")
        self.agent, self.route, self.dt_s = agent, route, context.dt_s

    def make_vehicle(self, road: Road, position: np.ndarray, heading: float, speed: float) -> RouteIDMVehicle:
        assert self.route is not None, "reset() first"
        target = self.target_speed_mps if self.target_speed_mps is not None else max(speed, 1.0)
        return RouteIDMVehicle(road, position, heading, speed, self.route, RouteLanes(self.route, road.network), target,
                               self.dt_s)

    def act(self, observation: Observation) -> PolicyOutput:
        assert self.route is not None, "reset() first"
        x, y, _, speed = observation.state(self.agent)
        s0 = float(self.route.project(np.array([x, y]))[0])
        t = np.arange(0.0, INTENT_HORIZON_S + 1e-9, self.dt_s)
        px, py, heading = self.route.pose_at(s0 + speed * t)
        return PolicyOutput(Plan(observation.t_s + t, px, py, heading, np.full(t.shape, speed)),
                            {"note": "intent only: highway-env IDM drives this vehicle"})
