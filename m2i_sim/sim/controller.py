"""The tracking controller: a plan -> acceleration and steering on highway-env's bicycle model.

Steering is pure pursuit: aim at the plan's point one look-ahead distance ahead of the vehicle's
nearest point on it, turn the arc to it into a front-wheel angle through highway-env's kinematic
bicycle model (slip angle beta = arctan(tan(delta) / 2), yaw rate = v sin(beta) / (L / 2)).
Speed is the plan's acceleration fed forward plus feedback on the speed error and on how far the
vehicle lags (or leads) where the plan says it should be now. Both inputs are bounded.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import math
from collections.abc import Sequence

import numpy as np

from m2i_sim.policies.plan import Plan
from m2i_sim.scenario.geometry import FloatPolyline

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
    path_curvature_margin: the share of max_curvature_1pm that the driven path may bend between two
      steps (`steering_within_path_bend`): at low speed a change of steering alone bends it past the
      steady-state bound.
    """

    lookahead_min_m: float = 3.0
    lookahead_time_s: float = 0.6
    speed_gain_1ps: float = 2.0
    position_gain_1ps2: float = 1.0
    max_accel_mps2: float = 4.0
    max_decel_mps2: float = 8.0
    max_curvature_1pm: float = 0.3
    max_steering_rate_radps: float = 0.5
    path_curvature_margin: float = 0.95


@dataclasses.dataclass(frozen=True)
class Control:
    acceleration_mps2: float
    steering_rad: float
    along_error_m: float  # > 0: the vehicle is behind where the plan says it should be now
    cross_error_m: float  # distance from the plan's path


def interp(x: float, xp: Sequence[float], fp: Sequence[float]) -> float:
    """`np.interp(x, xp, fp)` for one x, with the same arithmetic (bitwise the same result on any
    machine: interpolation is IEEE arithmetic only, no transcendental function).

    xp: non-decreasing sample points (a list: indexing numpy arrays element by element is slow);
    fp: the values there. Outside [xp[0], xp[-1]] it holds the end values. One numpy call on a
    handful of numbers costs several microseconds, and the closed loop makes thousands of them.
    """
    if math.isnan(x):
        return fp[0] if len(xp) == 1 else x  # (numpy answers a single sample's value for any x)
    return _interp_at(x, _bracket(x, xp), xp, fp)


def _bracket(x: float, xp: Sequence[float]) -> int:
    """Which sample numpy's interpolation of `x` (not NaN) starts from: -1 before xp[0], len(xp) - 1
    at or after xp[-1], else the j with xp[j] <= x < xp[j + 1] (found once for several fp)."""
    n = len(xp)
    if x >= xp[n - 1]:
        return n - 1
    if x < xp[0]:
        return -1
    return bisect.bisect_right(xp, x) - 1


def _interp_at(x: float, j: int, xp: Sequence[float], fp: Sequence[float]) -> float:
    """`np.interp`'s value at x from its bracket j (`_bracket`)."""
    if j < 0:
        return fp[0]
    if j == len(xp) - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    value = slope * (x - xp[j]) + fp[j]
    if math.isnan(value):  # numpy's fallbacks for a NaN result (infinite samples)
        value = slope * (x - xp[j + 1]) + fp[j + 1]
        if math.isnan(value) and fp[j] == fp[j + 1]:
            value = fp[j]
    return value


@dataclasses.dataclass(frozen=True, eq=False)
class PlanSamples:
    """A plan's samples as Python floats, made once per plan for the simulator's per-step math.

    The controller works on a window of about twenty points a step and the simulator reads one
    state a step; on lists of floats that is plain arithmetic, where numpy would spend most of its
    time making tiny arrays. The queries give bitwise what the `Plan` methods of the same names do
    (interpolation on both sides: arithmetic only, the same on any machine).
    path: the plan's points and their segments.
    """

    plan: Plan
    t_s: list[float]
    path: FloatPolyline
    heading_rad: list[float]
    speed_mps: list[float]

    @staticmethod
    def of(plan: Plan) -> PlanSamples:
        return PlanSamples(plan, plan.t_s.tolist(), FloatPolyline.of(plan.x_m, plan.y_m), plan.heading_rad.tolist(),
                           plan.speed_mps.tolist())

    def acceleration_at(self, t_s: float, window_s: float = 0.5) -> float:
        """`Plan.acceleration_at`: the speed profile's mean acceleration over [t, t + window_s]."""
        t = self.t_s
        if t_s < t[0] or t_s >= t[-1]:
            return 0.0
        end = min(t_s + window_s, t[-1])
        if end - t_s < 1e-6:
            return 0.0
        return (interp(end, t, self.speed_mps) - interp(t_s, t, self.speed_mps)) / (end - t_s)

    def covers(self, t_s: float) -> bool:
        """Whether the plan covers scene time `t_s` (`Plan.positions_at`'s second output)."""
        return self.t_s[0] - 1e-9 <= t_s <= self.t_s[-1] + 1e-9

    def position_at(self, t_s: float) -> tuple[float, float]:
        """(x_m, y_m) at one time (`Plan.positions_at` for one time)."""
        if math.isnan(t_s):
            return t_s, t_s
        j = _bracket(t_s, self.t_s)
        return _interp_at(t_s, j, self.t_s, self.path.x_m), _interp_at(t_s, j, self.t_s, self.path.y_m)

    def state_at(self, t_s: float) -> tuple[float, float, float, float]:
        """(x_m, y_m, heading_rad, speed_mps) at one time; speed 0 after the plan's end (`Plan.state_at`)."""
        t = self.t_s
        if math.isnan(t_s):
            return t_s, t_s, t_s, 0.0
        j = _bracket(t_s, t)
        speed = _interp_at(t_s, j, t, self.speed_mps) if t_s <= t[-1] + 1e-9 else 0.0
        return (_interp_at(t_s, j, t, self.path.x_m), _interp_at(t_s, j, t, self.path.y_m),
                _interp_at(t_s, j, t, self.heading_rad), speed)


def track(plan: Plan | PlanSamples, t_s: float, x_m: float, y_m: float, heading_rad: float, speed_mps: float,
          length_m: float, config: ControllerConfig) -> Control:
    """The inputs that follow `plan` from the vehicle state at scene time `t_s` (pass `PlanSamples`
    when tracking the same plan over several steps: they are then made once)."""
    samples = plan if isinstance(plan, PlanSamples) else PlanSamples.of(plan)
    plan = samples.plan
    t = samples.t_s
    # Only the part of the plan from shortly before now to past the look-ahead matters.
    start = max(bisect.bisect_left(t, t_s) - 2, 0)
    reach_s = t_s + WINDOW_S + config.lookahead_min_m / max(speed_mps, 1.0)
    stop = min(max(bisect.bisect_left(t, reach_s) + 1, start + 2), len(t))
    path = samples.path
    xs, ys = path.x_m[start:stop], path.y_m[start:stop]
    s_cum = [0.0, *itertools.accumulate(path.seg_length_m[start:stop - 1])]  # arc length along the window
    if len(xs) < 2 or s_cum[-1] < 1e-3:  # a standing plan: stop where it stands
        ref_x, ref_y, _, _ = plan.state_at(t_s)
        along = float(np.dot([ref_x - x_m, ref_y - y_m], [math.cos(heading_rad), math.sin(heading_rad)]))
        accel = config.position_gain_1ps2 * along - config.speed_gain_1ps * speed_mps
        accel = min(max(accel, -config.max_decel_mps2), config.max_accel_mps2)
        return Control(accel, 0.0, along, 0.0)
    k, u, cross = path.nearest(x_m, y_m, start, stop - 1)
    k -= start  # into the window
    s_here = s_cum[k] + u * (s_cum[k + 1] - s_cum[k])

    # Steering: pure pursuit on the look-ahead point.
    lookahead = max(config.lookahead_min_m, speed_mps * config.lookahead_time_s)
    s_target = s_here + lookahead
    if s_target <= s_cum[-1]:
        j = _bracket(s_target, s_cum)
        target_x, target_y = _interp_at(s_target, j, s_cum, xs), _interp_at(s_target, j, s_cum, ys)
    else:  # past the plan's end: extend it along its final heading (its last steps may stand still)
        end_heading = float(plan.heading_rad[stop - 1])
        beyond_m = s_target - s_cum[-1]
        target_x, target_y = xs[-1] + math.cos(end_heading) * beyond_m, ys[-1] + math.sin(end_heading) * beyond_m
    dx, dy = target_x - x_m, target_y - y_m
    alpha = math.atan2(dy, dx) - heading_rad
    alpha = math.atan2(math.sin(alpha), math.cos(alpha))
    distance = max(math.hypot(dx, dy), 1e-3)
    curvature = 2.0 * math.sin(alpha) / distance
    curvature = min(max(curvature, -config.max_curvature_1pm), config.max_curvature_1pm)
    sin_beta = min(max(curvature * length_m / 2.0, -0.99), 0.99)
    steering = math.atan(2.0 * math.tan(math.asin(sin_beta)))

    # Speed: feed-forward + feedback on where and how fast the plan says to be one step on.
    # The plan's points are timed: where it should be now is its arc length at time t.
    s_ref = interp(t_s, t[start:stop], s_cum)
    ref_speed = interp(t_s, t, samples.speed_mps) if t_s <= plan.end_s else 0.0
    along_error = s_ref - s_here
    accel = (samples.acceleration_at(t_s) + config.speed_gain_1ps * (ref_speed - speed_mps)
             + config.position_gain_1ps2 * along_error)
    accel = min(max(accel, -config.max_decel_mps2), config.max_accel_mps2)
    return Control(accel, steering, along_error, cross)


def slip_angle_rad(steering_rad: float) -> float:
    """highway-env's bicycle model: the slip angle beta = arctan(tan(steering) / 2) between heading and course."""
    return math.atan(0.5 * math.tan(steering_rad))


# Below this speed the feasibility metric does not measure curvature (`metrics.compliance.kinematics`), and
# the path bend is left to the steering-rate bound alone (a car pulling away may turn its wheels).
PATH_BEND_MIN_SPEED_MPS = 1.0


def steering_within_path_bend(steering_rad: float, heading_rad: float, last_course_rad: float,
                              last_speed_mps: float, speed_mps: float, dt_s: float, config: ControllerConfig) -> float:
    """`steering_rad`, bounded so that the path driven by highway-env's bicycle model bends by no more than
    `path_curvature_margin * max_curvature_1pm` from the last step to the next.

    The model moves the vehicle along its course, heading + slip angle (beta = arctan(tan(steering) / 2)),
    so the course turns by the heading's own turn plus the change of beta: at speed v a steering change
    bends the path by d(beta) / (v dt), which at a few m/s is more than the steady-state curvature the
    steering bound allows (0.31 1/m at 1.3 m/s on a real turn). `last_course_rad` / `last_speed_mps`:
    the course and speed of the last step; `heading_rad` / `speed_mps`: now. Unchanged below
    PATH_BEND_MIN_SPEED_MPS (either step)."""
    step_m = min(last_speed_mps, speed_mps) * dt_s
    if step_m < PATH_BEND_MIN_SPEED_MPS * dt_s:
        return steering_rad
    bend = config.path_curvature_margin * config.max_curvature_1pm * step_m  # the course change allowed, rad
    turn = math.atan2(math.sin(last_course_rad - heading_rad), math.cos(last_course_rad - heading_rad))
    beta = slip_angle_rad(steering_rad)
    bounded = min(max(beta, turn - bend), turn + bend)  # the course stays within `bend` of the last one
    return steering_rad if bounded == beta else math.atan(2.0 * math.tan(bounded))
