"""The tracking controller: plans that end standing still, the steering rate bound, and the bend of the driven path."""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork

from m2i_sim.policies.plan import Plan
from m2i_sim.metrics.compliance.dynamics import WAYMAX_CURVATURE_LIMIT_1PM, kinematics
from m2i_sim.sim.controller import PATH_BEND_MIN_SPEED_MPS, ControllerConfig, steering_within_path_bend, track
from m2i_sim.sim.vehicles import PlanVehicle


def _stopping_plan(v0_mps: float, decel_mps2: float, dt_s: float = 0.1, horizon_s: float = 8.0) -> Plan:
    """Along +x from the origin, braking to a stop and standing there for the rest of the horizon."""
    t = np.arange(0.0, horizon_s + 0.5 * dt_s, dt_s)
    speed = np.maximum(v0_mps - decel_mps2 * t, 0.0)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt_s)])
    return Plan(t, x, np.zeros_like(t), np.zeros_like(t), speed)


def test_a_short_stop_does_not_steer_at_its_standing_tail():
    # the plan stops 0.7 m ahead; the look-ahead (3 m) lies past its end, where its last steps stand still
    plan = _stopping_plan(v0_mps=2.4, decel_mps2=4.0)
    assert plan.x_m[-1] < ControllerConfig().lookahead_min_m
    control = track(plan, 0.0, 0.0, 0.1, 0.0, 2.4, 4.5, ControllerConfig())  # 0.1 m to the left of the path
    # aim along the plan's final heading: a gentle correction, not a full-lock turn at the stop point
    assert abs(control.steering_rad) < 0.15  # (full lock at the 0.3 1/m bound: about 1.1 rad)
    assert control.steering_rad < 0.0  # back towards the path
    assert control.acceleration_mps2 < 0.0


def test_past_the_end_of_a_short_plan_the_target_extends_its_final_heading():
    plan = _stopping_plan(v0_mps=2.4, decel_mps2=4.0, horizon_s=1.0)  # 11 points, all inside the window
    for t_s in (0.0, 0.5, 1.0, 2.0):
        control = track(plan, t_s, 0.0, 0.1, 0.0, 2.4, 4.5, ControllerConfig())
        assert abs(control.steering_rad) < 0.15


def test_the_steering_turns_at_a_bounded_rate():
    config = ControllerConfig()
    network = RoadNetwork()
    network.add_lane("a", "b", StraightLane(np.array([0.0, 0.0]), np.array([100.0, 0.0])))
    road = Road(network=network, np_random=np.random.default_rng(0))
    vehicle = PlanVehicle(road, np.array([0.0, 0.0]), 0.0, 5.0, length_m=4.5, width_m=2.0, controller=config,
                          exact=False, clock_s=0.0, dt_s=0.1)
    # a plan that runs off to the left at 45 degrees: pure pursuit wants full lock at once
    t = np.arange(0.0, 8.05, 0.1)
    d = 5.0 * t
    vehicle.set_plan(Plan(t, d / np.sqrt(2), d / np.sqrt(2) + 3.0, np.full_like(t, np.pi / 4), np.full_like(t, 5.0)))
    steering = []
    for _ in range(30):
        vehicle.act()
        steering.append(vehicle.action["steering"])
        vehicle.step(0.1)
    steps = np.abs(np.diff(steering))
    assert steps.max() <= config.max_steering_rate_radps * 0.1 + 1e-12
    assert max(steering) > 0.2  # it does turn, towards the plan


def _tight_turn_rollout(speed_mps: float, config: ControllerConfig, steps: int = 40) -> np.ndarray:
    """(steps + 1, 2) positions of a vehicle at `speed_mps` told to follow a circle of radius 3.4 m (curvature
    0.29 1/m, just inside the steering bound) from a straight start: its wheels turn in at the rate bound."""
    network = RoadNetwork()
    network.add_lane("a", "b", StraightLane(np.array([0.0, 0.0]), np.array([100.0, 0.0])))
    road = Road(network=network, np_random=np.random.default_rng(0))
    vehicle = PlanVehicle(road, np.array([0.0, 0.0]), 0.0, speed_mps, length_m=4.5, width_m=2.0, controller=config,
                          exact=False, clock_s=0.0, dt_s=0.1)
    t = np.arange(0.0, 8.05, 0.1)
    angle = speed_mps * t / 3.4
    vehicle.set_plan(Plan(t, 3.4 * np.sin(angle), 3.4 * (1.0 - np.cos(angle)), angle, np.full_like(t, speed_mps)))
    xy = [vehicle.position.copy()]
    for _ in range(steps):
        vehicle.act()
        vehicle.step(0.1)
        xy.append(vehicle.position.copy())
    return np.array(xy)


def test_the_driven_path_bends_within_the_feasibility_limit_at_low_speed():
    bounded = ControllerConfig()
    unbounded = ControllerConfig(path_curvature_margin=1e6)  # only the steady-state steering bound
    for speed_mps in (1.3, 2.0):
        curvature = {}
        for name, config in (("bounded", bounded), ("unbounded", unbounded)):
            xy = _tight_turn_rollout(speed_mps, config)
            kin = kinematics(xy[None], np.ones((1, len(xy)), bool), 0.1)
            curvature[name] = float(np.nanmax(np.abs(kin.curvature_1pm)))
        # a steering change alone bends the path past the limit at this speed: the bound keeps it inside
        assert curvature["unbounded"] > WAYMAX_CURVATURE_LIMIT_1PM, (speed_mps, curvature)
        assert curvature["bounded"] <= bounded.path_curvature_margin * bounded.max_curvature_1pm + 0.005, curvature


def test_the_path_bend_bound_leaves_slow_and_gentle_steering_alone():
    config = ControllerConfig()
    # below the speed the feasibility metric measures at: unchanged
    assert steering_within_path_bend(0.8, 0.0, 0.0, 0.5 * PATH_BEND_MIN_SPEED_MPS, 5.0, 0.1, config) == 0.8
    # a course that stays within the allowed bend: unchanged
    assert steering_within_path_bend(0.01, 0.0, 0.0, 10.0, 10.0, 0.1, config) == 0.01
    # a big steering jump at 2 m/s: the new course (heading + slip angle) stays within the bend of the last one
    steering = steering_within_path_bend(0.6, 0.0, 0.0, 2.0, 2.0, 0.1, config)
    beta = np.arctan(0.5 * np.tan(steering))
    assert 0.0 < steering < 0.6
    assert abs(beta) <= config.path_curvature_margin * config.max_curvature_1pm * 2.0 * 0.1 + 1e-12
    # and symmetric to the right
    assert steering_within_path_bend(-0.6, 0.0, 0.0, 2.0, 2.0, 0.1, config) == -steering
