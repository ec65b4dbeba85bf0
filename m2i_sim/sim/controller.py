"""The tracking controller: a plan -> acceleration and steering on highway-env's bicycle model.

Steering is pure pursuit: aim at the plan's point one look-ahead distance ahead of the vehicle's
nearest point on it, turn the arc to it into a front-wheel angle through highway-env's kinematic
bicycle model (slip angle beta = arctan(tan(delta) / 2), yaw rate = v sin(beta) / (L / 2)).
Speed is the plan's acceleration fed forward plus feedback on the speed error and on how far the
vehicle lags (or leads) where the plan says it should be now. Both inputs are bounded.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from m2i_sim.policies.plan import Plan

WINDOW_S = 1.5  # the plan is searched from just before now to this far ahead (plus the look-ahead at low speed)


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Gains and bounds (SI units).

    lookahead_min_m / lookahead_time_s: the pure-pursuit look-ahead is max(min, speed * time).
    speed_gain_1ps / position_gain_1ps2: feedback on speed error and along-plan position error.
    accel bounds: what the vehicle can do (braking at most 8 m/s^2, like the oracle's vehicles).
    max_curvature_1pm: steering bound as a path curvature (0.3 1/m, Waymax's feasibility limit).
    max_steering_rate_radps: how fast the front wheels turn. highway-env's bicycle model turns the
      velocity with the steering at once, so a steering jump is a kink in the path; bounded, a new
      plan is taken up smoothly.
    """

    lookahead_min_m: float = 3.0
    lookahead_time_s: float = 0.6
    speed_gain_1ps: float = 2.0
    position_gain_1ps2: float = 1.0
    max_accel_mps2: float = 4.0
    max_decel_mps2: float = 8.0
    max_curvature_1pm: float = 0.3
    max_steering_rate_radps: float = 0.5


@dataclasses.dataclass(frozen=True)
class Control:
    acceleration_mps2: float
    steering_rad: float
    along_error_m: float  # > 0: the vehicle is behind where the plan says it should be now
    cross_error_m: float  # distance from the plan's path


def _nearest_on_path(xy: np.ndarray, p: np.ndarray) -> tuple[int, float, float]:
    """Segment index, fraction along it and distance of the path point nearest to p."""
    a, b = xy[:-1], xy[1:]
    seg = b - a
    len2 = np.maximum((seg**2).sum(axis=1), 1e-12)
    u = np.clip(((p - a) * seg).sum(axis=1) / len2, 0.0, 1.0)
    d2 = ((a + u[:, None] * seg - p) ** 2).sum(axis=1)
    k = int(np.argmin(d2))
    return k, float(u[k]), math.sqrt(float(d2[k]))


def track(plan: Plan, t_s: float, x_m: float, y_m: float, heading_rad: float, speed_mps: float,
          length_m: float, config: ControllerConfig) -> Control:
    """The inputs that follow `plan` from the vehicle state at scene time `t_s`."""
    # Only the part of the plan from shortly before now to past the look-ahead matters.
    start = max(int(np.searchsorted(plan.t_s, t_s)) - 2, 0)
    reach_s = t_s + WINDOW_S + config.lookahead_min_m / max(speed_mps, 1.0)
    stop = max(int(np.searchsorted(plan.t_s, reach_s)) + 1, start + 2)
    xy = np.stack([plan.x_m[start:stop], plan.y_m[start:stop]], axis=-1)
    s_cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    p = np.array([x_m, y_m])
    if len(xy) < 2 or s_cum[-1] < 1e-3:  # a standing plan: stop where it stands
        ref_x, ref_y, _, _ = plan.state_at(t_s)
        along = float(np.dot([ref_x - x_m, ref_y - y_m], [math.cos(heading_rad), math.sin(heading_rad)]))
        accel = config.position_gain_1ps2 * along - config.speed_gain_1ps * speed_mps
        accel = min(max(accel, -config.max_decel_mps2), config.max_accel_mps2)
        return Control(accel, 0.0, along, 0.0)
    k, u, cross = _nearest_on_path(xy, p)
    s_here = s_cum[k] + u * (s_cum[k + 1] - s_cum[k])

    # Steering: pure pursuit on the look-ahead point.
    lookahead = max(config.lookahead_min_m, speed_mps * config.lookahead_time_s)
    s_target = s_here + lookahead
    if s_target <= s_cum[-1]:
        target = np.array([np.interp(s_target, s_cum, xy[:, 0]), np.interp(s_target, s_cum, xy[:, 1])])
    else:  # past the plan's end: extend it along its final heading (its last steps may stand still)
        end_heading = float(plan.heading_rad[start + len(xy) - 1])
        target = xy[-1] + np.array([math.cos(end_heading), math.sin(end_heading)]) * (s_target - s_cum[-1])
    dx, dy = target[0] - x_m, target[1] - y_m
    alpha = math.atan2(dy, dx) - heading_rad
    alpha = math.atan2(math.sin(alpha), math.cos(alpha))
    distance = max(math.hypot(dx, dy), 1e-3)
    curvature = 2.0 * math.sin(alpha) / distance
    curvature = min(max(curvature, -config.max_curvature_1pm), config.max_curvature_1pm)
    sin_beta = min(max(curvature * length_m / 2.0, -0.99), 0.99)
    steering = math.atan(2.0 * math.tan(math.asin(sin_beta)))

    # Speed: feed-forward + feedback on where and how fast the plan says to be one step on.
    # The plan's points are timed: where it should be now is its arc length at time t.
    s_ref = float(np.interp(t_s, plan.t_s[start:stop], s_cum))
    ref_speed = float(np.interp(t_s, plan.t_s, plan.speed_mps)) if t_s <= plan.end_s else 0.0
    along_error = s_ref - s_here
    accel = (plan.acceleration_at(t_s) + config.speed_gain_1ps * (ref_speed - speed_mps)
             + config.position_gain_1ps2 * along_error)
    accel = min(max(accel, -config.max_decel_mps2), config.max_accel_mps2)
    return Control(accel, steering, along_error, cross)
