"""highway-env vehicles that follow plans.

A `PlanVehicle` holds only numpy state (its plan and controller settings), never a policy or a
torch model: highway-env deep-copies roads, and a copy of one is then cheap and safe. In
`act()` it runs the tracking controller on its plan; `step()` is highway-env's kinematic bicycle
model, or, in perfect-tracking mode (and always for scripted / replayed agents), a placement on
the plan one step on. An agent driven from outside has an `ExternalPolicy` attached instead: `act()`
applies that policy's latest (acceleration, steering) action (the policy holds only numbers, and
deep copies share it). Lanes are read off the agent's route instead of highway-env's search over
every lane of the network.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from m2i_sim.errors import SpecError
from m2i_sim.policies.external import ExternalPolicy
from m2i_sim.policies.idm import bicycle_step
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.route_tracking import RouteLanes, RouteProgress
from m2i_sim.sim.controller import ControllerConfig, PlanSamples, slip_angle_rad, steering_within_path_bend, track


class PlanVehicle(Vehicle):
    """A vehicle that follows a `Plan`: tracked by the controller, or placed on it exactly; with
    `external`, driven by that policy's action instead (its plan is then only logged)."""

    def __init__(self, road: Road, position: np.ndarray, heading: float, speed: float, *, length_m: float,
                 width_m: float, controller: ControllerConfig, exact: bool, clock_s: float, dt_s: float,
                 progress: RouteProgress | None = None, lanes: RouteLanes | None = None,
                 external: ExternalPolicy | None = None) -> None:
        if external is not None and exact:
            raise SpecError("PlanVehicle: an externally driven vehicle cannot be placed on its plan (exact)")
        self.progress, self.route_lanes = progress, lanes
        if progress is not None and lanes is not None:
            # On a route its lane is read off the route, from the start: skip highway-env's search
            # over every lane of the network (up to 2 ms on our roads; on_state_update replaces its
            # answer at the first step anyway).
            super().__init__(None, position, heading, speed)
            self.road = road
            self.lane_index = lanes.lane_at(progress.s_m)
            self.lane = road.network.get_lane(self.lane_index)
        else:
            super().__init__(road, position, heading, speed)
        self.LENGTH, self.WIDTH = float(length_m), float(width_m)
        self.diagonal = float(np.hypot(self.LENGTH, self.WIDTH))
        self.check_collisions = False  # collisions are measured, not simulated (no impulses, no stops)
        self.collidable = False
        self.controller, self.exact = controller, exact
        self.clock_s, self.dt_s = clock_s, dt_s
        self.external = external
        self.plan: Plan | None = None
        self._samples: PlanSamples | None = None  # the plan as the controller reads it (made on first use)
        self.steering_rad: float | None = None  # the steering applied last (the rate bound starts from it)
        self.last_course: tuple[float, float] | None = None  # (course rad, speed m/s) of the last model step

    def set_plan(self, plan: Plan) -> None:
        if plan is not self.plan:
            self.plan, self._samples = plan, None

    @property
    def plan_samples(self) -> PlanSamples | None:
        """The current plan as the simulator reads it each step (made once per plan), or None."""
        if self.plan is None:
            return None
        if self._samples is None or self._samples.plan is not self.plan:
            self._samples = PlanSamples.of(self.plan)
        return self._samples

    def act(self, action: dict | None = None) -> None:
        if action is not None:
            super().act(action)
            return
        if self.external is not None:
            accel, steering = self.external.action
            self.action = {"acceleration": max(accel, -self.speed / self.dt_s), "steering": steering}
            return
        if self.plan is None or self.exact:
            self.action = {"acceleration": 0.0, "steering": 0.0}
            return
        control = track(self.plan_samples, self.clock_s, float(self.position[0]), float(self.position[1]),
                        float(self.heading), float(self.speed), self.LENGTH, self.controller)
        accel = max(control.acceleration_mps2, -self.speed / self.dt_s)  # brake to a stop, never reverse
        steering = control.steering_rad
        if self.steering_rad is not None:
            turn = self.controller.max_steering_rate_radps * self.dt_s
            steering = min(max(steering, self.steering_rad - turn), self.steering_rad + turn)
        if self.last_course is not None:
            steering = steering_within_path_bend(steering, float(self.heading), *self.last_course, float(self.speed),
                                                 self.dt_s, self.controller)
        self.steering_rad = steering
        self.action = {"acceleration": accel, "steering": self.steering_rad}

    def step(self, dt: float) -> None:
        if self.exact and self.plan is not None:
            x, y, heading, speed = self.plan_samples.state_at(self.clock_s + dt)
            self.position = np.array([x, y])
            self.heading, self.speed = heading, speed
            self.clock_s += dt
            self.on_state_update()
            return
        if self.crashed or self.impact is not None:  # never with collisions off; highway-env's own handling
            super().step(dt)
        else:
            self.last_course = (float(self.heading) + slip_angle_rad(float(self.action["steering"])), float(self.speed))
            bicycle_step(self, dt)
        self.speed = max(self.speed, 0.0)
        self.clock_s += dt

    def on_state_update(self) -> None:
        if getattr(self, "progress", None) is None or self.route_lanes is None:
            return  # no route: highway-env's lane search is not needed by anyone
        self.progress.update(float(self.position[0]), float(self.position[1]))
        self.lane_index = self.route_lanes.lane_at(self.progress.s_m)
        self.lane = self.road.network.get_lane(self.lane_index)
