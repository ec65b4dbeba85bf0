"""The tracking controller on plans that end standing still."""

from __future__ import annotations

import numpy as np

from m2i_sim.policies.plan import Plan
from m2i_sim.sim.controller import ControllerConfig, track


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
